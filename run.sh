#!/usr/bin/env bash
# Set up facexfer on a fresh machine (system library, virtualenv, package), then run a task.
#
#   ./run.sh demo [ARGS]   the main job (see README)
#   ./run.sh test [ARGS]   the test suite (what CI runs), with the tools it checks the outputs in: Chromium
#                          (apt), the Khronos glTF validator and three.js (npm, tests/js), Blender (bpy wheel),
#                          ffmpeg (imageio-ffmpeg wheel, for the MP4 of a capture), Dask distributed (batches)
#   ./run.sh bench [ARGS]  the full benchmark with its peers (installs the [bench] and [dask] extras), writes
#                          docs/benchmarks.md
#   ./run.sh setup         set-up only
#
# Environment: FACEXFER_VENV (default .venv), PYTHON (default python3).
set -euo pipefail
cd "$(dirname "$0")"
VENV=${FACEXFER_VENV:-.venv}
PYTHON=${PYTHON:-python3}

say() { echo "[run.sh] $*" >&2; }

apt_install() {  # apt_install WHY PACKAGE...
  local why=$1; shift
  if ! command -v apt-get >/dev/null; then
    say "$* not found and no apt-get: install them ($why) with your package manager"
    exit 1
  fi
  local sudo=""
  if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
  say "installing $* ($why)"
  if [ -z "${APT_UPDATED:-}" ]; then $sudo apt-get update -qq; APT_UPDATED=1; fi
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "$@" >/dev/null
}

fast_blas() {  # is the system's libblas.so.3 (the one CHOLMOD calls) OpenBLAS, MKL or BLIS?
  local lib
  lib=$(ldconfig -p 2>/dev/null | awk '/libblas\.so\.3 /{print $NF; exit}')
  [ -n "$lib" ] && readlink -f "$lib" | grep -qi -e openblas -e mkl -e blis
}

system_packages() {
  # scikit-sparse compiles against SuiteSparse's CHOLMOD headers.
  if [ ! -f /usr/include/suitesparse/cholmod.h ]; then apt_install "CHOLMOD for scikit-sparse" libsuitesparse-dev; fi
  # the fit's large systems factor supernodal, in dense blocks: on OpenBLAS in 45 ms, against 81 ms on the
  # reference BLAS that libsuitesparse-dev brings (docs/method.md); one thread, as the batch's workers share
  # the cores
  if ! fast_blas; then
    if command -v apt-get >/dev/null; then apt_install "a fast BLAS for CHOLMOD" libopenblas0-serial
    else say "tip: install OpenBLAS as the system BLAS: the fit's large factorisations take about half the time"; fi
  fi
}

test_tools() {
  # what users load the outputs in: three.js in Chromium, the Khronos glTF validator (both through node)
  if [ ! -x /usr/bin/chromium ]; then apt_install "three.js checks in headless Chromium" chromium; fi
  if ! command -v npm >/dev/null; then apt_install "the glTF validator and three.js" nodejs npm; fi
  local stamp=tests/js/node_modules/.facexfer-installed want
  want=$(sha256sum tests/js/package-lock.json | cut -d' ' -f1)
  if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    say "installing the glTF validator and three.js into tests/js/node_modules"
    npm ci --prefix tests/js --no-audit --no-fund --silent
    echo "$want" > "$stamp"
  fi
}

python_env() {  # python_env EXTRAS: the package with those extras (test; test,blender; test,bench)
  if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    say "facexfer needs Python 3.11 or newer; $PYTHON is $("$PYTHON" --version 2>&1)"; exit 1
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    say "creating virtualenv $VENV"
    "$PYTHON" -m venv "$VENV"
  fi
  local extras=${1:-test} stamp="$VENV/.facexfer-installed" hash had have=1 extra
  hash=$(sha256sum pyproject.toml | cut -d' ' -f1)
  had=$(cat "$stamp" 2>/dev/null || true)
  if [ "${had%% *}" != "$hash" ]; then have=0; fi
  for extra in ${extras//,/ }; do  # installed already with at least these extras?
    case ",${had#* }," in *",$extra,"*) ;; *) have=0 ;; esac
  done
  if [ "$have" = 0 ]; then
    say "installing facexfer and its dependencies ($extras) into $VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e ".[$extras]"
    echo "$hash $extras" > "$stamp"
  fi
}

task=${1:-}
shift || true
case "$task" in
  setup) system_packages; python_env ;;
  test) system_packages; test_tools; python_env test,gltf,blender,video,dask; exec "$VENV/bin/python" -m pytest "$@" ;;
  demo) system_packages; python_env; exec "$VENV/bin/facexfer" demo "$@" ;;
  bench)
    system_packages; python_env
    "$VENV/bin/python" -m pip install -q -e ".[test,bench,dask]"
    exec "$VENV/bin/facexfer" bench --json docs/benchmarks.json --doc docs/benchmarks.md "$@" ;;
  *) echo "usage: ./run.sh demo|test|bench|setup [ARGS]" >&2; exit 2 ;;
esac
