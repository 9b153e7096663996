"""The generic's interior (eyeballs, teeth, gums, sockets, lashes) placed for the individual in a generic-topology
result: rigid parts move rigidly, eyeballs sit clear of the fitted lids, teeth behind the fitted lips, the
generic onto itself gives its own interior."""

import numpy as np
import pytest

import facexfer
from facexfer.geometry import fit_similarity
from facexfer.interior import EYE_CLEARANCE, LIP_MARGIN, _inside_depth, _lip_margin, _part_surface, \
    place_interior, still_parts

from tools import blender_import

NAMES = ["jawOpen", "mouthClose", "eyeBlink_L", "eyeLookUp_L", "eyeLookIn_R"]


@pytest.fixture(scope="module")
def scan(ict_generic, scans_dir, tmp_path_factory):
    r = facexfer.transfer(ict_generic, facexfer.read_mesh(scans_dir / "niosh" / "NIOSH_large_20k.stl"),
                          expressions=NAMES)
    out = tmp_path_factory.mktemp("interior") / "head"
    r.save(out, topology="generic")
    placed = place_interior(ict_generic, r.deformed.V, r.fit.alignment,
                            {n: r.generic_expressions[n] for n in NAMES}, r.fit.w_eye)
    return r, placed, out


def test_the_ict_generic_has_its_interior(ict_generic, tmp_path):
    inner = ict_generic.interior
    assert ict_generic.neutral.n_vertices + len(inner.V) == 26719  # PROVENANCE.md: the whole ICT neutral
    assert [n for n, rigid in zip(inner.names, inner.rigid) if rigid] == ["upper_teeth", "lower_teeth", "eyeball_l",
                                                                          "eyeball_r"]
    back = facexfer.GenericModel.load(ict_generic.save(tmp_path / "g.npz")).interior
    assert np.array_equal(back.V, inner.V) and np.array_equal(back.F, inner.F) and back.names == inner.names
    assert all(np.array_equal(back.expressions[n], inner.expressions[n]) for n in NAMES)
    assert np.array_equal(back.corner_uv, inner.corner_uv)


def test_the_complete_head_is_the_generics_topology(ict_generic, scan):
    r, placed, out = scan
    g, inner = ict_generic, ict_generic.interior
    head = facexfer.read_mesh(out / "neutral.obj")
    assert head.n_vertices == g.neutral.n_vertices + len(inner.V)
    assert np.array_equal(head.F, np.vstack([g.neutral.F, inner.F]))
    assert np.abs(head.V[:g.neutral.n_vertices] - r.deformed.V).max() < 1e-6 * r.fit.w_eye
    assert np.abs(head.V[g.neutral.n_vertices:] - placed.V).max() < 1e-6 * r.fit.w_eye
    corner = head.appearance.corner_uv
    assert np.allclose(head.appearance.uv[corner[:g.neutral.n_faces]], g.uv[0][g.uv[1]], atol=1e-6)
    assert np.allclose(head.appearance.uv[corner[g.neutral.n_faces:]], inner.uv[inner.corner_uv], atol=1e-6)


def test_rigid_parts_move_rigidly_and_as_the_generics_do(ict_generic, scan):
    r, placed, _ = scan
    inner, w = ict_generic.interior, r.fit.w_eye
    for k, (name, rigid) in enumerate(zip(inner.names, inner.rigid)):
        if not rigid:
            continue
        rows = inner.vertices(name)
        for n in [None] + NAMES:
            X = placed.V[rows] + (placed.expressions[n][rows] if n else 0.0)
            S = fit_similarity(inner.V[rows], X)
            assert np.linalg.norm(S.apply(inner.V[rows]) - X, axis=1).max() <= 1e-3 * w, (name, n)
    # the lower teeth turn with the jaw in jawOpen, the upper teeth stay, as the generic's do
    lower, upper = inner.vertices("lower_teeth"), inner.vertices("upper_teeth")
    assert np.linalg.norm(placed.expressions["jawOpen"][lower], axis=1).mean() > 0.3 * w
    assert np.abs(placed.expressions["jawOpen"][upper]).max() < 1e-3 * w


def test_eyeballs_sit_clear_of_the_fitted_lids(ict_generic, scan):
    r, placed, _ = scan
    g, inner, w = ict_generic, ict_generic.interior, r.fit.w_eye
    for name in ("eyeball_l", "eyeball_r"):
        rows = inner.vertices(name)
        F = _part_surface(g, rows)
        centre = inner.V[rows].mean(axis=0)
        around = np.flatnonzero(np.linalg.norm(g.neutral.V - centre, axis=1) <= 2.0 * np.linalg.norm(
            inner.V[rows] - centre, axis=1).max())
        for n in [None] + NAMES:
            own = _inside_depth((g.expressions[n] if n else g.neutral.V)[around],
                                (inner.expressions[n] if n else inner.V)[rows], F).max() / g.w_eye
            skin = r.deformed.V + (r.generic_expressions[n] if n else 0.0)
            eye = placed.V[rows] + (placed.expressions[n][rows] if n else 0.0)
            assert _inside_depth(skin[around], eye, F).max() / w <= own + EYE_CLEARANCE + 1e-9, (name, n)
    # the generic's eyeLook shapes do not turn its eyeballs: said, and the individual's do not turn either
    still = still_parts(g, ["eyeLookUp_L", "eyeLookIn_R"])
    assert still["eyeball_l"] == ["eyeLookUp_L", "eyeLookIn_R"]
    assert np.abs(placed.expressions["eyeLookUp_L"][inner.vertices("eyeball_l")]).max() < 1e-9


def test_teeth_stay_behind_the_fitted_lips(ict_generic, scan):
    r, placed, _ = scan
    g, inner, w = ict_generic, ict_generic.interior, r.fit.w_eye
    view = r.fit.alignment.R @ [0.0, 0.0, 1.0]
    for name in ("upper_teeth", "lower_teeth"):
        rows = inner.vertices(name)
        for n in (None, "mouthClose"):
            own = _lip_margin(g, g.expressions[n] if n else g.neutral.V,
                              (inner.expressions[n] if n else inner.V)[rows], np.array([0.0, 0.0, 1.0]), g.w_eye)
            mine = _lip_margin(g, r.deformed.V + (r.generic_expressions[n] if n else 0.0),
                               placed.V[rows] + (placed.expressions[n][rows] if n else 0.0), view, w)
            assert own < 0 and mine <= LIP_MARGIN * own + 1e-9, (name, n)


def test_soft_parts_stay_joined_to_the_skin(ict_generic, scan):
    """The faces joining the sockets to the skin (at the lips and lids) stretch no more than the generic's own."""
    r, placed, out = scan
    g, inner = ict_generic, ict_generic.interior
    n = g.neutral.n_vertices
    join = inner.F[(inner.F < n).any(axis=1) & (inner.F >= n).any(axis=1)]
    assert len(join) > 100
    s = r.fit.w_eye / g.w_eye
    for name in ("jawOpen", "eyeBlink_L"):
        X = facexfer.read_mesh(out / f"{name}.obj").V
        G = np.vstack([g.expressions[name], inner.expressions[name]]) * s
        E = np.vstack([join[:, [0, 1]], join[:, [1, 2]], join[:, [2, 0]]])
        ratio = np.linalg.norm(X[E[:, 0]] - X[E[:, 1]], axis=1) / np.linalg.norm(G[E[:, 0]] - G[E[:, 1]], axis=1)
        assert ratio.max() <= 3.0, name


def test_the_generic_onto_itself_gives_its_own_interior(ict_generic):
    g, inner = ict_generic, ict_generic.interior
    r = facexfer.transfer(g, facexfer.Mesh(g.neutral.V * 10.0, g.neutral.F), expressions=["jawOpen", "eyeBlink_L"])
    placed = place_interior(g, r.deformed.V, r.fit.alignment, r.generic_expressions, r.fit.w_eye)
    assert np.abs(placed.V - inner.V * 10.0).max() <= 0.01 * r.fit.w_eye
    for n in ("jawOpen", "eyeBlink_L"):
        D0 = (inner.expressions[n] - inner.V) * 10.0
        assert np.linalg.norm(placed.expressions[n] - D0) <= 0.02 * np.linalg.norm(D0), n


@pytest.mark.heavy
def test_blender_imports_the_complete_head(scan):
    _, _, out = scan
    got = blender_import(out / "expressions.glb", key="jawOpen")
    assert got["meshes"] == 1 and got["shape_keys"] == ["Basis", *NAMES] and got["uv_layers"]
    assert got["vertices"] >= 26719


def test_the_renders_show_the_complete_head(scan, tmp_path):
    """The renders of a generic-topology result include the complete head in the neutral and each expression,
    and its parts seen through the skin: jawOpen opens its mouth onto the teeth and tongue."""
    from PIL import Image

    from facexfer.viewer import render

    _, _, out = scan
    written = {p.name for p in render(out, tmp_path / "png", expressions=("jawOpen",))}
    assert {"complete_head_neutral.png", "complete_head_jawOpen.png", "complete_head_parts.png"} <= written
    neutral, opened, parts = (np.asarray(Image.open(tmp_path / "png" / f"complete_head_{n}.png").convert("RGB"),
                                         dtype=float) for n in ("neutral", "jawOpen", "parts"))
    h, w, _ = neutral.shape
    mouth = (slice(int(0.55 * h), int(0.8 * h)), slice(int(0.35 * w), int(0.65 * w)))
    assert np.abs(opened[mouth] - neutral[mouth]).mean() > 5.0  # the mouth opened
    assert np.abs(parts - neutral).mean() > 2.0  # the parts show through
