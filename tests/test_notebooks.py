"""The notebooks run top to bottom in this interpreter's kernel, and are committed without outputs.

Each notebook asserts its own figures (errors against the ground truth, pictures not blank), so running it
is a test of what it shows. The kernel gets the local ICT copy and a fresh cache, as a first-time user would
(built once, then loaded by the next notebook), and never the network.
"""

import os
import sys
import time

import nbformat
import pytest
from nbclient import NotebookClient

from conftest import REPO

NOTEBOOKS = REPO / "notebooks"
NAMES = ["01_quickstart.ipynb", "02_stages.ipynb", "03_paper.ipynb", "04_animate.ipynb"]
CELL_TIMEOUT = 300  # seconds per cell; each notebook takes well under a minute


def test_the_notebooks_are_there():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == NAMES
    readme = (NOTEBOOKS / "README.md").read_text()
    assert all(name in readme for name in NAMES)


def uncleared(nb) -> list:
    """Cells that keep outputs, execution counts or execution metadata."""
    return [i for i, cell in enumerate(nb.cells) if "execution" in cell.metadata
            or (cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None))]


@pytest.mark.parametrize("name", NAMES)
def test_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == "python3"
    assert uncleared(nb) == [], f"{name}: cells {uncleared(nb)} have outputs or execution counts; commit it cleared"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("facexfer-cache")  # shared by the notebooks, like a user's cache


@pytest.mark.parametrize("name", NAMES)
def test_runs_top_to_bottom(name, ict_dir, scans_dir, cache, tmp_path, monkeypatch):
    monkeypatch.setenv("FACEXFER_ICT_DIR", str(ict_dir))  # the local copy: never the network
    monkeypatch.setenv("FACEXFER_CACHE", str(cache))
    monkeypatch.setenv("FACEXFER_SHARED", str(scans_dir.parents[1]))  # the folder holding data/scans
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    # a first cell, in this copy only: the kernel is this interpreter (the project's venv under ./run.sh test,
    # not whatever a user-level "python3" kernelspec points at), working in tmp_path
    check = nbformat.v4.new_code_cell(
        "import os, sys\n"
        f"assert os.path.realpath(sys.prefix) == {os.path.realpath(sys.prefix)!r}, sys.executable\n"
        f"assert os.path.realpath(os.getcwd()) == {os.path.realpath(tmp_path)!r}, os.getcwd()")
    nb.cells.insert(0, check)
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT, allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    before = sorted(NOTEBOOKS.iterdir())
    start = time.perf_counter()
    try:
        client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    finally:
        nbformat.write(nb, tmp_path / name)  # the executed copy, to look at
    print(f"{name}: {time.perf_counter() - start:.1f} s")
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    pictures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(pictures) >= 2, f"{name} showed {len(pictures)} pictures"
    assert uncleared(nb)  # the check above does see outputs when a notebook has them
    assert sorted(NOTEBOOKS.iterdir()) == before  # nothing written beside the notebooks
