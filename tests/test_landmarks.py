import numpy as np
import pytest

from facexfer import Mesh, detect_landmarks, metrics, read_mesh, synth
from facexfer.geometry import Similarity, rotation_matrix
from facexfer.landmarks import LandmarkError, patches, prealign

from conftest import grid_mesh


@pytest.fixture(scope="module")
def source(ict_dir):
    return synth.Source.from_ict(ict_dir)


def sphere(radius=90.0):
    import igl

    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    V, F = igl.upsample(V, F, 5)
    return Mesh(radius * V / np.linalg.norm(V, axis=1, keepdims=True), F)


def test_patches_are_geodesic_balls_cached_in_the_generic(ict_generic, tmp_path):
    from facexfer import GenericModel

    P = patches(ict_generic, 0.5)
    V = ict_generic.neutral.V
    assert len(P) == 20 and all(len(p) >= 20 for p in P)
    lm = ict_generic.landmark_positions()
    for k, idx in enumerate(P):
        # geodesic distance is at least the Euclidean one: every patch vertex is within the radius
        assert np.linalg.norm(V[idx] - lm[k], axis=1).max() <= 0.5 * ict_generic.w_eye * 1.02
    assert "landmarks/patches_r0.5000/indices" in ict_generic.cache
    back = GenericModel.load(ict_generic.save(tmp_path / "g.npz"))
    assert all(np.array_equal(a, b) for a, b in zip(patches(back, 0.5), P))


def test_prealign_recovers_pose_and_unit(ict_generic):
    g = ict_generic
    sim = Similarity(10.0, rotation_matrix([1.0, 0.5, -0.2], np.radians(45.0)), np.array([40.0, 1500.0, -80.0]))
    T, residual = prealign(g, Mesh(sim.apply(g.neutral.V), g.neutral.F))
    assert residual < 0.06  # trimmed RMS of the coarse-to-fine ICP, in w_eye
    assert T.s == pytest.approx(10.0, rel=2e-3) and np.abs(T.R - sim.R).max() < 0.02
    assert np.linalg.norm(T.apply(g.landmark_positions()) - sim.apply(g.landmark_positions()), axis=1).max() \
        < 0.02 * 10.0 * g.w_eye


@pytest.mark.parametrize("changes", [dict(), dict(rotation_deg=45.0, unit="mm", translation=(5.0, 900.0, 30.0)),
                                     dict(unit="m", region="face"), dict(holes=3, noise=0.01)])
def test_detection_on_individuals(source, changes):
    spec = synth.Spec("lm", seed=101, sigma=0.7, remesh="retriangulate", vertices=15000, **changes)
    ind = synth.make_individual(spec, source)
    L = detect_landmarks(source.generic, ind.target)
    e = metrics.landmark_errors(L.positions, ind.landmarks, ind.w_eye)
    assert np.median(e) < 0.08 and not L.low_confidence, (np.median(e), L.reason)
    # landmarks lie on the target, and faces/barycentrics say where
    on = np.einsum("kc,kcd->kd", L.barycentric, ind.target.V[ind.target.F[L.faces]])
    assert np.allclose(on, L.positions, atol=1e-9 * ind.w_eye * 1e3)


def test_detection_is_deterministic(source):
    ind = synth.make_individual(synth.Spec("d", seed=5, remesh="decimate", vertices=3000), source)
    a = detect_landmarks(source.generic, ind.target)
    b = detect_landmarks(source.generic, ind.target)
    assert np.array_equal(a.positions, b.positions)


def test_not_a_face_is_flagged(ict_generic):
    L = detect_landmarks(ict_generic, sphere())
    assert L.low_confidence and "does not look like the generic's face" in L.reason
    V, F = grid_mesh(30, 30)
    L = detect_landmarks(ict_generic, Mesh(200 * V, F))
    assert L.low_confidence


def test_far_too_small_target_is_an_error(ict_generic):
    V, F = grid_mesh(6, 5)
    with pytest.raises(LandmarkError, match="target has only 30 vertices: far too few to hold the landmark patches"):
        detect_landmarks(ict_generic, Mesh(V, F))


def test_real_scan_is_not_flagged(ict_generic, scans_dir):
    L = detect_landmarks(ict_generic, read_mesh(scans_dir / "niosh" / "NIOSH_medium_20k.stl"))
    assert not L.low_confidence
    assert 8.0 < L.alignment.s < 12.0  # centimetres to millimetres, give or take the head's size


def test_a_face_mask_that_ends_before_the_ears_is_aligned(ict_generic, scans_dir):
    # the real head cut to the part within 2.5 eye widths of its landmarks (0.4 of its extent): the
    # usual scale hypotheses put the landmarks 7 eye widths off and flag it; those of a small mask, tried
    # then, find the landmarks where the whole head has them
    from facexfer.bench import face_mask

    g = ict_generic
    head = read_mesh(scans_dir / "niosh" / "NIOSH_medium_20k.stl")
    whole = detect_landmarks(g, head)
    w = whole.alignment.s * g.w_eye
    mask = face_mask(head, whole.positions, w, radius=2.5)
    assert mask.n_vertices < 0.15 * head.n_vertices
    L = detect_landmarks(g, mask)
    e = np.linalg.norm(L.positions - whole.positions, axis=1) / w
    assert not L.low_confidence and np.median(e) < 0.03, (np.median(e), L.residual)


def test_patch_registration_recovers_a_known_shift():
    # a bump on a plane, and the same bump's patch displaced in the view plane: the 9 starts include
    # one near the truth, and the best of them brings the patch back onto the bump
    from facexfer.landmarks import _register_patch, _Surface

    n = 61
    x, y = np.meshgrid(np.linspace(-3, 3, n), np.linspace(-3, 3, n))
    z = np.exp(-(x ** 2 + y ** 2) / 0.5)
    V = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    target = Mesh(V, grid_mesh(n, n)[1])
    N = target.vertex_normals()
    patch = np.flatnonzero(np.hypot(V[:, 0], V[:, 1]) < 1.0)
    shift = np.array([0.35, -0.3, 0.0])
    err, T, still = _register_patch(V[patch] + shift, N[patch], _Surface(target), Similarity.identity(), 0.4, 20, 0.5)
    assert np.abs(T.apply(V[patch] + shift) - V[patch]).max() < 0.05  # back on the bump, within half a grid step
    assert err < 0.2 * still


def test_pipeline_keeps_the_first_pass_verdict(ict_generic):
    import facexfer

    r = facexfer.transfer(ict_generic, sphere(), expressions=["jawOpen"])
    assert r.landmarks_first_pass.low_confidence and r.landmarks.low_confidence
    # the first pass's reason stands, and what the fit showed is added to it
    assert r.landmarks.reason.startswith(r.landmarks_first_pass.reason) and r.landmarks.residual > 0.15


def test_batched_similarity_fits_recover_known_transforms():
    # each row of the batch recovers its own similarity from exact pairs; zero-weight pairs are ignored,
    # and with all weights one the answer is fit_similarity's
    from facexfer.geometry import fit_similarity
    from facexfer.landmarks import _similarity_fits

    rng = np.random.default_rng(3)
    X = rng.normal(size=(4, 30, 3))
    truth = [Similarity(s, rotation_matrix(rng.normal(size=3), a), rng.normal(size=3))
             for s, a in [(0.5, 0.3), (1.0, 1.2), (2.5, -0.7), (10.0, 2.9)]]
    C = np.stack([T.apply(x) for T, x in zip(truth, X)])
    w = np.ones((4, 30))
    w[:, :5] = 0.0
    C[:, :5] += 100.0  # outliers, weight zero
    s, R, t = _similarity_fits(X, C, w)
    for k, T in enumerate(truth):
        assert s[k] == pytest.approx(T.s, rel=1e-12)
        assert np.allclose(R[k], T.R, atol=1e-12) and np.allclose(t[k], T.t, atol=1e-10)
    noisy = C + rng.normal(scale=0.05, size=C.shape)
    s, R, t = _similarity_fits(X, noisy, np.ones((4, 30)))
    one = fit_similarity(X[2], noisy[2])
    assert s[2] == pytest.approx(one.s, rel=1e-12) and np.allclose(R[2], one.R) and np.allclose(t[2], one.t)


def test_refinement_pass_on_the_generic_itself_is_exact(ict_generic):
    # the fit of the generic onto itself is exact, so is its continuation: the landmarks are the generic's
    from facexfer.mesh import boundary_vertices

    g = ict_generic
    identity = Similarity(1.0, np.eye(3), np.zeros(3))
    L = detect_landmarks(g, g.neutral, g.neutral, alignment=identity)
    assert np.abs(L.positions - g.landmark_positions()).max() < 1e-9 * g.w_eye
    # every patch sits on the target; where its points touch an opening's rim they count as misses
    rim = boundary_vertices(g.neutral.F, g.neutral.n_vertices)
    inner = np.array([not rim[p].any() for p in patches(g)])
    assert inner.sum() >= 10 and L.errors[inner].max() < 1e-6 and L.errors[~inner].min() > 0.01


def test_refinement_pass_moves_landmarks_the_surface_asks_for(source):
    # the first fit pinned to landmarks displaced by 6% of w_eye: its two-step continuation without the
    # landmark term lets the surface pull them back, about 40% of the way (5.9% to 3.5% here)
    from facexfer import fit

    ind = synth.make_individual(synth.Spec("r", seed=11, sigma=0.7, remesh="retriangulate", vertices=15000), source)
    g = source.generic
    off = ind.landmarks + 0.06 * ind.w_eye * np.array([1.0, 0.0, 0.0])
    first = fit(g, ind.target, off)
    L = detect_landmarks(g, ind.target, first.mesh, alignment=first.alignment)
    before = metrics.landmark_errors(g.landmark_positions(first.mesh.V), ind.landmarks, ind.w_eye)
    after = metrics.landmark_errors(L.positions, ind.landmarks, ind.w_eye)
    assert np.median(after) < 0.8 * np.median(before), (np.median(before), np.median(after))


def test_refinement_pass_rejects_a_model_of_another_size(ict_generic):
    with pytest.raises(ValueError, match=r"fitted model must have the generic's 11248 vertices, shape \(11248, 3\); "
                                         r"got shape \(5, 3\)"):
        detect_landmarks(ict_generic, ict_generic.neutral, ict_generic.neutral.V[:5])


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(radius=0), ValueError, r"radius must be a number of eye widths in \[0\.1, 2\.0\] \(default 0\.5\); got 0"),
    (dict(radius=float("nan")), ValueError, r"radius must be a number of eye widths"),
    (dict(radius=100), ValueError, r"radius must be a number of eye widths .*got 100"),
    (dict(iterations=0), ValueError, r"iterations must be an integer of at least 1; got 0"),
    (dict(accept=0), ValueError, r"accept must be a number in \(0, 1\]; got 0"),
    (dict(alignment="x"), TypeError, r"alignment must be a facexfer.geometry.Similarity or None"),
], ids=["zero radius", "nan radius", "huge radius", "iterations", "accept", "alignment"])
def test_detection_options_are_checked(ict_generic, kwargs, error, message):
    # radius 0 once crashed the interpreter inside libigl's exact geodesics (an empty patch)
    g = ict_generic
    with pytest.raises(error, match=message):
        detect_landmarks(g, g.neutral, **kwargs)


def test_detection_names_an_argument_of_the_wrong_kind(ict_generic):
    with pytest.raises(TypeError, match=r"target must be a facexfer.Mesh; got dict"):
        detect_landmarks(ict_generic, {})
    with pytest.raises(TypeError, match=r"generic must be a facexfer.GenericModel; got dict"):
        detect_landmarks({}, ict_generic.neutral)


def test_half_a_face_is_flagged_low_confidence(ict_generic):
    # one side cut away through the nose: the missing eye's corners land on the other side, so the eye width
    # found is about half the one the face's alignment implies (0.54-0.69 measured; whole faces 0.88-1.15)
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    keep = V[F].mean(axis=1)[:, 0] > 0.0
    used = np.unique(F[keep])
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    half = Mesh(V[used], remap[F[keep]])
    lm = detect_landmarks(g, half)
    assert lm.low_confidence and "times as far apart as the face's alignment implies" in lm.reason
    whole = detect_landmarks(g, g.neutral)
    assert not whole.low_confidence and whole.reason == ""


def test_patches_smaller_than_the_triangles_still_hold_their_landmark(ict_generic):
    # radius 0.1 w_eye holds no whole triangle around some landmarks of the ICT skin (and a coarse generic's
    # triangles are larger than the default patch): each patch keeps its landmark's vertex and stays within the
    # radius, where an empty neighbourhood once crashed libigl's exact geodesics
    from facexfer.landmarks import _nearest_vertex

    g = ict_generic
    for k, idx in enumerate(patches(g, 0.1)):
        src = _nearest_vertex(g, k)
        assert src in idx
        assert np.linalg.norm(g.neutral.V[idx] - g.neutral.V[src], axis=1).max() <= 0.1 * g.w_eye * (1 + 1e-9)


@pytest.mark.parametrize("axis, degrees", [((1.0, 0.0, 0.0), 90.0), ((0.0, 1.0, 0.0), 180.0)])
def test_a_target_turned_beyond_45_degrees_is_found(source, axis, degrees):
    from facexfer.landmarks import MAX_RESIDUAL, PREALIGN_SCALES, _prealign, _Surface

    # a head exported Z-up, one facing away: beyond what the first search covers ...
    ind = synth.make_individual(synth.Spec("turn", seed=101, sigma=0.7, remesh="retriangulate", vertices=8000),
                                source)
    R = rotation_matrix(np.array(axis), np.radians(degrees))
    turned = Mesh(ind.target.V @ R.T, ind.target.F)
    g = source.generic
    assert _prealign(g, turned, _Surface(turned), _Surface(g.neutral), PREALIGN_SCALES)[1] > MAX_RESIDUAL
    # ... so the search is run again around each quarter turn of the axes
    L = detect_landmarks(g, turned)
    e = metrics.landmark_errors(L.positions, ind.landmarks @ R.T, ind.w_eye)
    assert np.median(e) < 0.08 and not L.low_confidence, (np.median(e), L.reason)


@pytest.mark.parametrize("axis, degrees", [((0.3, -0.8, 0.5), 163.0), ((-0.6, 0.2, 0.77), 117.0)])
def test_a_target_turned_at_random_gets_the_pose_of_the_unturned_one(source, axis, degrees):
    from facexfer.landmarks import prealign

    # ICP from the nearest hypothesis (up to 45 degrees away) stopped short of such poses (on the NIOSH heads,
    # up to 0.28 w_eye off); the search is run again around the pose it reached
    ind = synth.make_individual(synth.Spec("turn", seed=101, sigma=0.7, remesh="retriangulate", vertices=8000),
                                source)
    g = source.generic
    R = rotation_matrix(np.array(axis) / np.linalg.norm(axis), np.radians(degrees))
    T0, _ = prealign(g, ind.target)
    T, _ = prealign(g, Mesh(ind.target.V @ R.T, ind.target.F))
    e = metrics.landmark_errors(T.apply(g.landmark_positions()), T0.apply(g.landmark_positions()) @ R.T, ind.w_eye)
    assert e.max() < 0.015, e.max()  # the old search: 0.035 and 0.025


def test_mirror_residual_reads_where_the_midplane_cuts_the_face(ict_generic):
    from facexfer.landmarks import mirror_residual

    g = ict_generic
    w = g.w_eye
    at_rest = mirror_residual(g, Similarity(1.0, np.eye(3), np.zeros(3)), g.neutral)
    # the generic's left and right halves nearly mirror each other across its midplane; moved sideways by
    # half an eye width, the plane cuts the face off its middle
    aside = mirror_residual(g, Similarity(1.0, np.eye(3), np.array([0.5 * w, 0.0, 0.0])), g.neutral)
    assert at_rest < 0.01 and aside > 0.05, (at_rest, aside)
    # in eye widths, so the same in any pose and unit: the head and the alignment moved together
    sim = Similarity(25.4, rotation_matrix([0.3, 1.0, 0.2], np.radians(70.0)), np.array([3.0, -900.0, 12.0]))
    posed = Mesh(sim.apply(g.neutral.V), g.neutral.F)
    moved = Similarity(sim.s, sim.R, sim.apply(np.array([0.5 * w, 0.0, 0.0])))  # sim after the sideways move
    assert mirror_residual(g, sim, posed) == pytest.approx(at_rest, rel=0.1, abs=1e-4)
    assert mirror_residual(g, moved, posed) == pytest.approx(aside, rel=0.1)


def test_a_head_much_bigger_than_its_features_is_not_fitted_shrunken_to_one_side(source):
    from facexfer.landmarks import MAX_RESIDUAL, PREALIGN_SCALES, _prealign, _Surface

    # a strong identity (sigma 2.5): its head is 1.4 times the generic's for the same eye width, between the
    # first search's two scale guesses, and the one from 0.6 ends a shrunken generic an eye width to one side
    ind = synth.make_individual(synth.Spec("big", seed=322, sigma=2.5, remesh="retriangulate", vertices=8000),
                                source)
    g = source.generic

    def off(T):
        return np.median(np.linalg.norm(T.apply(g.landmark_positions()) - ind.landmarks, axis=1)) / ind.w_eye

    T_first, residual = _prealign(g, ind.target, _Surface(ind.target), _Surface(g.neutral), PREALIGN_SCALES)
    assert residual > MAX_RESIDUAL and off(T_first) > 0.9
    # the middle scale is searched too, and its pose kept because it puts the midplane through the face
    T, residual = prealign(g, ind.target)
    assert off(T) < 0.6 and residual > MAX_RESIDUAL  # still not the generic's face: flagged downstream


def test_a_wall_larger_than_the_head_behind_it_does_not_hide_the_head(ict_generic):
    """A scanner's backdrop: a wall 1.5 m across behind a head of 20 cm, a separate part, of a few big triangles
    here (a dense one too, in a probe). The largest part set the hypotheses' centre and scale, and the landmarks
    landed 14-17 eye widths off."""
    from facexfer.landmarks import _head_frames

    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    lo, hi = V.min(axis=0), V.max(axis=0)
    size = np.linalg.norm(hi - lo)
    x0, x1, y0, y1, z = lo[0] - 3 * size, hi[0] + 3 * size, lo[1] - 3 * size, hi[1] + 2 * size, lo[2] - 0.3 * size
    xs, ys = np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9))
    wall = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)])
    quads = [(i * 9 + j, i * 9 + j + 1, (i + 1) * 9 + j + 1, (i + 1) * 9 + j) for i in range(8) for j in range(8)]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    n = len(V)
    scene = Mesh(np.vstack([V, wall]), np.vstack([F, tris + n]))
    frames = _head_frames(scene)  # the scene, then the head (the most vertices), then the wall (the most area)
    assert len(frames) == 3 and np.allclose(frames[1][0], V.mean(axis=0)) and np.isclose(frames[1][1], size)
    T, residual = prealign(g, scene)
    lm = g.landmark_positions()
    assert residual < 0.06 and np.linalg.norm(T.apply(lm) - lm, axis=1).max() < 0.02 * g.w_eye
    assert len(_head_frames(g.neutral)) == 1  # one part: one place


def test_a_stray_part_far_off_does_not_move_the_alignment(ict_generic):
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    size = np.linalg.norm(np.ptp(V, axis=0))
    # a small box (a marker left in the scene) 10 head sizes away, and one just beside the head (an eyeball's
    # place): the first is no part of the face, the second is
    box = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * 0.05 * size
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    far, near = box + V.max(axis=0) + 10 * size, box + V.mean(axis=0)
    n = len(V)
    scene = Mesh(np.vstack([V, far, near]), np.vstack([F, tet + n, tet + n + 4]))
    part = scene.main_part()
    assert part[:n].all() and not part[n:n + 4].any() and part[n + 4:].all()
    T, residual = prealign(g, scene)
    lm = g.landmark_positions()
    assert residual < 0.06 and np.linalg.norm(T.apply(lm) - lm, axis=1).max() < 0.02 * g.w_eye
