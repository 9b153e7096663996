"""The README tells the truth: its Python example runs, and CI runs its test command."""

import re

from conftest import REPO


def test_python_example_runs(ict_dir, monkeypatch, tmp_path):
    text = (REPO / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))  # never the network in tests
    monkeypatch.setenv("FACEXFER_CACHE", str(tmp_path / "cache"))
    exec(compile(code, "README.md", "exec"), {})


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    assert "./run.sh test" in readme
    assert [line for line in ci.splitlines() if line and not line.startswith(("#", "set ", "cd "))] == ["./run.sh test"]


def test_every_command_in_the_readme_parses():
    # the shell lines users copy: each must be a command the CLI accepts (parsed, not run)
    import shlex

    import pytest

    from facexfer.cli import build_parser

    lines = [line.split("#")[0].strip() for line in (REPO / "README.md").read_text().splitlines()
             if line.startswith(".venv/bin/facexfer ")]
    assert len(lines) >= 8
    parser = build_parser()
    for line in lines:
        try:
            parser.parse_args(shlex.split(line)[1:])
        except SystemExit:
            pytest.fail(f"README command does not parse: {line}")
