"""A result in the generic's topology: the fitted generic and its expressions, with the generic's faces and
texture coordinates exactly (a registered mesh), and its openings where a scan is closed. (The ICT generic's
interior after its skin: tests/test_interior.py.)"""

import json

import numpy as np
import pytest

import facexfer
from facexfer.cli import main

from tools import blender_import

NAMES = ["jawOpen", "eyeBlink_L"]


def _edges(F):
    return np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])


def _lengths(V, E):
    return np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)


@pytest.fixture(scope="module")
def scan_result(ict_generic, scans_dir, tmp_path_factory):
    """NIOSH medium, a scan closed at the mouth and the eyes, written in both topologies."""
    scan = facexfer.read_mesh(scans_dir / "niosh" / "NIOSH_medium_20k.stl")
    r = facexfer.transfer(ict_generic, scan, expressions=NAMES)
    out = tmp_path_factory.mktemp("topology") / "both"
    r.save(out, topology="both")
    return r, out


def test_the_generic_topology_is_the_generics_exactly(ict_generic, scan_result):
    r, out = scan_result
    g = ict_generic
    n, m = g.neutral.n_vertices, g.neutral.n_faces
    neutral = facexfer.read_mesh(out / "generic" / "neutral.obj")
    # the skin first, then the generic's interior (tests/test_interior.py)
    assert neutral.n_vertices == n + len(g.interior.V) and np.array_equal(neutral.F[:m], g.neutral.F)
    corner = neutral.appearance.corner_uv[:m]
    assert np.abs(neutral.appearance.uv[corner] - g.uv[0][g.uv[1]]).max() < 1e-6
    assert np.abs(neutral.V[:n] - r.deformed.V).max() < 1e-6 * r.fit.w_eye  # the fit, as it is
    for name in NAMES:
        X = facexfer.read_mesh(out / "generic" / f"{name}.obj")
        assert np.abs(X.V[:n] - (r.deformed.V + r.generic_expressions[name])).max() < 1e-6 * r.fit.w_eye
    # the target's topology stays in the folder, as without the option
    assert facexfer.read_mesh(out / "neutral.obj").n_vertices == r.target.n_vertices
    assert json.loads((out / "landmarks.json").read_text())["topology"] == "both"


def test_jaw_open_opens_the_generic_topology_without_stretching(ict_generic, scan_result, scans_dir):
    """The scan is closed at the lips: its own topology stretches across them; the generic's opens, its edges
    within 3 times the generic's own jawOpen's (scaled to the individual)."""
    r, out = scan_result
    g = ict_generic
    E = _edges(g.neutral.F)
    s = r.fit.w_eye / g.w_eye
    opened = facexfer.read_mesh(out / "generic" / "jawOpen.obj").V[:g.neutral.n_vertices]
    assert (_lengths(opened, E) / _lengths(g.expressions["jawOpen"] * s, E)).max() <= 3.0
    scan = facexfer.read_mesh(scans_dir / "niosh" / "NIOSH_medium_20k.stl")
    Et = _edges(scan.F)
    stretched = _lengths(facexfer.read_mesh(out / "jawOpen.obj").V, Et) / _lengths(scan.V, Et)
    assert stretched.max() > 3.0  # what the generic's topology is for


def test_the_generic_onto_itself_gives_its_own_expressions(ict_generic, tmp_path):
    g = ict_generic
    r = facexfer.transfer(g, facexfer.Mesh(g.neutral.V * 10.0, g.neutral.F), expressions=NAMES)
    with pytest.warns(UserWarning, match=r"its texture coordinates are split at seams .* \(the generic's topology\)"):
        r.save(tmp_path / "self", topology="generic", format="ply")  # the generic's UVs have seams: said
    assert not (tmp_path / "self" / "generic").exists()
    for n in NAMES:
        X = facexfer.read_mesh(tmp_path / "self" / f"{n}.ply").V[:g.neutral.n_vertices]
        D, D0 = X - r.deformed.V, (g.expressions[n] - g.neutral.V) * 10.0
        assert np.linalg.norm(D - D0) <= 0.01 * np.linalg.norm(D0), n


@pytest.mark.heavy
def test_blender_imports_the_generic_topology_with_uvs(scan_result):
    _, out = scan_result
    got = blender_import(out / "generic" / "expressions.glb", key="jawOpen")
    assert got["meshes"] == 1 and got["shape_keys"] == ["Basis", *NAMES] and got["uv_layers"]
    assert np.abs(np.array(got["displacement"])).max() > 0


def test_the_command_line_and_the_batch_pass_the_topology(scans_dir, tmp_path):
    scan = scans_dir / "niosh" / "NIOSH_medium_20k.stl"
    assert main(["transfer", "ict", str(scan), "-o", str(tmp_path / "one"), "--expressions", "jawOpen",
                 "--format", "glb", "--topology", "generic"]) == 0
    info = json.loads((tmp_path / "one" / "landmarks.json").read_text())
    assert info["topology"] == "generic" and not list((tmp_path / "one").glob("*.obj"))
    assert main(["batch", "ict", str(scan), "-o", str(tmp_path / "many"), "--workers", "0", "--expressions",
                 "jawOpen", "--format", "obj", "--topology", "both"]) == 0
    head = tmp_path / "many" / "NIOSH_medium_20k"
    assert facexfer.read_mesh(head / "generic" / "neutral.obj").n_vertices == 26719  # the ICT head, complete
    assert facexfer.read_mesh(head / "neutral.obj").n_vertices == facexfer.read_mesh(scan).n_vertices


def test_a_topology_that_is_not_one_is_refused(scan_result, tmp_path):
    r, _ = scan_result
    with pytest.raises(facexfer.FacexferError, match="unknown topology 'mesh'; expected one of target, generic"):
        r.save(tmp_path / "x", topology="mesh")
    assert not (tmp_path / "x").exists()
    bare = facexfer.TransferResult(**{**r.__dict__, "generic_expressions": {}})
    with pytest.raises(facexfer.FacexferError, match="needs the fitted generic's expressions"):
        bare.save(tmp_path / "y", topology="generic")
    from facexfer import ict
    from facexfer.batch import run_batch

    with pytest.raises(facexfer.FacexferError, match="unknown topology 'mesh'"):
        run_batch(ict.generic_file(), [tmp_path], tmp_path / "z", topology="mesh")
