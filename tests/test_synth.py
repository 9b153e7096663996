"""The ground truth is right: identities, equivariance and exact compositions."""

import numpy as np
import pytest

from facexfer import metrics, synth
from facexfer.geometry import closest_points


@pytest.fixture(scope="module")
def source(ict_dir):
    return synth.Source.from_ict(ict_dir)


def test_zero_individual_is_the_generic(source):
    ind = synth.make_individual(synth.Spec("zero", sigma=0.0), source)
    g = source.generic
    assert np.array_equal(ind.target.V, g.neutral.V) and np.array_equal(ind.target.F, g.neutral.F)
    assert ind.covered.all() and ind.w_eye == g.w_eye
    assert np.array_equal(ind.landmarks, g.landmark_positions())
    assert metrics.landmark_errors(g.landmark_positions(), ind.landmarks, ind.w_eye).max() == 0.0
    assert metrics.correspondence_errors(g.neutral.V, ind.generic_positions, ind.covered, ind.w_eye).max() == 0.0
    for name in ("jawOpen", "eyeBlink_L"):  # neutral + (expression - neutral): equal up to one rounding
        assert np.allclose(ind.expression(name), g.expressions[name], rtol=0, atol=1e-13 * np.abs(g.neutral.V).max())


def test_expression_truth_is_the_ict_composition(source, ict_dir):
    from facexfer import ict

    spec = synth.Spec("plain", seed=5, sigma=1.3)
    ind = synth.make_individual(spec, source)
    weights = np.random.default_rng(5).normal(0.0, 1.3, size=20)  # the same draw, made independently
    assert np.array_equal(ind.weights, weights)
    g = ict.load_generic(ict_dir, expressions=["mouthSmile_L"])
    modes = ict.load_identity_modes(ict_dir)
    individual = g.neutral.V + np.tensordot(weights, modes, axes=1)
    expected = individual + (g.expressions["mouthSmile_L"] - g.neutral.V)
    assert np.array_equal(ind.target.V, individual)
    assert np.array_equal(ind.expression("mouthSmile_L"), expected)


def test_pose_and_unit_move_the_truth_by_the_same_transform(source):
    base = synth.Spec("base", seed=11, sigma=1.0, remesh="decimate", vertices=3000)
    posed = base.with_(rotation_deg=40.0, rotation_axis=(1.0, 2.0, 0.5), translation=(30.0, -4.0, 12.0), unit="mm")
    a = synth.make_individual(base, source)
    b = synth.make_individual(posed, source)
    T = b.pose
    assert T.s == 10.0 and np.isclose(np.degrees(np.arccos((np.trace(T.R) - 1) / 2)), 40.0)
    tol = 1e-9 * np.abs(b.target.V).max()
    assert np.allclose(b.target.V, T.apply(a.target.V), atol=tol) and np.array_equal(a.target.F, b.target.F)
    assert np.allclose(b.landmarks, T.apply(a.landmarks), atol=tol)
    assert np.array_equal(a.covered, b.covered)
    assert np.allclose(b.generic_positions, T.apply(a.generic_positions), atol=tol)
    assert b.w_eye == pytest.approx(10.0 * a.w_eye)
    assert np.allclose(b.expression_displacement("jawOpen"), T.apply_vectors(a.expression_displacement("jawOpen")),
                       atol=tol)


def test_anisotropy_stretches_individual_and_expressions(source):
    a = synth.make_individual(synth.Spec("a", seed=3, sigma=0.0), source)
    b = synth.make_individual(synth.Spec("b", seed=3, sigma=0.0, anisotropy=(0.9, 1.2, 1.0)), source)
    da, db = a.expression_displacement("jawOpen"), b.expression_displacement("jawOpen")
    assert np.allclose(db, da * [0.9, 1.2, 1.0])
    height = lambda ind: np.ptp(ind.target.V[:, 1])
    assert height(b) == pytest.approx(1.2 * height(a))


def test_warp_is_a_smooth_map_of_the_given_amplitude_and_carries_the_truth(source):
    g = source.generic
    plain = synth.make_individual(synth.Spec("p", seed=7, sigma=1.0, remesh="none"), source)
    warped = synth.make_individual(synth.Spec("w", seed=7, sigma=1.0, remesh="none", warp=0.3), source)
    (warp,) = warped.warps
    moved = np.linalg.norm(warped.individual - plain.individual, axis=1) / g.w_eye
    assert moved[:9409].max() == pytest.approx(0.3)  # the face region's largest displacement is the amplitude
    assert np.median(moved[:9409]) > 0.03  # and it is spread over the face, not one spot
    # a single bump's displacement, by hand: c exp(-|x - p|^2 / (2 r^2))
    one = synth.Warp(np.zeros((1, 3)), np.array([[0.0, 0.0, 2.0]]), 1.0)
    assert np.allclose(one(np.array([[1.0, 0.0, 0.0]])), [[1.0, 0.0, 2.0 * np.exp(-0.5)]])
    # the truth of an expression is the individual's composition carried through the same warp
    for name in ("jawOpen", "eyeBlink_L"):
        expected = warp(plain.expression(name)) - warped.target.V
        assert np.allclose(warped.expression_displacement(name), expected, rtol=0, atol=1e-12)
        assert np.allclose(warped.generic_truth_expression(name), warp(plain.generic_truth_expression(name)),
                           rtol=0, atol=1e-12)
    # smooth and one-to-one: no triangle turned over
    n = lambda m: m.face_normals()
    assert (np.einsum("ij,ij->i", n(warped.target), n(plain.target)) > 0.5).all()


def test_caricature_moves_the_features_apart(source):
    g = source.generic
    plain = synth.make_individual(synth.Spec("p", seed=8, sigma=0.5, remesh="none"), source)
    far = synth.make_individual(synth.Spec("c", seed=8, sigma=0.5, remesh="none", caricature=0.2), source)
    names = g.landmark_names
    at = lambda ind, *ks: ind.landmarks[[names.index(k) for k in ks]].mean(axis=0)
    eyes = lambda ind: np.linalg.norm(at(ind, "eye_outer_r", "eye_inner_r") - at(ind, "eye_outer_l", "eye_inner_l"))
    eyes_to_mouth = lambda ind: np.linalg.norm(at(ind, "mouth_corner_r", "mouth_corner_l", "upper_lip", "lower_lip")
                                               - at(ind, "eye_outer_r", "eye_inner_r", "eye_outer_l", "eye_inner_l"))
    assert 1.1 < eyes(far) / eyes(plain) < 1.25  # features further apart, about by the factor
    assert 1.1 < eyes_to_mouth(far) / eyes_to_mouth(plain) < 1.25
    assert far.w_eye == pytest.approx(plain.w_eye, rel=0.03)  # each feature moved, hardly resized


@pytest.mark.parametrize("spec, low, high", [
    (synth.Spec("dec", seed=1, remesh="decimate", vertices=2000), 1800, 2300),
    (synth.Spec("sub", seed=2, remesh="subdivide", subdivisions=1), 40000, 50000),
    (synth.Spec("retri", seed=3, remesh="retriangulate", vertices=12000), 10000, 14000),
])
def test_remeshed_truth_lies_on_the_target(source, spec, low, high):
    ind = synth.make_individual(spec, source)
    assert low < ind.target.n_vertices < high
    on = closest_points(ind.generic_positions, ind.target).distance
    assert on.max() < 1e-6 * ind.w_eye  # the true positions are points of the target surface
    # ... and close to where the individual's own vertices are
    off = np.linalg.norm(ind.generic_positions - ind.pose.apply(ind.individual), axis=1) / ind.w_eye
    assert np.median(off) < 0.01 and ind.covered.all()
    if spec.remesh == "subdivide":  # midpoints: the truth of the original vertices is exact
        assert np.allclose(ind.target.V[: len(ind.individual)], ind.individual)
        assert np.allclose(ind.expression("jawOpen")[: len(ind.individual)],
                           ind.individual + source.displacements[source.generic.expression_names.index("jawOpen")])


def test_face_crop_covers_only_the_face(source):
    ind = synth.make_individual(synth.Spec("face", seed=4, region="face"), source)
    assert ind.target.n_vertices == 9409
    assert ind.covered[:9409].all() and not ind.covered[9409:].any()
    assert np.isnan(ind.generic_positions[9409:]).all() and (ind.generic_faces[9409:] == -1).all()


def test_holes_noise_ragged_keep_landmarks_and_truth(source):
    spec = synth.Spec("spoilt", seed=6, holes=3, noise=0.01, ragged=True, region="face")
    ind = synth.make_individual(spec, source)
    assert ind.target.n_vertices < 9409
    assert 0.8 < ind.covered[:9409].mean() < 1.0  # holes and the ragged edge uncover some vertices
    lm = closest_points(ind.landmarks, ind.target).distance
    assert lm.max() < 1e-6 * ind.w_eye  # landmarks stay on the surface
    assert closest_points(ind.generic_positions[ind.covered], ind.target).distance.max() < 1e-6 * ind.w_eye
    # the noise is there and about as large as asked (1% of w_eye per coordinate)
    clean = synth.make_individual(spec.with_(noise=0.0), source)
    assert np.array_equal(clean.target.F, ind.target.F)
    noise = (ind.target.V - clean.target.V) / ind.w_eye
    assert 0.008 < noise.std() < 0.012


def test_spec_validation():
    with pytest.raises(ValueError, match="Spec.remesh must be"):
        synth.Spec("x", remesh="marching")
    with pytest.raises(ValueError, match="Spec.unit must be one of mm, cm, m"):
        synth.Spec("x", unit="inch")
    with pytest.raises(ValueError, match="Spec.region must be 'skin' or 'face'"):
        synth.Spec("x", region="torso")
    with pytest.raises(ValueError, match="Spec.warp must be at least 0 .* got warp -0.1"):
        synth.Spec("x", warp=-0.1)


def test_make_is_deterministic(source):
    spec = synth.Spec("d", seed=9, remesh="decimate", vertices=2500, holes=2, noise=0.005, rotation_deg=30)
    a, b = synth.make_individual(spec, source), synth.make_individual(spec, source)
    assert np.array_equal(a.target.V, b.target.V) and np.array_equal(a.target.F, b.target.F)
    assert np.array_equal(a.generic_positions, b.generic_positions, equal_nan=True)
