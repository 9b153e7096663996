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
