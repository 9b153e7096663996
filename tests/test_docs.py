"""The documentation builds with warnings as errors (every page, the API reference from the docstrings)."""

import shutil
import subprocess
import sys

from conftest import REPO


def test_docs_build_strict(tmp_path):
    site = tmp_path / "site"
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                            cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    api = (site / "api" / "index.html").read_text()
    for name in ("DeformationTransfer", "detect_landmarks", "CholeskySolver", "GenericModel", "make_individual"):
        assert name in api
    assert (site / "benchmarks" / "index.html").is_file() and (site / "method" / "index.html").is_file()
    shutil.rmtree(site)
