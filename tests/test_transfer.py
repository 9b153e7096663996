"""Deformation transfer: identities and equivariance (the oracle of the benchmark stands on these)."""

import numpy as np
import pytest

from facexfer.geometry import Similarity, rotation_matrix
from facexfer.transfer import DeformationTransfer, contact_pairs, generic_anchors, static_vertices, triangle_frames

from conftest import grid_mesh


def test_fourth_vertex_hand_computed():
    V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]])
    E = triangle_frames(V, np.array([[0, 1, 2]]))[0]
    # v4 - v1 = n / sqrt(|n|) with n = (0, 0, 4): (0, 0, 2)
    assert np.allclose(E, [[2, 0, 0], [0, 2, 0], [0, 0, 2]])


def test_transfer_onto_the_source_reproduces_the_expression():
    V, F = grid_mesh(8, 7)
    X = V.copy()
    X[20:30, 2] += 0.2 * np.sin(np.arange(10))  # a local "expression"
    anchors = static_vertices(V, [X], 1e-12)
    out = DeformationTransfer(V, F, V, anchors=anchors).transfer([X])[0]
    assert np.abs(out - X).max() < 1e-9


def test_ict_generic_onto_itself_reproduces_every_expression(ict_generic):
    g = ict_generic
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V, anchors=generic_anchors(g))
    assert dt.solver.backend == "cholmod" and len(dt.anchors) > 100 and dt.anchors.min() >= 9409  # head and neck
    out = dt.transfer(list(g.expressions.values()))
    for (name, X), Y in zip(g.expressions.items(), out):
        rel = np.linalg.norm(Y - X) / np.linalg.norm(X - g.neutral.V)
        assert rel < 1e-6, name


def test_without_anchors_each_expression_is_placed_as_the_generic_moves(ict_generic):
    """A generic none of whose vertices is still in every expression (an export's noise, a face-only crop): the
    transfer onto itself still gives its expressions, not each shifted by the motion of the one vertex held."""
    g = ict_generic
    names = ["mouthPucker", "jawOpen", "mouthLeft", "eyeBlink_L"]
    rng = np.random.default_rng(4)
    noisy = [g.expressions[n] + 2e-5 * g.w_eye * rng.standard_normal(g.neutral.V.shape) for n in names]
    assert len(static_vertices(g.neutral.V, noisy, 1e-6 * g.w_eye)) == 0
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V)
    for name, X, Y in zip(names, noisy, dt.transfer(noisy)):
        assert np.abs(Y - X).max() < 2e-3 * g.w_eye, name  # vertex 0 (the upper lip) held: 0.09-0.33 w_eye
    # onto another shape and pose: the same, moved by the similarity (the placement is the generic's frame's)
    sim = Similarity(7.3, rotation_matrix([0.3, -1.0, 0.2], np.radians(44.0)), np.array([12.0, -300.0, 5.0]))
    fitted = g.neutral.V + 0.05 * np.sin(g.neutral.V)
    a = DeformationTransfer(g.neutral.V, g.neutral.F, fitted).transfer(noisy)
    b = DeformationTransfer(g.neutral.V, g.neutral.F, sim.apply(fitted)).transfer(noisy)
    for Ya, Yb in zip(a, b):
        assert np.abs(Yb - sim.apply(Ya)).max() < 1e-8 * sim.s * np.abs(fitted).max()


def test_similarity_of_the_target_moves_the_result_the_same_way(ict_generic):
    g = ict_generic
    names = ["jawOpen", "eyeBlink_L", "mouthSmile_R"]
    sim = Similarity(7.3, rotation_matrix([0.3, -1.0, 0.2], np.radians(44.0)), np.array([12.0, -300.0, 5.0]))
    fitted = g.neutral.V + 0.05 * np.sin(g.neutral.V)  # not the generic: a different shape
    a = DeformationTransfer(g.neutral.V, g.neutral.F, fitted, anchors=generic_anchors(g))
    b = DeformationTransfer(g.neutral.V, g.neutral.F, sim.apply(fitted), anchors=generic_anchors(g))
    for Ya, Yb in zip(a.transfer([g.expressions[n] for n in names]), b.transfer([g.expressions[n] for n in names])):
        assert np.abs(Yb - sim.apply(Ya)).max() < 1e-8 * sim.s * np.abs(fitted).max()


def test_far_vertices_keep_their_place(ict_generic):
    g = ict_generic
    fitted = 1.1 * g.neutral.V
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, fitted, anchors=generic_anchors(g))
    out = dt.transfer([g.expressions["jawOpen"]])[0]
    anchors = generic_anchors(g)
    assert np.array_equal(out[anchors], fitted[anchors]) or np.allclose(out[anchors], fitted[anchors], atol=1e-12)
    moved = np.linalg.norm(g.expressions["jawOpen"] - g.neutral.V, axis=1)
    still = moved < 1e-6
    assert np.abs(out[still] - fitted[still]).max() < 1e-3 * g.w_eye  # no drift of what does not move


def test_fourth_vertices_by_hand():
    from facexfer.transfer import with_fourth_vertices

    F = np.array([[0, 1, 2]])
    X = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0]])
    P = with_fourth_vertices([X, X + [1.0, 0, 0]], F)
    # the normal (0, 0, 4) scaled to the square root of its length: v4 = v1 + (0, 0, 2)
    assert P.shape == (4, 6)
    assert np.allclose(P[:, :3], [[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]])
    assert np.allclose(P[:, 3:], [[1, 0, 0], [3, 0, 0], [1, 2, 0], [1, 0, 2]])
    assert np.allclose(P[3, :3] - X[0], triangle_frames(X, F)[0][:, 2])


def test_fourth_vertices_of_many_expressions_are_each_ones_own_bit_for_bit(ict_generic):
    from facexfer.transfer import _frame_edges, with_fourth_vertices

    F = ict_generic.neutral.F
    shapes = [ict_generic.expressions[n] for n in ict_generic.expression_names[:5]]
    P = with_fourth_vertices(shapes, F)
    n = ict_generic.neutral.n_vertices
    for i, X in enumerate(shapes):  # one expression at a time, as triangle_frames makes the fourth vertex
        v1, _, _, e3 = _frame_edges(X, F)
        assert np.array_equal(P[:n, 3 * i:3 * i + 3], X) and np.array_equal(P[n:, 3 * i:3 * i + 3], v1 + e3)


def test_cached_expression_gradients_give_the_same_transfer(ict_generic):
    from facexfer.transfer import expression_gradients, transfer_generic_expressions

    g = ict_generic
    names = ["jawOpen", "eyeBlink_R"]
    fitted = g.neutral.V * [1.04, 0.98, 1.0]
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, fitted, anchors=generic_anchors(g))
    S = expression_gradients(g, names)
    assert expression_gradients(g, names)[0] is S[0]  # computed once per generic
    assert np.allclose(S[1], dt.source_gradients(g.expressions["eyeBlink_R"]), rtol=0, atol=1e-12)
    plain = dt.transfer([g.expressions[n] for n in names])
    for a, b, c in zip(dt.transfer_gradients(S), transfer_generic_expressions(dt, g, names), plain):
        assert np.abs(a - c).max() < 1e-12 * np.abs(fitted).max() and np.abs(b - c).max() < 1e-12 * np.abs(fitted).max()


def test_interpolation_hand_computed():
    from facexfer.deform import Correspondence
    from facexfer.interpolate import coverage_weights, interpolate_displacements

    F = np.array([[0, 1, 2], [1, 3, 2]])
    D = {"a": np.array([[0.0, 0, 0], [3, 0, 0], [0, 6, 0], [9, 9, 9]]), "b": np.eye(4)[:, :3]}
    c = Correspondence(faces=np.array([0, 1, 0]), bary=np.array([[1 / 3, 1 / 3, 1 / 3], [0, 0.5, 0.5], [1, 0, 0]]),
                       covered=np.array([True, True, False]), distance=np.array([0.0, 0.5, 2.0]))
    w = coverage_weights(c.distance, 0.25, 1.0)
    assert np.allclose(w, [1.0, 1 - (1 / 3) ** 2 * (3 - 2 / 3), 0.0])
    out = interpolate_displacements(D, F, c, w)
    assert np.allclose(out["a"][0], [1, 2, 0]) and np.allclose(out["a"][1], w[1] * np.array([4.5, 7.5, 4.5]))
    assert np.allclose(out["a"][2], 0) and np.allclose(out["b"][0], [1 / 3, 1 / 3, 1 / 3])
    assert interpolate_displacements({}, F, c) == {}


def test_contact_pairs_of_a_blink_face_each_other_across_the_eye(ict_generic):
    from facexfer.transfer import contact_pairs, generic_contacts

    g = ict_generic
    V, X = g.neutral.V, g.expressions["eyeBlink_L"]
    pairs, ratios = contact_pairs(V, g.neutral.F, X, g.w_eye)
    assert 16 <= len(pairs) <= 64
    gap0 = np.linalg.norm(V[pairs[:, 0]] - V[pairs[:, 1]], axis=1)
    np.testing.assert_allclose(ratios, np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1) / gap0)
    assert ratios.max() <= 0.35 and (gap0 * (1 - ratios)).min() >= 0.15 * g.w_eye
    # all around the left eye: the generic's left eye landmarks are the closest of the two eyes
    left = g.landmark_positions()[[g.landmark_index("eye_inner_l"), g.landmark_index("eye_outer_l")]].mean(axis=0)
    right = g.landmark_positions()[[g.landmark_index("eye_inner_r"), g.landmark_index("eye_outer_r")]].mean(axis=0)
    mid = 0.5 * (V[pairs[:, 0]] + V[pairs[:, 1]])
    assert (np.linalg.norm(mid - left, axis=1) < np.linalg.norm(mid - right, axis=1)).all()
    # an expression that closes nothing has none
    assert len(contact_pairs(V, g.neutral.F, g.expressions["browInnerUp_L"], g.w_eye)[0]) == 0
    found = generic_contacts(g)
    assert {"eyeBlink_L", "eyeBlink_R", "mouthRollUpper"} <= set(found) and "browInnerUp_L" not in found
    assert np.array_equal(found["eyeBlink_L"][0], pairs)


def test_kept_contacts_close_as_the_generic_does_and_leave_the_rest(ict_generic):
    from facexfer.transfer import generic_contacts

    g = ict_generic
    names = ["eyeBlink_L", "jawOpen"]
    found = generic_contacts(g)
    contacts = [found.get(n) for n in names]
    # onto the generic itself the contacts already hold: the expressions come back unchanged
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V, anchors=generic_anchors(g), w_eye=g.w_eye)
    for X, name in zip(dt.transfer([g.expressions[n] for n in names], contacts), names):
        assert np.linalg.norm(X - g.expressions[name]) <= 1e-6 * np.linalg.norm(g.expressions[name] - g.neutral.V)
    # an individual whose eyes are 30% taller: plain transfer leaves the lids apart, the contacts close them
    V = g.neutral.V.copy()
    centre = g.landmark_positions()[[g.landmark_index("eye_inner_l"), g.landmark_index("eye_outer_l")]].mean(axis=0)
    near = np.linalg.norm(V - centre, axis=1) < 1.5 * g.w_eye
    V[near, 1] = centre[1] + 1.3 * (V[near, 1] - centre[1])
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, V, anchors=generic_anchors(g), w_eye=g.w_eye)
    plain, kept = (dt.transfer([g.expressions["eyeBlink_L"]], c)[0] for c in (None, [found["eyeBlink_L"]]))
    pairs, ratios = found["eyeBlink_L"]
    def ratio(X):
        return np.linalg.norm(X[pairs[:, 0]] - X[pairs[:, 1]], axis=1) / np.linalg.norm(V[pairs[:, 0]] - V[pairs[:, 1]],
                                                                                      axis=1)
    assert np.abs(ratio(plain) - ratios).max() > 0.05
    np.testing.assert_allclose(ratio(kept), ratios, atol=1e-6)
    # beyond one eye width of every pair nothing moves
    far = np.min(np.linalg.norm(g.neutral.V[:, None] - g.neutral.V[np.unique(pairs)][None], axis=2), axis=1) > g.w_eye
    assert far.sum() > 5000 and np.abs(kept[far] - plain[far]).max() < 1e-9 * g.w_eye


def test_kept_contacts_eliminate_the_fourth_vertices_exactly(ict_generic):
    """The correction solved on the reduced system's vertices equals the one solved with every fourth
    vertex near the contacts as an unknown (the constrained least change of the transfer's energy)."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    from facexfer.transfer import generic_contacts

    g = ict_generic
    pairs, ratios = generic_contacts(g)["eyeBlink_L"]
    V = g.neutral.V.copy()
    centre = g.landmark_positions()[[g.landmark_index("eye_inner_l"), g.landmark_index("eye_outer_l")]].mean(axis=0)
    near = np.linalg.norm(V - centre, axis=1) < 1.5 * g.w_eye
    V[near, 1] = centre[1] + 1.3 * (V[near, 1] - centre[1])
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, V, anchors=generic_anchors(g), w_eye=g.w_eye)
    x = dt.transfer([g.expressions["eyeBlink_L"]])[0]
    x = dt.frame.inverse().apply(x)  # the solution in the generic's frame, as keep_contacts corrects it
    got = dt.keep_contacts(x, pairs, ratios)
    # the same correction with the fourth vertices as unknowns: all free unknowns within reach of the pairs
    n, F = len(V), g.neutral.F
    K = (dt._A_free.T @ dt._A_free).tocsc()
    position = np.full(n + len(F), -1)
    position[dt._free] = np.arange(len(dt._free))
    region = np.isfinite(cKDTree(g.neutral.V[np.unique(pairs)]).query(g.neutral.V, distance_upper_bound=g.w_eye)[0])
    unknowns = np.r_[np.flatnonzero(region), n + np.flatnonzero(region[F].any(axis=1))]
    unknowns = unknowns[position[unknowns] >= 0]
    local = np.full(n + len(F), -1)
    local[unknowns] = np.arange(len(unknowns))
    q = len(pairs)
    C = np.zeros((len(unknowns), q))
    for k, (a, b) in enumerate(pairs):
        for v, sign in ((a, 1.0), (b, -1.0)):
            if local[v] >= 0:
                C[local[v], k] += sign
    Z = np.linalg.solve(K[position[unknowns]][:, position[unknowns]].toarray(), C)
    gap = x[pairs[:, 0]] - x[pairs[:, 1]]
    rest = dt.rest[pairs[:, 0]] - dt.rest[pairs[:, 1]]
    wanted = gap / np.linalg.norm(gap, axis=1, keepdims=True) * (ratios * np.linalg.norm(rest, axis=1))[:, None]
    CZ = C.T @ Z
    CZ += 1e-9 * np.trace(CZ) / q * np.eye(q)
    full = np.r_[x, np.zeros((len(F), 3))]
    full[unknowns] -= Z @ np.linalg.solve(CZ, gap - wanted)
    assert np.abs(got - x).max() > 0.01 * g.w_eye  # the contacts do move the lids
    np.testing.assert_allclose(got, full[:n], atol=1e-9 * g.w_eye)
    # given the fourth vertices too, the vertices are corrected the same and the fourth vertices left as given
    with_fourth = dt.keep_contacts(np.r_[x, np.ones((len(F), 3))], pairs, ratios)
    np.testing.assert_allclose(with_fourth[:n], got, atol=1e-12 * g.w_eye)
    assert (with_fourth[n:] == 1).all()


@pytest.mark.parametrize("call, message", [
    (lambda dt, g: dt.transfer([g.expressions["eyeBlink_L"]], [None, None]),
     r"contacts must have one entry per expression \(1\); got 2"),
    (lambda dt, g: dt.transfer([g.expressions["eyeBlink_L"]], [(np.array([[0, 99999]]), np.array([0.2]))]),
     r"contact pairs must index the generic's 11248 vertices, one ratio each; got 1 pairs in \[0, 99999\]"),
    (lambda dt, g: DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V).transfer(
        [g.expressions["eyeBlink_L"]], [(np.array([[0, 1]]), np.array([0.2]))]),
     r"keeping contacts needs the generic's eye width"),
    (lambda dt, g: dt.transfer([g.expressions["eyeBlink_L"], g.expressions["jawOpen"][:-1]]),
     r"expressions must be \(11248, 3\) positions of the generic's vertices; expression 1 has shape \(11247, 3\)"),
    (lambda dt, g: dt.transfer_positions(np.zeros((11248, 3))),
     r"positions must be \(\d+, 3k\).*got shape \(11248, 3\)"),
    (lambda dt, g: dt.transfer_positions(np.zeros((len(g.neutral.V) + len(g.neutral.F), 4))),
     r"three columns per expression; got shape \(\d+, 4\)"),
], ids=["length", "indices", "w_eye", "expression shape", "positions rows", "positions columns"])
def test_transfer_rejects_bad_input(ict_generic, call, message):
    g = ict_generic
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V, anchors=generic_anchors(g), w_eye=g.w_eye)
    with pytest.raises(ValueError, match=message):
        call(dt, g)


@pytest.mark.parametrize("args, message", [
    (lambda g: (g.neutral.V[:, :2], g.neutral.F, g.neutral.V), r"generic_V, F \(the generic's neutral\): V must"),
    (lambda g: (g.neutral.V, g.neutral.F + 20000, g.neutral.V), r"generic_V, F .*F refers to vertex"),
    (lambda g: (g.neutral.V, g.neutral.F, g.neutral.V[:-1]),
     r"fitted_V: must have the generic's shape \(11248, 3\) .*; got shape \(11247, 3\)"),
    (lambda g: (g.neutral.V, g.neutral.F, np.where(np.arange(11248)[:, None] == 7, np.nan, g.neutral.V)),
     r"fitted_V \(the fitted neutral, with the generic's triangles\): V has 1 vertex with NaN"),
    (lambda g: (g.neutral.V, g.neutral.F, collapsed(g)),
     r"fitted_V \(the fitted neutral.*\): 1 degenerate face has zero area.*first at face 0"),
    (lambda g: (g.neutral.V, g.neutral.F, g.neutral.V, np.array([3, 11248])), r"anchors: must be vertex indices in "
                                                                             r"0\.\.11247"),
    (lambda g: (g.neutral.V, g.neutral.F, g.neutral.V, np.array([0.5])), r"anchors: must be vertex indices"),
], ids=["generic shape", "faces", "fitted shape", "fitted NaN", "fitted collapsed", "anchor range", "anchor dtype"])
def test_the_solver_names_the_input_that_is_wrong(ict_generic, args, message):
    from facexfer import MeshError

    with pytest.raises(MeshError, match=message):
        DeformationTransfer(*args(ict_generic))


def collapsed(g):
    """The generic with its first triangle collapsed onto a line (a fit that folded it flat)."""
    V = g.neutral.V.copy()
    a, b, c = g.neutral.F[0]
    V[c] = 0.5 * (V[a] + V[b])
    return V



def test_the_solver_names_bad_expressions_and_anchors(ict_generic):
    from facexfer import MeshError

    g = ict_generic
    dt = DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V, anchors=generic_anchors(g))
    X = g.expressions["jawOpen"]
    with pytest.raises(ValueError, match=r"expressions must be a list of \(n, 3\) position arrays.*got dict \(pass "
                                         r"list\(d.values\(\)\)\)"):
        dt.transfer({"jawOpen": X})
    with pytest.raises(ValueError, match=r"got ndarray \(wrap one expression in a list\)"):
        dt.transfer(X)
    with pytest.raises(ValueError, match=r"expressions must be finite; expression 1 has NaN"):
        dt.transfer([X, np.where(np.arange(len(X))[:, None] == 3, np.nan, X)])
    with pytest.raises(MeshError, match=r"anchors: all 11248 vertices are anchored, so nothing is left to transfer"):
        DeformationTransfer(g.neutral.V, g.neutral.F, g.neutral.V, anchors=np.arange(len(X)))


@pytest.mark.parametrize("args, error, message", [
    (lambda g: (g.neutral.V, g.neutral.F, g.expressions["eyeBlink_L"][:-1], g.w_eye), "MeshError",
     r"expression_V must be finite positions of the neutral's shape \(11248, 3\); got shape \(11247, 3\)"),
    (lambda g: (g.neutral.V, g.neutral.F, g.expressions["eyeBlink_L"] * np.nan, g.w_eye), "MeshError",
     r"got shape \(11248, 3\) with NaN or inf"),
    (lambda g: (g.neutral.V, g.neutral.F, g.expressions["eyeBlink_L"], 0.0), "ValueError",
     r"w_eye must be a finite number above 0 \(the generic's eye width\); got 0.0"),
    (lambda g: (g.neutral.V[:, :2], g.neutral.F, g.expressions["eyeBlink_L"], g.w_eye), "MeshError",
     r"neutral_V, F: V must"),
], ids=["shape", "nan", "w_eye", "neutral"])
def test_contact_pairs_check_their_inputs(ict_generic, args, error, message):
    import facexfer

    with pytest.raises(getattr(facexfer, error, ValueError), match=message):
        contact_pairs(*args(ict_generic))
