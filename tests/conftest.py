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


def checker_png(path, size: int = 256, cells: int = 8):
    """A colourful checker texture (each cell its own colour), written as PNG with Pillow."""
    from PIL import Image

    y, x = np.mgrid[0:size, 0:size] * cells // size
    rgb = np.stack([(x * 37 + 40) % 256, (y * 59 + 90) % 256, ((x + y) % 2) * 200 + 30], axis=-1).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return path


@pytest.fixture(scope="session")
def textured_head(ict_dir, tmp_path_factory):
    """A game head as users bring one: the ICT skin in millimetres, as quads with the model's own texture
    coordinates (UV seams included), a normal per vertex (``f v/vt/vn``), an MTL with a texture image."""
    import gzip

    from facexfer.mesh import vertex_normals

    text = gzip.decompress((ict_dir / "FaceXModel" / "generic_neutral_mesh.obj.gz").read_bytes()).decode()
    skin = 11248
    verts, uvs, faces = [], [], []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v" and len(verts) < skin:
            verts.append([10.0 * float(p) for p in parts[1:4]])
        elif parts[0] == "vt":
            uvs.append(line)
        elif parts[0] == "f":
            corners = [tuple(int(i) for i in c.split("/")[:2]) for c in parts[1:]]
            if all(v <= skin for v, _ in corners):
                faces.append(corners)
    V = np.array(verts)
    tri = np.array([[f[0][0], f[i][0], f[i + 1][0]] for f in faces for i in range(1, len(f) - 1)]) - 1
    N = vertex_normals(V, tri)
    folder = tmp_path_factory.mktemp("textured")
    lines = ["# a textured head for facexfer's tests", "mtllib head.mtl", "o head"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    lines += uvs
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in N.tolist()]
    lines += ["usemtl skin", "s 1"]
    lines += ["f " + " ".join(f"{v}/{t}/{v}" for v, t in f) for f in faces]
    (folder / "head.obj").write_text("\n".join(lines) + "\n")
    (folder / "head.mtl").write_text("newmtl skin\nKd 0.9 0.8 0.7\nmap_Kd textures/skin.png\n")
    checker_png(folder / "textures" / "skin.png")
    return folder / "head.obj"


@pytest.fixture(scope="session", autouse=True)
def _every_glb_is_validated(tmp_path_factory):
    """Every .glb facexfer writes during the tests goes through the Khronos glTF validator at the end: 0
    errors and 0 warnings (those a test corrupted on purpose afterwards, no longer as written, are left out)."""
    import hashlib
    import shutil

    from facexfer import gltf

    kept = tmp_path_factory.mktemp("every-glb")
    written = {}
    real = gltf.write_glb

    def recording(path, *args, **kwargs):
        out = real(path, *args, **kwargs)
        copy = kept / f"{len(written)}-{Path(path).name}"
        try:
            os.link(path, copy)  # kept as written, wherever its folder is moved or removed
        except OSError:
            shutil.copyfile(path, copy)
        written[copy] = hashlib.sha256(copy.read_bytes()).hexdigest()
        return out

    patch = pytest.MonkeyPatch()
    patch.setattr(gltf, "write_glb", recording)
    yield
    patch.undo()
    from tools import validate_glb

    same = [p for p, digest in written.items() if p.is_file() and hashlib.sha256(p.read_bytes()).hexdigest() == digest]
    if not same:
        return
    bad = [r for r in validate_glb(*same) if r["numErrors"] or r["numWarnings"]]
    assert not bad, f"{len(bad)} of the {len(same)} .glb files the tests wrote fail the Khronos validator: {bad[:3]}"
