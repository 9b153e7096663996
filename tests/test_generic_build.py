"""A generic model built from the user's own meshes and landmarks (facexfer.build_generic, `facexfer generic build`)."""

import json

import numpy as np
import pytest

import facexfer
from facexfer import GenericModel, Mesh, ModelDataError, build_generic, write_mesh
from facexfer.cli import main

from conftest import grid_mesh

EYES = ["eye_outer_r", "eye_inner_r", "eye_inner_l", "eye_outer_l"]
#: On flat_grid: eye corners on its first row (vertices 0, 2, 3, 5) and one landmark on its last row, off their line.
BASE = {**dict(zip(EYES, (0, 2, 3, 5))), "top": 27}


def flat_grid():
    V, F = grid_mesh(6, 5)
    V[:, 2] = 0.0  # flat: a point above it is exactly its height off the surface
    return Mesh(V, F)


def write_model(folder, mesh, expressions, landmarks):
    """The files a user brings: neutral.obj, expressions/NAME.obj, landmarks.json."""
    (folder / "expressions").mkdir(parents=True)
    write_mesh(mesh, folder / "neutral.obj")
    for name, X in expressions.items():
        write_mesh(mesh.with_vertices(X), folder / "expressions" / f"{name}.obj")
    (folder / "landmarks.json").write_text(json.dumps(landmarks))
    return folder / "neutral.obj", folder / "expressions", folder / "landmarks.json"


def test_a_model_built_from_files_is_the_model_they_were_written_from(ict_generic, tmp_path):
    from facexfer import ict

    g = ict_generic
    names = ["mouthSmile_L", "eyeBlink_L", "jawOpen"]
    neutral, folder, lm = write_model(tmp_path, g.neutral, {n: g.expressions[n] for n in names},
                                      {name: v for name, v in ict.LANDMARKS})
    built = build_generic(neutral, folder, lm)
    assert np.array_equal(built.neutral.V, g.neutral.V) and np.array_equal(built.neutral.F, g.neutral.F)
    assert built.expression_names == sorted(names)  # a folder is taken in name order
    # OBJ keeps twelve significant digits (facexfer.obj.SIGNIFICANT)
    assert all(np.abs(built.expressions[n] - g.expressions[n]).max() <= 1e-11 * np.abs(g.neutral.V).max()
               for n in names)
    assert built.landmark_names == g.landmark_names
    assert np.array_equal(built.landmark_positions(), g.landmark_positions()) and built.w_eye == g.w_eye
    # a list of files is taken in its order; the neutral's own file in the folder is not an expression
    write_mesh(g.neutral, folder / "neutral.obj")
    listed = build_generic(folder / "neutral.obj", [folder / "jawOpen.obj", folder / "eyeBlink_L.obj"], lm)
    assert listed.expression_names == ["jawOpen", "eyeBlink_L"]
    assert build_generic(folder / "neutral.obj", folder, lm).expression_names == sorted(names)
    # so is it in a list, as a shell pattern over the folder gives it (under another spelling of its path too)
    pattern = sorted(folder.glob("*.obj"))
    assert folder / "neutral.obj" in pattern
    assert build_generic(folder / "neutral.obj", pattern, lm).expression_names == sorted(names)
    assert build_generic(folder / "neutral.obj", [folder / ".." / folder.name / "neutral.obj", folder / "jawOpen.obj"],
                         lm).expression_names == ["jawOpen"]


def test_landmarks_given_as_points_are_snapped_onto_the_surface():
    mesh = flat_grid()
    V = mesh.V
    # eye corners as vertices 0, 2, 3, 5; a landmark as a point inside triangle 7, 1e-3 above the plane
    inside = V[mesh.F[7]].T @ np.array([0.2, 0.3, 0.5])
    lm = {**dict(zip(EYES, (0, 2, 3, 5))), "mid": (inside + [0, 0, 1e-3]).tolist(), "top": 27}
    g = build_generic(mesh, {"up": V + [0, 0, 0.1]}, lm)
    P = g.landmark_positions()
    assert np.allclose(P[4], inside, atol=1e-12) and g.landmark_faces[4] == 7
    assert np.allclose(g.landmark_bary[4], [0.2, 0.3, 0.5], atol=1e-12)
    assert np.array_equal(P[:4], V[[0, 2, 3, 5]])  # vertex landmarks are exact
    # a point off the surface by more than LANDMARK_SNAP w_eye is refused, with its distance
    off = {**lm, "mid": (inside + [0, 0, 0.2 * g.w_eye]).tolist()}
    with pytest.raises(ModelDataError, match=r"landmark 'mid' lies 0.2 w_eye from the neutral's surface"):
        build_generic(mesh, {"up": V}, off)


def test_the_built_model_transfers_its_expressions_onto_its_own_neutral(ict_generic, tmp_path):
    from facexfer import ict

    g = ict_generic
    neutral, folder, lm = write_model(tmp_path / "in", g.neutral, {"jawOpen": g.expressions["jawOpen"]},
                                      {name: v for name, v in ict.LANDMARKS})
    out = tmp_path / "generic.npz"
    assert main(["generic", "build", str(neutral), "--expressions", str(folder), "--landmarks", str(lm),
                 "-o", str(out)]) == 0
    built = GenericModel.load(out)
    assert set(ict_generic_cache_keys(g)) <= set(built.cache)  # precomputed as `ict build` does
    D = g.expressions["jawOpen"] - g.neutral.V
    # given its own landmarks, the transfer onto the model's own neutral is its expression (the identity)
    r = facexfer.transfer(built, built.neutral, landmarks=built.landmark_positions())
    assert np.linalg.norm(r.expressions["jawOpen"] - g.neutral.V - D) < 1e-6 * np.linalg.norm(D)
    # and the command, which detects them, comes close (detection on the generic itself is not exact)
    assert main(["transfer", str(out), str(neutral), "-o", str(tmp_path / "res")]) == 0
    got = facexfer.read_mesh(tmp_path / "res" / "jawOpen.obj").V
    assert np.linalg.norm(got - g.neutral.V - D) < 1e-2 * np.linalg.norm(D)


def ict_generic_cache_keys(g):
    from facexfer.pipeline import precompute

    model = GenericModel(neutral=g.neutral, expressions={"jawOpen": g.expressions["jawOpen"]},
                         landmark_names=g.landmark_names, landmark_faces=g.landmark_faces,
                         landmark_bary=g.landmark_bary)
    precompute(model)
    return model.cache


def _files(tmp_path, mesh=None, expressions=None, landmarks=None):
    mesh = mesh or flat_grid()
    exprs = {"up": mesh.V + [0, 0, 0.1]} if expressions is None else expressions
    lm = BASE if landmarks is None else landmarks
    return write_model(tmp_path, mesh, exprs, lm)


def test_every_error_names_its_input(tmp_path):
    mesh = flat_grid()
    neutral, folder, lm = _files(tmp_path)
    V = mesh.V
    # an expression with other vertices, or other faces
    write_mesh(Mesh(V[:-1], mesh.F[:-4]), folder / "short.obj")
    with pytest.raises(ModelDataError, match=r"expression 'short' \(.*short.obj\): 29 vertices, but .*neutral.obj "
                                             r"has 30"):
        build_generic(neutral, folder, lm)
    (folder / "short.obj").unlink()
    F2 = mesh.F.copy()
    F2[3] = F2[3][[0, 2, 1]]
    write_mesh(Mesh(V, F2), folder / "turned.obj")
    with pytest.raises(ModelDataError, match=r"expression 'turned'.*faces differ.*face 3 is"):
        build_generic(neutral, folder, lm)
    (folder / "turned.obj").unlink()
    # two files, one name; an empty folder; no folder; a list entry that is not a mesh file
    write_mesh(mesh.with_vertices(V), folder / "up.ply")
    with pytest.raises(ModelDataError, match=r"two expressions named 'up'"):
        build_generic(neutral, folder, lm)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    with pytest.raises(ModelDataError, match=r"empty: no expression meshes in it"):
        build_generic(neutral, empty, lm)
    with pytest.raises(ModelDataError, match=r"missing: no such folder"):
        build_generic(neutral, tmp_path / "missing", lm)
    with pytest.raises(ModelDataError, match=r"notes.txt: not a mesh file name"):
        build_generic(neutral, [empty / "notes.txt"], lm)
    with pytest.raises(ModelDataError, match=r"nosuchdir: no such folder or file"):  # as the command passes it
        build_generic(neutral, [tmp_path / "nosuchdir"], lm)
    with pytest.raises(ModelDataError, match=r"gone.obj: no such file"):
        build_generic(neutral, [tmp_path / "gone.obj"], lm)
    # hidden files are not expressions (macOS's ._up.obj beside up.obj); one file alone is a list of one
    (folder / "up.ply").unlink()
    (folder / "._up.obj").write_bytes(b"\x00\x05\x16\x07")
    (folder / ".draft.obj").write_text((folder / "up.obj").read_text())
    assert build_generic(neutral, folder, lm).expression_names == ["up"]
    assert build_generic(neutral, folder / "up.obj", lm).expression_names == ["up"]
    with pytest.raises(ModelDataError, match=r"no expressions given"):
        build_generic(neutral, [], lm)
    with pytest.raises(ModelDataError, match=r"neutral must be a facexfer.Mesh or the path"):
        build_generic(V, {"up": V}, lm)


@pytest.mark.parametrize("landmarks, message", [
    ({"eye_outer_r": 0, "eye_inner_r": 2, "eye_inner_l": 3}, r"missing the eye corners eye_outer_l"),
    ({**BASE, "chin": 30}, r"landmark 'chin' is vertex 30, outside the neutral's 30 "
                                                     r"vertices \(0 to 29\)"),
    ({**BASE, "chin": "tip"}, r"landmark 'chin' is 'tip'; expected a vertex index"),
    ({**BASE, "chin": [1, 2]}, r"landmark 'chin' is \[1, 2\]; expected"),
    ({**BASE, "chin": True}, r"landmark 'chin' is True; expected"),
    ({**dict(zip(EYES, (0, 0, 3, 3))), "top": 27}, r"the eye corners coincide"),
    ({**dict(zip(EYES, (0, 2, 2, 5))), "top": 27}, r"landmarks 'eye_inner_r' and 'eye_inner_l' are at the same place"),
    ({**BASE, "nose_tip": 27}, r"landmarks 'top' and 'nose_tip' are at the same place on the neutral; each"),
    ([0, 2, 3, 5], r"expected an object of landmark name -> vertex index or \[x, y, z\]; got list"),
    ({}, r"expected an object .*; got dict \(empty\)"),
])
def test_landmark_errors(tmp_path, landmarks, message):
    mesh = flat_grid()
    path = tmp_path / "lm.json"
    path.write_text(json.dumps(landmarks))
    with pytest.raises(ModelDataError, match=r"lm.json: " + message):
        build_generic(mesh, {"up": mesh.V}, path)


def test_a_neutral_that_is_not_one_clean_surface_is_refused():
    """Split (unwelded) vertices, faces wound against their neighbours, separate parts: a scan's fit takes them,
    but a generic's vertices are its correspondence and every part of it would be fitted as skin."""
    mesh = flat_grid()
    V, F = mesh.V, mesh.F
    cases = {"1 vertex repeats another's position": (np.vstack([V, V[7]]), np.where(F == 7, 30, F)),
             "3 faces are wound against their neighbours": (V, np.vstack([F[:-3], F[-3:, ::-1]])),
             "it is 2 separate parts": (np.vstack([V, V[:3] + [0, 0, 5.0]]), np.vstack([F, [[30, 31, 32]]]))}
    for said, (V2, F2) in cases.items():
        with pytest.raises(ModelDataError, match=r"the neutral mesh: a generic's neutral must be one clean surface, "
                                                 r"its skin: .*" + said + r".*Merge by Distance"):
            build_generic(Mesh(V2, F2, tolerant=True), {"up": V2}, BASE)
    assert build_generic(mesh, {"up": V}, BASE).neutral.n_vertices == 30


def test_an_expression_in_another_unit_is_refused():
    mesh = flat_grid()
    with pytest.raises(ModelDataError, match=r"expression 'mm' moves a vertex [\d.]+ w_eye from the neutral .* another "
                                             r"unit or frame"):
        build_generic(mesh, {"ok": mesh.V + [0, 0, 1.0], "mm": mesh.V * 10.0}, BASE)
    assert build_generic(mesh, {"ok": mesh.V + [0, 0, 1.0]}, BASE).expression_names == ["ok"]  # 2.5 w_eye


def test_landmarks_on_one_line_are_refused():
    # the eye corners alone cannot fix the face's rotation about the line through them
    mesh = flat_grid()
    with pytest.raises(ModelDataError, match=r"lie nearly on one line .* add landmarks away from the line between "
                                             r"the eyes"):
        build_generic(mesh, {"up": mesh.V}, dict(zip(EYES, (0, 2, 3, 5))))
    assert build_generic(mesh, {"up": mesh.V}, BASE).landmark_names == EYES + ["top"]


def test_landmark_file_errors(tmp_path):
    mesh = flat_grid()
    with pytest.raises(ModelDataError, match=r"nothing.json: no such file"):
        build_generic(mesh, {"up": mesh.V}, tmp_path / "nothing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ModelDataError, match=r"bad.json: not readable as JSON"):
        build_generic(mesh, {"up": mesh.V}, tmp_path / "bad.json")


def test_the_command_refuses_to_write_over_its_input(tmp_path, capsys):
    neutral, folder, lm = _files(tmp_path)
    assert main(["generic", "build", str(neutral), "--expressions", str(folder), "--landmarks", str(lm),
                 "-o", str(lm)]) == 1
    assert "one of this command's inputs" in capsys.readouterr().err and json.loads(lm.read_text())["eye_outer_r"] == 0  # untouched
    assert main(["generic", "build", str(neutral), "--expressions", str(folder / "up.obj"), "--landmarks",
                 str(tmp_path / "none.json"), "-o", str(tmp_path / "g.npz")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("facexfer: error:") and "none.json: no such file" in err
    assert not (tmp_path / "g.npz").exists()


def test_arguments_of_the_wrong_kind_are_named():
    mesh = flat_grid()
    with pytest.raises(ModelDataError, match=r"expressions must be a folder of mesh files, a list of them, or a dict"
                                             r".*; got NoneType"):
        build_generic(mesh, None, BASE)
    with pytest.raises(ModelDataError, match=r"got ndarray"):
        build_generic(mesh, np.zeros((2, 30, 3)), BASE)
    with pytest.raises(ModelDataError, match=r"a list of expressions must hold mesh file paths .*; got ndarray"):
        build_generic(mesh, [mesh.V], BASE)
    with pytest.raises(ModelDataError, match=r"metadata must be a dict; got list"):
        build_generic(mesh, {"up": mesh.V}, BASE, metadata=[1])
    with pytest.raises(ModelDataError, match=r"metadata must be JSON-serialisable \(it is saved with the model\)"):
        build_generic(mesh, {"up": mesh.V}, BASE, metadata={"when": object()})


def test_the_neutrals_texture_coordinates_are_the_models(tmp_path):
    mesh = flat_grid()
    uv = mesh.V[:, :2] / mesh.V[:, :2].max()
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.V] + [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.F]
    (tmp_path / "neutral.obj").write_text("\n".join(lines) + "\n")
    model = build_generic(tmp_path / "neutral.obj", {"up": mesh.V}, BASE)
    assert np.allclose(model.uv[0], uv, atol=1e-6) and np.array_equal(model.uv[1], mesh.F)
    model.save(tmp_path / "g.npz")
    assert np.array_equal(GenericModel.load(tmp_path / "g.npz").uv[1], mesh.F)
    assert build_generic(mesh, {"up": mesh.V}, BASE).uv is None  # none given, none made up


def test_a_generic_built_z_up_is_read_z_up(ict_generic):
    """The face's left, up and forward come from the model (eye corners, the surface's normal between the eyes),
    not from its coordinates' +Y and +Z: a generic exported Z-up reports a Y-up head as Y-up, and its own
    Z-up neutral gets the glTF node that stands it upright."""
    from facexfer.geometry import rotation_matrix
    from facexfer.pipeline import _upright

    g = ict_generic
    assert np.array_equal(g.axes, np.eye(3))
    Q = rotation_matrix([1.0, 0.0, 0.0], np.radians(90.0))  # +Y to +Z, as Blender's Z-up export
    turned = GenericModel(neutral=Mesh(g.neutral.V @ Q.T, g.neutral.F), expressions={},
                          landmark_names=g.landmark_names, landmark_faces=g.landmark_faces,
                          landmark_bary=g.landmark_bary)
    assert np.allclose(turned.axes, Q, atol=1e-12)
    assert _upright(Q.T, turned.axes) == (None, None)  # fitted onto a Y-up head: nothing to stand up
    node, said = _upright(np.eye(3), turned.axes)  # onto its own Z-up neutral
    assert np.allclose(node, Q.T) and "the face's up is the file's +Z" in said
    tilted = rotation_matrix([0.2, 1.0, 0.3], np.radians(40.0))  # off every axis: the model's own frame
    off = GenericModel(neutral=Mesh(g.neutral.V @ tilted.T, g.neutral.F), expressions={},
                       landmark_names=g.landmark_names, landmark_faces=g.landmark_faces, landmark_bary=g.landmark_bary)
    assert np.degrees(np.arccos(np.clip((np.trace(off.axes.T @ tilted) - 1) / 2, -1, 1))) < 2.0
