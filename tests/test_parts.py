"""Separate parts beside the skin (eyeballs, teeth, debris) are left out of the fit and move as such parts
move: on the ICT model's own head with its teeth and eyeballs, against the ICT model's own motion of them."""

import numpy as np
import pytest

import facexfer
from facexfer import ict
from facexfer.bench import _box  # a closed box, each side its own vertices (welded where they meet)
from facexfer.parts import separate_parts

NAMES = ["jawOpen", "jawForward", "mouthClose", "eyeBlink_L", "eyeLookUp_L"]
SKIN = 11248
TEETH, EYES = (17039, 21451), (21451, 24591)  # PROVENANCE.md's ranges; the lower teeth from 19247


@pytest.fixture(scope="module")
def ict_head(ict_dir):
    """The ICT skin with its 32 teeth and 4 eyeball shells, in mm, and the ICT model's own expressions of them."""
    reader = ict._ShapeReader(ict.locate(ict_dir))
    full = reader.neutral
    keep = np.r_[0:SKIN, TEETH[0]:EYES[1]]
    remap = np.full(full.n_vertices, -1)
    remap[keep] = np.arange(len(keep))
    F = remap[full.F[(remap[full.F] >= 0).all(axis=1)]]
    truth = {n: reader.positions(n)[keep] * 10.0 for n in NAMES}
    index = {"upper": np.arange(SKIN, SKIN + 19247 - TEETH[0]), "lower": np.arange(SKIN + 19247 - TEETH[0],
             SKIN + TEETH[1] - TEETH[0]), "eyes": np.arange(SKIN + TEETH[1] - TEETH[0], len(keep))}
    return full.V[keep] * 10.0, F, truth, index


@pytest.fixture(scope="module")
def with_parts(ict_generic, ict_head):
    V, F, _, _ = ict_head
    m = facexfer.Mesh(V, F)
    before = (m.V.copy(), m.F.copy())
    r = facexfer.transfer(ict_generic, m, expressions=NAMES)
    assert np.array_equal(m.V, before[0]) and np.array_equal(m.F, before[1])  # the user's mesh as it was
    return r


def test_teeth_and_eyeballs_are_found_and_named(with_parts, ict_head):
    _, _, _, index = ict_head
    motion = {}
    for p in with_parts.parts:
        assert p.closed and 0 < p.area_share < 0.03 and not p.scene
        motion.setdefault(p.motion, []).append(p.vertices)
    assert sorted((k, len(v)) for k, v in motion.items()) == [("jaw", 16), ("still", 20)]
    assert np.array_equal(np.sort(np.concatenate(motion["jaw"])), index["lower"])
    assert np.array_equal(np.sort(np.concatenate(motion["still"])), np.r_[index["upper"], index["eyes"]])
    said = [t for t in with_parts.tolerated if "separate parts" in t]
    assert len(said) == 1 and "36 separate parts" in said[0] and "16 closed below the mouth" in said[0]


def test_the_skin_moves_as_without_the_parts(ict_generic, with_parts, ict_head):
    V, F, _, _ = ict_head
    alone = facexfer.transfer(ict_generic, facexfer.Mesh(V[:SKIN], F[(F < SKIN).all(axis=1)]), expressions=NAMES)
    for n in NAMES:
        D, D0 = with_parts.expressions[n][:SKIN] - V[:SKIN], alone.expressions[n] - V[:SKIN]
        assert np.linalg.norm(D - D0) <= 0.01 * np.linalg.norm(D0), n
    # the landmarks lie on the skin, not on an eyeball or a tooth
    assert (with_parts.target.F[with_parts.landmarks.faces] < SKIN).all()


def test_the_parts_move_as_the_model_moves_its_own(with_parts, ict_head):
    V, _, truth, index = ict_head
    for n in NAMES:
        D = with_parts.expressions[n] - V
        assert not D[index["upper"]].any() and not D[index["eyes"]].any(), n  # kept exactly in place
        true = truth[n][index["lower"]] - V[index["lower"]]
        if n.startswith("jaw"):  # rigid, and near the model's own teeth (7% and 17% of their motion measured)
            err = np.linalg.norm(D[index["lower"]] - true, axis=1).mean()
            assert err <= 0.25 * np.linalg.norm(true, axis=1).mean(), n
            lower = V[index["lower"]]
            moved = lower + D[index["lower"]]
            pair = np.linalg.norm(lower[:, None] - lower[None, ::97], axis=2)
            assert np.allclose(np.linalg.norm(moved[:, None] - moved[None, ::97], axis=2), pair, atol=1e-6)
        else:  # the model's teeth do not move in these, and ours keep their place
            assert np.abs(true).max() < 0.01 and not D[index["lower"]].any(), n  # files: 4 digits of a cm


def test_an_unwelded_part_moves_every_copy(ict_generic, ict_head):
    """An eyeball exported with its vertices split at every face (a soup of its own) is welded for the fit; every
    copy of the user's mesh stays in place."""
    V, F, _, index = ict_head
    eye = np.isin(F, index["eyes"]).all(axis=1)
    skin = F[(F < SKIN).all(axis=1)]
    soup = V[F[eye]].reshape(-1, 3)
    m = facexfer.Mesh(np.vstack([V[:SKIN], soup]), np.vstack([skin, SKIN + np.arange(len(soup)).reshape(-1, 3)]))
    r = facexfer.transfer(ict_generic, m, expressions=["eyeBlink_L"])
    copies = np.arange(SKIN, len(m.V))
    assert [p.motion for p in r.parts] == ["still"] * 4
    assert np.array_equal(np.sort(np.concatenate([p.vertices for p in r.parts])), copies)
    assert not (r.expressions["eyeBlink_L"][copies] - m.V[copies]).any()
    assert any("vertices repeat another's position" in t for t in r.tolerated)


def test_an_open_part_follows_the_skin_under_it(ict_generic, ict_head):
    """A brow card (an open patch floating 0.5 mm above the skin) is not fitted to and moves with the skin."""
    V, F, _, _ = ict_head
    skin = F[(F < SKIN).all(axis=1)]
    brow = ict_generic.landmark_positions()[ict_generic.landmark_names.index("brow_inner_l")] * 10.0
    card = skin[(np.linalg.norm(V[skin].mean(axis=1) - brow, axis=1) < 8.0)]
    used = np.unique(card)
    normals = facexfer.Mesh(V[:SKIN], skin).vertex_normals()
    remap = np.full(SKIN, -1)
    remap[used] = SKIN + np.arange(len(used))
    m = facexfer.Mesh(np.vstack([V[:SKIN], V[used] + 0.5 * normals[used]]), np.vstack([skin, remap[card]]))
    r = facexfer.transfer(ict_generic, m, expressions=["browInnerUp_L"])
    assert [p.motion for p in r.parts] == ["skin"] and not r.parts[0].closed
    D = r.expressions["browInnerUp_L"] - m.V
    assert np.linalg.norm(D[SKIN:] - D[used], axis=1).max() <= 0.05 * np.linalg.norm(D[used], axis=1).max()


def test_a_mesh_of_one_part_has_none(grid):
    assert separate_parts(grid, [0], grid.V[:1], [0.0, 1.0, 0.0], 1.0, ["a"]) is None


def test_a_small_part_holding_a_landmark_is_still_a_part():
    """A landmark that slipped onto an eyeball does not make the eyeball skin: skin parts are large."""
    big = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], dtype=float)
    small = np.array([[20, 0, 0], [21, 0, 0], [20, 1, 0]], dtype=float)
    m = facexfer.Mesh(np.vstack([big, small]), np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6]]))
    parts = separate_parts(m, [0, 2], big[:2], [0.0, 1.0, 0.0], 1.0, ["a", "b"])
    assert [(list(p.vertices), p.closed, p.motion) for p in parts.parts] == [([4, 5, 6], False, "skin")]
    assert parts.skin.n_vertices == 4 and np.array_equal(parts.skin_faces, [0, 1])
    assert parts.parts[0].area_share == pytest.approx(0.5 / 100.0)


def test_a_stand_under_the_head_is_the_scene_not_skin(ict_generic, ict_head):
    """The ICT skin (mm) on a stand larger than itself, a separate part with no landmark and away from the face:
    left out of the fit and kept in its place; the head's expressions as without it."""
    V, F, _, _ = ict_head
    head, faces = V[:SKIN], F[(F < SKIN).all(axis=1)]
    lo, hi = head.min(axis=0), head.max(axis=0)
    width = hi - lo
    base_lo = [lo[0] - 0.5 * width[0], lo[1] - 1.2 * width[1], lo[2] - 0.5 * width[2]]
    base_hi = [hi[0] + 0.5 * width[0], lo[1] - 0.02 * width[1], hi[2] + 0.5 * width[2]]
    BV, BF = _box(base_lo, base_hi)
    m = facexfer.Mesh(np.r_[head, BV], np.r_[faces, BF + SKIN])
    r = facexfer.transfer(ict_generic, m, expressions=NAMES)
    (part,) = r.parts
    assert part.motion == "still" and part.scene and part.area_share > 1.0  # larger than the head itself
    assert np.array_equal(np.sort(part.vertices), SKIN + np.arange(len(BV)))
    said = [t for t in r.tolerated if "separate parts" in t]
    assert len(said) == 1 and "1 large, away from the face" in said[0]
    alone = facexfer.transfer(ict_generic, facexfer.Mesh(head, faces), expressions=NAMES)
    for n in NAMES:
        assert not (r.expressions[n][SKIN:] - BV).any(), n  # the stand keeps its place
        D, D0 = r.expressions[n][:SKIN] - head, alone.expressions[n] - head
        assert np.linalg.norm(D - D0) <= 0.01 * np.linalg.norm(D0), n


def test_a_large_part_beside_the_face_is_still_skin(ict_generic):
    """The back of a head modelled apart (a large part with no landmark, on the generic where the landmarks put
    it) is fitted as skin, not left out as scene."""
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    back = V[:, 2] < np.percentile(V[:, 2], 30)  # the back third of the head, its own vertices
    cut = back[F].all(axis=1)
    copies = np.flatnonzero(back)
    index = np.arange(len(V))
    index[copies] = len(V) + np.arange(len(copies))
    VV = np.r_[V, V[copies] + 1e-4 * g.w_eye]  # not bit-identical: the parts are not welded together
    FF = np.r_[F[~cut & ~back[F].any(axis=1)], index[F[cut]]]
    used = np.unique(FF)
    remap = np.full(len(VV), -1)
    remap[used] = np.arange(len(used))
    m = facexfer.Mesh(VV[used], remap[FF])
    from scipy.sparse.csgraph import connected_components
    import scipy.sparse as sp

    E = np.r_[m.F[:, [0, 1]], m.F[:, [1, 2]]]
    n_parts, label = connected_components(sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(m.n_vertices,) * 2))
    share = np.bincount(label[m.F[:, 0]]) / len(m.F)
    assert n_parts >= 2 and np.sort(share)[-2] > 0.15  # a second part, and large
    r = facexfer.transfer(g, m, expressions=["jawOpen"])
    assert all(p.area_share < 0.1 for p in r.parts)  # nothing large left out: the back of the head is skin
