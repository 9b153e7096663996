"""Shared fixtures. The ICT Face Model and the scans are read from ../shared beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEXFER_SHARED", REPO.parent / "shared")) / "data"
ICT_DIR = SHARED / "ict-facekit"
SCANS_DIR = SHARED / "scans"


def _require(path: Path) -> Path:
    if path.is_dir():
        return path
    message = f"test data not found at {path} (set FACEXFER_SHARED to the folder holding data/)"
    if os.environ.get("CI"):
        pytest.fail(message)  # CI must never silently skip the data tests
    pytest.skip(message)


@pytest.fixture(scope="session", autouse=True)
def _own_cache(tmp_path_factory):
    """The suite's caches (built generics, downloads) go to a folder of its own, never the user's."""
    patch = pytest.MonkeyPatch()
    patch.setenv("FACEXFER_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    patch.undo()


@pytest.fixture(scope="session")
def ict_dir() -> Path:
    return _require(ICT_DIR)


@pytest.fixture(scope="session")
def scans_dir() -> Path:
    return _require(SCANS_DIR)


@pytest.fixture(scope="session")
def ict_generic(ict_dir):
    """The ICT skin generic, built once per session (treat as read-only)."""
    from facexfer import ict

    return ict.load_generic(ict_dir)


def grid_mesh(nx: int = 6, ny: int = 5, seed: int = 0):
    """A wavy open grid (V, F) with full-precision coordinates."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    V = np.column_stack([x.ravel(), y.ravel(), 0.1 * rng.standard_normal(nx * ny)])
    V += 1e-3 * rng.standard_normal(V.shape)  # no round numbers: round trips must keep every bit
    F = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            F += [[a, a + 1, a + nx + 1], [a, a + nx + 1, a + nx]]
    return V, np.array(F, dtype=np.int64)


@pytest.fixture
def grid():
    from facexfer import Mesh

    return Mesh(*grid_mesh())
