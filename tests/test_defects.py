"""What real scans carry is fitted around, not refused and not mended in the user's mesh: a face repeating a
vertex, a face without area, duplicated faces, faces wound the other way, non-manifold edges. Each head gives
the clean head's expressions, keeps its vertices and faces exactly, and names what was tolerated. A generic
must still be clean."""

import numpy as np
import pytest

import facexfer
from facexfer.cli import main
from facexfer.mesh import fitting_surface

NAMES = ["jawOpen", "mouthClose", "eyeBlink_L"]


@pytest.fixture(scope="module")
def clean(ict_generic):
    g = ict_generic
    V = g.neutral.V * [1.03, 0.98, 1.0] * 10.0
    return V, g.neutral.F, facexfer.transfer(g, facexfer.Mesh(V, g.neutral.F), expressions=NAMES)


def _defects(V, F):
    rng = np.random.default_rng(1)
    n = len(V)
    flipped = F.copy()
    some = rng.choice(len(F), 30, replace=False)
    flipped[some] = flipped[some][:, ::-1]
    low = V[F].mean(axis=1)[:, 1] < np.quantile(V[F].mean(axis=1)[:, 1], 0.4)
    lower = F.copy()
    lower[low] = lower[low][:, ::-1]
    fins = np.vstack([V, V[F[:5, 0]] + [0.0, 0.0, 0.7] + np.arange(5)[:, None] * 0.01])
    return {
        "a face repeating a vertex": (V, np.vstack([F, [[0, 1, 1]]]), "1 face repeats a vertex"),
        "a face without area": (np.vstack([V, (V[0] + V[1]) / 2]), np.vstack([F, [[0, 1, n]]]), "1 face has no area"),
        "a face without area, listed first": (np.vstack([V, (V[0] + V[1]) / 2]), np.vstack([[[0, 1, n]], F]),
                                              "1 face has no area"),
        "300 duplicated faces": (V, np.vstack([F, F[rng.choice(len(F), 300, replace=False)]]),
                                 "300 faces repeat another face's corners"),
        "30 faces wound the other way": (V, flipped, "30 faces are wound against their neighbours"),
        "the lower 40% wound the other way": (V, lower, f"{int(low.sum())} faces are wound against"),
        "5 non-manifold edges": (fins, np.vstack([F, [[F[k, 0], F[k, 1], n + k] for k in range(5)]]),
                                 "5 non-manifold edges"),
        "20 unreferenced vertices": (np.vstack([V, V[:20] + 0.5]), F, "20 vertices are in no face that is fitted"),
    }


CASES = ["a face repeating a vertex", "a face without area", "a face without area, listed first", "300 duplicated faces",
         "30 faces wound the other way",
         "the lower 40% wound the other way", "5 non-manifold edges", "20 unreferenced vertices"]


@pytest.mark.parametrize("case", CASES)
def test_a_defect_is_fitted_around_and_named(ict_generic, clean, case):
    V, F, ref = clean
    Vd, Fd, said = _defects(V, F)[case]
    if "wound" not in case and "unreferenced" not in case:  # a Mesh is strict unless told that a scan's defects may be in it
        with pytest.raises(facexfer.MeshError):
            facexfer.Mesh(Vd, Fd)
    given = facexfer.Mesh(Vd, Fd, tolerant=True)
    before = (given.V.copy(), given.F.copy())
    r = facexfer.transfer(ict_generic, given, expressions=NAMES)
    assert r.target is given and np.array_equal(given.V, before[0]) and np.array_equal(given.F, before[1])
    assert any(said in t for t in r.tolerated), r.tolerated
    for lm in (r.landmarks, r.landmarks_first_pass):  # on the faces of the mesh as given, in its corners' order
        on = np.einsum("kj,kji->ki", lm.barycentric, given.V[given.F[lm.faces]])
        assert np.abs(on - lm.positions).max() < 1e-9 * np.abs(V).max(), case
    for n in NAMES:  # the clean head's motion, at the clean head's vertices
        D, D0 = r.expressions[n][:len(V)] - V, ref.expressions[n] - V
        assert r.expressions[n].shape == Vd.shape and np.isfinite(r.expressions[n]).all()
        assert np.linalg.norm(D - D0) <= 0.03 * np.linalg.norm(D0), (case, n)


def test_landmarks_on_an_unwelded_mesh_with_a_face_left_out(ict_generic, clean):
    # every face with its own corners (welded for the fit) and a face that repeats a vertex, first: the landmarks'
    # faces and barycentric coordinates are the given mesh's
    V, F, _ = clean
    Vs, Fs = V[F].reshape(-1, 3), np.arange(3 * len(F)).reshape(-1, 3)
    given = facexfer.Mesh(Vs, np.vstack([[[0, 0, 1]], Fs]), tolerant=True)
    r = facexfer.transfer(ict_generic, given, expressions=["jawOpen"])
    for lm in (r.landmarks, r.landmarks_first_pass):
        on = np.einsum("kj,kji->ki", lm.barycentric, given.V[given.F[lm.faces]])
        assert np.abs(on - lm.positions).max() < 1e-9 * np.abs(V).max() and (lm.faces > 0).all()


def test_a_clean_mesh_is_fitted_as_it_is(clean):
    V, F, _ = clean
    m = facexfer.Mesh(V, F)
    surface, index, tolerated = fitting_surface(m)
    assert surface is m and index is None and tolerated == []


def test_the_fitting_surface_keeps_the_winding_most_of_a_patch_has(clean):
    V, F, _ = clean
    flipped = F.copy()
    flipped[:10] = flipped[:10, ::-1]  # the first faces, where bfs_orient starts its patch
    surface, _, tolerated = fitting_surface(facexfer.Mesh(V, flipped, tolerant=True))
    assert np.array_equal(surface.F[10:], F[10:]) and tolerated == [
        "10 faces are wound against their neighbours: fitted turned, kept as they are in the outputs"]
    inside_out = facexfer.Mesh(V, F[:, ::-1].copy(), tolerant=True)  # all of it: consistent, left as it is
    assert fitting_surface(inside_out)[0] is inside_out


def test_a_scan_file_with_defects_through_the_command_line(ict_generic, clean, tmp_path, capsys):
    V, F, _ = clean
    Vd, Fd, _ = _defects(V, F)["a face without area"]
    path = tmp_path / "scan.ply"
    facexfer.write_mesh(facexfer.Mesh(Vd, Fd, tolerant=True), path)
    model = tmp_path / "g.npz"
    ict_generic.save(model)
    assert main(["transfer", str(model), str(path), "-o", str(tmp_path / "out"), "--expressions", "jawOpen",
                 "--format", "ply"]) == 0
    said = capsys.readouterr()
    assert "tolerated: 1 face has no area" in said.out and "1 face has no area" in said.err
    back = facexfer.read_mesh(tmp_path / "out" / "jawOpen.ply")
    assert np.array_equal(back.F, Fd) and back.n_vertices == len(Vd)  # every face, the degenerate one too


def test_a_generic_must_be_clean(ict_generic, tmp_path):
    g = ict_generic
    path = tmp_path / "neutral.ply"
    facexfer.write_mesh(facexfer.Mesh(g.neutral.V, np.vstack([g.neutral.F, [[0, 1, 1]]]), tolerant=True), path)
    with pytest.raises(facexfer.MeshError, match=r"neutral\.ply: 1 degenerate face repeats a vertex"):
        facexfer.build_generic(path, {"jawOpen": g.expressions["jawOpen"]}, {})
