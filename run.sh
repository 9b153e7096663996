#!/usr/bin/env bash
# Set up facexfer on a fresh machine (system library, virtualenv, package), then run a task.
#
#   ./run.sh demo [ARGS]   the main job (see README)
#   ./run.sh test [ARGS]   the test suite (what CI runs)
#   ./run.sh bench [ARGS]  the full benchmark with its peers (installs the [bench] extras), writes
#                          docs/benchmarks.md
#   ./run.sh setup         set-up only
#
# Environment: FACEXFER_VENV (default .venv), PYTHON (default python3).
set -euo pipefail
cd "$(dirname "$0")"
VENV=${FACEXFER_VENV:-.venv}
PYTHON=${PYTHON:-python3}

say() { echo "[run.sh] $*" >&2; }

system_packages() {
  # scikit-sparse compiles against SuiteSparse's CHOLMOD headers.
  if [ -f /usr/include/suitesparse/cholmod.h ]; then return; fi
  if ! command -v apt-get >/dev/null; then
    say "CHOLMOD headers not found and no apt-get: install SuiteSparse (cholmod.h) with your package manager"
    exit 1
  fi
  local sudo=""
  if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
  say "installing libsuitesparse-dev (CHOLMOD for scikit-sparse)"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq libsuitesparse-dev >/dev/null
}

python_env() {
  if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    say "facexfer needs Python 3.11 or newer; $PYTHON is $("$PYTHON" --version 2>&1)"; exit 1
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    say "creating virtualenv $VENV"
    "$PYTHON" -m venv "$VENV"
  fi
  local stamp="$VENV/.facexfer-installed" want
  want=$(cat pyproject.toml | sha256sum | cut -d' ' -f1)
  if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    say "installing facexfer and its dependencies into $VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    echo "$want" > "$stamp"
  fi
}

task=${1:-}
shift || true
case "$task" in
  setup) system_packages; python_env ;;
  test) system_packages; python_env; exec "$VENV/bin/python" -m pytest "$@" ;;
  demo) system_packages; python_env; exec "$VENV/bin/facexfer" demo "$@" ;;
  bench)
    system_packages; python_env
    "$VENV/bin/python" -m pip install -q -e ".[test,bench]"
    exec "$VENV/bin/facexfer" bench --json docs/benchmarks.json --doc docs/benchmarks.md "$@" ;;
  *) echo "usage: ./run.sh demo|test|bench|setup [ARGS]" >&2; exit 2 ;;
esac
