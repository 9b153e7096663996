import dataclasses

import numpy as np
import pytest

from facexfer import Mesh, fit, metrics, synth
from facexfer.deform import RELEASE_STEPS, Schedule, correspond, release_landmarks
from facexfer.geometry import Similarity, rotation_matrix


def test_generic_onto_itself_is_unchanged(ict_generic):
    g = ict_generic
    r = fit(g, g.neutral, g.landmark_positions())
    assert np.abs(r.mesh.V - g.neutral.V).max() <= 1e-9 * np.abs(g.neutral.V).max()
    assert len(r.steps) == len(Schedule.default()) and {"ks", "kb", "km", "kc", "V"} <= set(r.steps[0])


def test_similarity_of_the_generic_is_fitted_exactly(ict_generic):
    g = ict_generic
    sim = Similarity(0.01, rotation_matrix([0.0, 1.0, 0.3], np.radians(35.0)), np.array([0.2, 1.7, -0.1]))
    target = Mesh(sim.apply(g.neutral.V), g.neutral.F)
    r = fit(g, target, sim.apply(g.landmark_positions()))
    assert np.abs(r.mesh.V - target.V).max() <= 1e-9 * r.w_eye * 1e3
    assert r.w_eye == pytest.approx(0.01 * g.w_eye)


def test_cholmod_and_fallback_agree(ict_generic):
    g = ict_generic
    ind_V = g.neutral.V * [1.05, 0.97, 1.0]
    target = Mesh(ind_V, g.neutral.F)
    P = g.landmark_positions(ind_V)
    # one step of the schedule: the same system, so the same solution to solver precision
    one = Schedule(ks=(0.5,), kb=(2.0,), km=(500.0,), kc=(1000.0,), kc_back=(1000.0,), max_distance=(0.3,))
    a = fit(g, target, P, schedule=one, backend="cholmod")
    b = fit(g, target, P, schedule=one, backend="scipy")
    assert np.abs(a.mesh.V - b.mesh.V).max() < 1e-9 * a.w_eye
    assert np.abs(a.mesh.V - g.neutral.V).max() > 0.01 * a.w_eye  # and it did move


def test_supernodal_and_simplicial_fits_agree(ict_generic, monkeypatch):
    # the fit's large systems factor supernodal where CHOLMOD's BLAS is fast: the same solves, to solver precision
    from facexfer import deform

    g = ict_generic
    target = Mesh(g.neutral.V * [1.05, 0.97, 1.0], g.neutral.F)
    P = g.landmark_positions(target.V)
    # one step: the same system from the same pairs (a later step's pairs could differ at a threshold)
    one = Schedule(ks=(0.5,), kb=(2.0,), km=(500.0,), kc=(1000.0,), kc_back=(0.0,), max_distance=(0.3,))
    fits = {}
    for pays in (False, True):
        monkeypatch.setattr(deform, "supernodal_pays", lambda: pays)
        fits[pays] = fit(g, target, P, schedule=one).mesh.V
        mode = "supernodal" if pays else "simplicial"
        assert deform._operators(g, True).solvers[("auto", mode)].mode == mode  # the fit's default backend
    assert np.abs(fits[True] - fits[False]).max() < 1e-9 * np.ptp(fits[True], axis=0).max()
    assert np.abs(fits[True] - g.neutral.V).max() > 0.01 * g.w_eye  # and it did move


def test_fit_beats_the_similarity_start(ict_dir):
    source = synth.Source.from_ict(ict_dir)
    ind = synth.make_individual(synth.Spec("f", seed=8, sigma=1.0, remesh="retriangulate", vertices=15000), source)
    g = source.generic
    r = fit(g, ind.target, ind.landmarks)
    narrow = np.arange(6706)
    e = metrics.correspondence_errors(r.mesh.V, ind.generic_positions, ind.covered, ind.w_eye, narrow)
    e0 = metrics.correspondence_errors(r.steps[0]["V"] * 0 + r.alignment.apply(g.neutral.V), ind.generic_positions,
                                       ind.covered, ind.w_eye, narrow)
    assert e.mean() < 0.6 * e0.mean() and e.mean() < 0.05
    assert metrics.fit_residual(r.mesh, ind.target, ind.w_eye, narrow) < 0.01
    assert metrics.flipped_triangles(r.mesh, g.neutral) == 0


def test_correspondence_marks_far_vertices_uncovered(ict_generic):
    g = ict_generic
    far = Mesh(np.vstack([g.neutral.V, g.neutral.V[:3] + [0, 0, 100.0]]),
               np.vstack([g.neutral.F, [[11248, 11249, 11250]]]))
    c = correspond(g.neutral, far, g.w_eye)
    assert c.covered[:11248].mean() > 0.99 and not c.covered[11248:].any()


def test_schedule_lengths_must_agree():
    with pytest.raises(ValueError, match="Schedule arrays must have one length"):
        Schedule(ks=(1.0,), kb=(1.0, 2.0), km=(1.0,), kc=(1.0,), kc_back=(0.0,), max_distance=(1.0,))
    assert len(Schedule.paper()) == 10 and Schedule.paper().kc[0] == 0.0


def test_coarse_generic_lies_on_the_generic_and_holds_its_landmarks(ict_generic, tmp_path):
    from facexfer import GenericModel
    from facexfer.deform import coarse_generic
    from facexfer.geometry import closest_points

    g = ict_generic
    cg, P = coarse_generic(g, 4000)
    assert cg.neutral.n_faces <= 4000 and cg.neutral.n_vertices < g.neutral.n_vertices / 4
    # every coarse vertex on the generic's surface; every landmark exactly where the generic has it
    assert closest_points(cg.neutral.V, g.neutral).distance.max() < 1e-9 * g.w_eye
    assert np.abs(cg.landmark_positions() - g.landmark_positions()).max() < 1e-12 * g.w_eye
    # P carries the coarse model back: rows are barycentric weights, and it reproduces the generic closely
    assert P.shape == (g.neutral.n_vertices, cg.neutral.n_vertices)
    assert np.allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0) and P.min() >= 0
    assert np.linalg.norm(P @ cg.neutral.V - g.neutral.V, axis=1).max() < 0.1 * g.w_eye
    # cached in the model and saved with it
    back = GenericModel.load(g.save(tmp_path / "g.npz"))
    cb, Pb = coarse_generic(back, 4000)
    assert np.array_equal(cb.neutral.V, cg.neutral.V) and (Pb != P).nnz == 0


def _two_steps(**kw):
    return Schedule(ks=(1.0, 0.1), kb=(10.0, 1.0), km=(100.0, 1000.0), kc=(0.0, 3000.0), kc_back=(0.0, 0.0),
                    max_distance=(0.5, 0.1), iterations=3, coarse_steps=2, coarse_faces=4000, **kw)


@pytest.mark.parametrize("schedule, tolerance", [
    (Schedule.default(), 1e-9),
    (_two_steps(reuse_factor=True), 1e-9),
    # nearest-vertex tangent planes are not the exact closest points of the coarse vertices
    (_two_steps(reuse_factor=True, approximate=True), 0.02),
    # pairs chosen by position and normal: exact where the exact closest point is a candidate
    (_two_steps(coarse_normal_weight=0.3), 1e-9),
    (_two_steps(reuse_factor=True, approximate=True, coarse_normal_weight=0.3), 0.02),
], ids=["default", "coarse-reused", "coarse-approximate-reused", "coarse-by-normal", "coarse-approximate-by-normal"])
def test_fit_variants_onto_a_similar_generic(ict_generic, schedule, tolerance):
    # coarse steps and reused factorisations keep the generic's own shape (in any pose and unit)
    # as their fixed point, exactly; approximate closest points keep it to a fraction of an edge
    g = ict_generic
    sim = Similarity(25.4, rotation_matrix([0.3, 1.0, 0.0], np.radians(20.0)), np.array([5.0, -30.0, 900.0]))
    target = Mesh(sim.apply(g.neutral.V), g.neutral.F)
    r = fit(g, target, sim.apply(g.landmark_positions()), schedule=schedule)
    assert np.abs(r.mesh.V - target.V).max() <= tolerance * r.w_eye
    assert [s["coarse"] for s in r.steps] == [k < schedule.coarse_steps for k in range(len(schedule))]
    assert all(s["V"].shape == g.neutral.V.shape for s in r.steps)


def test_coarse_steps_match_the_full_resolution_fit(ict_dir):
    # the early, stiff steps resolve as well on the coarse generic: the fitted shapes agree closely
    import dataclasses

    source = synth.Source.from_ict(ict_dir)
    ind = synth.make_individual(synth.Spec("c", seed=9, sigma=1.0, remesh="retriangulate", vertices=12000), source)
    g = source.generic
    d = Schedule.default()
    full = fit(g, ind.target, ind.landmarks,
               schedule=dataclasses.replace(d, coarse_steps=0, iterations=d.coarse_iterations))
    coarse = fit(g, ind.target, ind.landmarks)
    narrow = np.arange(6706)
    e_full = metrics.correspondence_errors(full.mesh.V, ind.generic_positions, ind.covered, ind.w_eye, narrow)
    e_coarse = metrics.correspondence_errors(coarse.mesh.V, ind.generic_positions, ind.covered, ind.w_eye, narrow)
    assert e_coarse.mean() < 1.1 * e_full.mean()
    assert np.percentile(np.linalg.norm(coarse.mesh.V - full.mesh.V, axis=1)[narrow], 95) < 0.05 * ind.w_eye


def test_schedule_rejects_more_coarse_steps_than_steps():
    with pytest.raises(ValueError, match="coarse_steps must be between 0 and the 1 steps; got 2"):
        Schedule(ks=(1.0,), kb=(1.0,), km=(1.0,), kc=(1.0,), kc_back=(0.0,), max_distance=(1.0,), coarse_steps=2)


def _one_step(iterations, relaxation):
    return Schedule(ks=(0.3,), kb=(30.0,), km=(300.0,), kc=(1000.0,), kc_back=(0.0,), max_distance=(0.5,),
                    iterations=iterations, coarse_steps=1, coarse_faces=2000, reuse_factor=True,
                    relaxation=relaxation)


def test_relaxed_updates_approach_the_same_fit_faster(ict_generic):
    # over-relaxation changes how fast the closest-point updates converge, not where they go
    g = ict_generic
    V = g.neutral.V * [1.08, 0.95, 1.0]
    target, P = Mesh(V, g.neutral.F), g.landmark_positions(V)
    converged = fit(g, target, P, schedule=_one_step(300, 1.8)).mesh.V
    plain = fit(g, target, P, schedule=_one_step(40, 1.0)).mesh.V
    relaxed = fit(g, target, P, schedule=_one_step(40, 1.8)).mesh.V
    def error(X):
        return np.linalg.norm(X - converged, axis=1).mean() / g.w_eye
    assert error(relaxed) < 0.7 * error(plain)
    assert np.linalg.norm(fit(g, target, P, schedule=_one_step(300, 1.0)).mesh.V - converged, axis=1).mean() \
        < 0.5 * error(plain) * g.w_eye


def test_a_fit_continues_from_initial_positions(ict_generic):
    g = ict_generic
    tail = Schedule.default().tail(2)
    assert len(tail) == 2 and tail.coarse_steps == 0 and tail.kc == Schedule.default().kc[-2:]
    # the generic onto itself, continued from itself, stays itself
    r = fit(g, g.neutral, g.landmark_positions(), schedule=tail, initial=g.neutral.V)
    assert np.abs(r.mesh.V - g.neutral.V).max() <= 1e-9 * np.abs(g.neutral.V).max() and len(r.steps) == 2
    # the start matters: from a displaced start the result differs from the aligned start's
    moved = g.neutral.V + 0.05 * g.w_eye * g.neutral.vertex_normals()
    target = Mesh(g.neutral.V * [1.05, 1.0, 1.0], g.neutral.F)
    a = fit(g, target, g.landmark_positions(target.V), schedule=tail, initial=moved).mesh.V
    b = fit(g, target, g.landmark_positions(target.V), schedule=tail).mesh.V
    assert np.abs(a - b).max() > 1e-4 * g.w_eye


def test_release_from_wrong_landmarks_lets_the_surface_correct_them(ict_generic):
    # the generic stretched by 5% across, fitted from landmarks displaced 5% of w_eye sideways: the pins
    # drag the surface around them along it; released, the surface pulls the landmark points back
    g = ict_generic
    target = Mesh(g.neutral.V * [1.05, 1.0, 1.0], g.neutral.F)
    true = g.landmark_positions(target.V)
    pinned = fit(g, target, true + 0.05 * g.w_eye * np.array([0.0, 1.0, 0.0]))
    released = release_landmarks(g, target, pinned.mesh)
    assert len(released.steps) == RELEASE_STEPS and all(s["km"] == 0.0 for s in released.steps)
    before = np.linalg.norm(g.landmark_positions(pinned.mesh.V) - true, axis=1)
    after = np.linalg.norm(g.landmark_positions(released.mesh.V) - true, axis=1)
    assert np.median(after) < 0.8 * np.median(before), (np.median(before), np.median(after))
    # and on the generic itself there is nothing to release
    same = release_landmarks(g, g.neutral, g.neutral.V).mesh.V
    assert np.abs(same - g.neutral.V).max() <= 1e-9 * np.abs(g.neutral.V).max()


@pytest.mark.parametrize("call, message", [
    (lambda g: release_landmarks(g, g.neutral, g.neutral.V[:5]),
     r"fitted model must have the generic's 11248 vertices, shape \(11248, 3\); got shape \(5, 3\)"),
    (lambda g: fit(g, g.neutral, g.landmark_positions(), initial=g.neutral.V),
     "needs a schedule without coarse steps"),
    (lambda g: fit(g, g.neutral, g.landmark_positions(), schedule=Schedule.default().tail(1), initial=g.neutral.V[:5]),
     r"initial positions must have the generic's shape \(11248, 3\); got \(5, 3\)"),
    (lambda g: Schedule.default().tail(0), "tail needs an integer between 1 and 20 steps; got 0"),
    (lambda g: Schedule.default().tail(1.5), "tail needs an integer between 1 and 20 steps; got 1.5"),
    (lambda g: release_landmarks(g, g.neutral, g.neutral.V, steps=1.5), "tail needs an integer"),
    (lambda g: Schedule.paper(0), "Schedule.paper needs an integer number of steps of at least 1; got 0"),
    (lambda g: dataclasses.replace(Schedule.paper(2), kc=(0.0, -3000.0)),
     r"Schedule.kc must be finite and at least 0 at every step; got \(0.0, -3000.0\)"),
    (lambda g: dataclasses.replace(Schedule.paper(2), ks=(1.0, float("nan"))), r"Schedule.ks must be finite"),
    (lambda g: dataclasses.replace(Schedule.paper(2), ks=1.0), r"Schedule.ks must be a sequence, one value per step"),
    (lambda g: dataclasses.replace(Schedule.paper(2), ks="ab"), r"Schedule.ks must be a sequence"),
    (lambda g: dataclasses.replace(Schedule.paper(2), kb=("a", "b")), r"Schedule.kb must hold numbers"),
    (lambda g: dataclasses.replace(Schedule.paper(2), max_distance=(1.0, 0.0)),
     r"Schedule.max_distance must be above 0 at every step"),
    (lambda g: dataclasses.replace(Schedule.paper(2), iterations=0), r"Schedule.iterations must be an integer of at "
                                                                     r"least 1; got 0"),
    (lambda g: dataclasses.replace(Schedule.paper(2), iterations=1.5), r"Schedule.iterations must be an integer"),
    (lambda g: dataclasses.replace(Schedule.default(), coarse_faces=10), r"Schedule.coarse_faces must be an integer "
                                                                         r"of at least 100; got 10"),
    (lambda g: dataclasses.replace(Schedule.default(), coarse_iterations=0), r"coarse_iterations must be None or"),
    (lambda g: fit(g, g.neutral, g.landmark_positions(), schedule=Schedule.default().tail(1),
                   initial=np.full_like(g.neutral.V, np.nan)), r"initial positions must be finite; 11248 vertices"),
    (lambda g: _one_step(2, 2.0), r"relaxation must be in \(0, 2\); got 2.0"),
    (lambda g: dataclasses.replace(Schedule.default(), opening_weight=-1.0),
     "opening_weight must be at least 0; got -1.0"),
    (lambda g: dataclasses.replace(Schedule.default(), coarse_normal_weight=-0.5),
     "coarse_normal_weight must be at least 0; got -0.5"),
], ids=["release-shape", "initial-with-coarse-steps", "initial-shape", "tail-length", "tail-float", "release-steps",
        "paper-steps", "negative-weight", "nan-weight", "scalar-weight", "string-weight", "text-weights",
        "zero-distance", "iterations", "float-iterations", "coarse-faces", "coarse-iterations", "initial-nan",
        "relaxation", "opening-weight", "coarse-normal-weight"])
def test_fit_options_reject_bad_values(ict_generic, call, message):
    with pytest.raises(ValueError, match=message):
        call(ict_generic)


@pytest.mark.parametrize("call, message", [
    (lambda g: fit(g, {"V": 1}, g.landmark_positions()), r"target must be a facexfer.Mesh; got dict \(for arrays"),
    (lambda g: fit(None, g.neutral, g.landmark_positions()), r"generic must be a facexfer.GenericModel; got NoneType"),
    (lambda g: fit(g, g.neutral, g.landmark_positions(), schedule={}), r"schedule must be a facexfer.deform.Schedule"),
    (lambda g: fit(g, g.neutral, alignment="x"), r"alignment must be a facexfer.geometry.Similarity or None; got str"),
    (lambda g: release_landmarks(g, g.neutral.V, g.neutral.V), r"target must be a facexfer.Mesh; got ndarray"),
], ids=["target", "generic", "schedule", "alignment", "release-target"])
def test_fit_names_an_argument_of_the_wrong_kind(ict_generic, call, message):
    with pytest.raises(TypeError, match=message):
        call(ict_generic)


def test_an_empty_schedule_is_refused_not_replaced_by_the_default():
    with pytest.raises(ValueError, match="a Schedule needs at least one step; got none"):
        Schedule(ks=(), kb=(), km=(), kc=(), kc_back=(), max_distance=())


def test_correspondence_tells_touching_sheets_apart_by_their_normals():
    # two sheets 0.01 apart facing each other, like lips that meet: a target point 0.006 above the lower
    # sheet, with the lower sheet's normal, is nearer the upper sheet; the normals pick the lower one
    from facexfer.deform import NORMAL_WEIGHT

    lower = np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    upper = lower + [0, 0, 0.01]
    V = np.vstack([lower, upper])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])  # lower faces up (+z), upper faces down
    fitted = Mesh(V, F)
    P = np.array([[0.1, 0.2, 0.006], [0.3, -0.1, 0.006], [-0.2, 0.4, 0.006]])
    target = Mesh(P, np.array([[0, 2, 1]]))  # normal +z, as the lower sheet's
    assert np.allclose(target.vertex_normals(), [0, 0, 1])
    plain = correspond(fitted, target, w_eye=1.0, normal_weight=0.0)
    assert set(plain.faces) <= {2, 3} and np.allclose(plain.distance, 0.004) and not plain.covered.any()
    aware = correspond(fitted, target, w_eye=1.0)
    assert NORMAL_WEIGHT > 0 and set(aware.faces) <= {0, 1} and aware.covered.all()
    assert np.allclose(aware.distance, 0.006)
    points = np.einsum("kc,kcd->kd", aware.bary, V[F[aware.faces]])
    assert np.allclose(points, P * [1, 1, 0])


def test_fold_repair_unfolds_and_keeps_the_rest(ict_generic):
    # a vertex dragged across its neighbours folds its triangles; the repair drops the closest-point
    # pairs around them and solves again: the folds go, and on the generic itself the rest is untouched
    from facexfer.deform import DeformableModel, _repair_folds
    from facexfer.mesh import face_normals

    g = ict_generic
    model = DeformableModel(g, g.neutral, g.landmark_positions())
    X = model.V0.copy()
    v = 1000
    ring = np.unique(model.F[(model.F == v).any(axis=1)])
    X[v] = X[ring[ring != v]].mean(axis=0) + 3 * (X[ring[ring != v]] - X[v]).mean(axis=0)
    before = np.sum(np.einsum("ij,ij->i", face_normals(X, model.F), face_normals(model.V0, model.F)) < 0)
    assert before > 0
    w = {k: float(getattr(Schedule.default(), k)[-1]) for k in ("ks", "kb", "km", "kc", "kc_back", "max_distance")}
    Y = _repair_folds(model, X, w)
    assert np.sum(np.einsum("ij,ij->i", face_normals(Y, model.F), face_normals(model.V0, model.F)) < 0) == 0
    assert np.abs(Y - model.V0).max() < 1e-6


def test_region_stretch_is_the_stretch_of_the_regions_own_triangles(ict_generic):
    # all vertices: the whole stretch operator; none: nothing; a patch: positive semi-definite, zero on
    # translations, and blind to displacements outside the patch
    from facexfer.deform import DeformableModel, _region_stretch

    g = ict_generic
    model = DeformableModel(g, g.neutral, g.landmark_positions())
    n = len(model.V0)
    assert np.allclose(_region_stretch(model, np.ones(n, dtype=bool)), model._fixed[0])
    assert not _region_stretch(model, np.zeros(n, dtype=bool)).any()
    region = np.linalg.norm(model.V0 - model.V0[1000], axis=1) < 0.3
    K = model.pattern.matrix(_region_stretch(model, region))
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    assert np.einsum("ij,ij->", d, K @ d) > 0
    assert np.abs(K @ np.ones(n)).max() < 1e-9
    assert np.abs(K @ np.where(region, 0.0, rng.normal(size=n))).max() < 1e-12


def test_openings_are_the_eye_and_mouth_loops_of_the_ict_skin(ict_generic):
    from facexfer.deform import openings
    from facexfer.mesh import boundary_vertices, edge_counts

    g = ict_generic
    o = openings(g.neutral.V, g.neutral.F, g.w_eye)
    boundary = np.flatnonzero(boundary_vertices(g.neutral.F, g.neutral.n_vertices))
    assert set(o.vertices) < set(boundary) and len(o) == 42 + 42 + 74  # two eyes and the mouth; not the neck
    # prev and next are neighbours along a boundary edge
    edges, counts = edge_counts(g.neutral.F)
    rim = {tuple(sorted(e)) for e in edges[counts == 1].tolist()}
    assert all(tuple(sorted((a, b))) in rim for a, b in zip(o.vertices.tolist(), o.next.tolist()))
    prev_of = dict(zip(o.vertices.tolist(), o.prev.tolist()))
    assert all(prev_of[b] == a for a, b in zip(o.vertices.tolist(), o.next.tolist()))
    # each vertex knows its loop: three loops, 42, 42 and 74 vertices, and a loop's next stays in it
    loop_of = dict(zip(o.vertices.tolist(), o.loop.tolist()))
    assert sorted(np.bincount(o.loop).tolist()) == [42, 42, 74]
    assert all(loop_of[b] == k for b, k in zip(o.next.tolist(), o.loop.tolist()))


def test_fit_puts_the_openings_on_the_targets_opening(ict_generic):
    # the target is the generic with one ring of triangles cut away around each opening: the openings'
    # pairs pull the generic's loops out towards the target's larger openings (the one full-resolution step
    # of the default schedule goes most of the way, against the stiffness); without them they stay put
    from facexfer.deform import openings

    g = ict_generic
    o = openings(g.neutral.V, g.neutral.F, g.w_eye)
    F = g.neutral.F
    cut = np.isin(F, o.vertices).any(axis=1)
    target = Mesh(g.neutral.V, F[~cut])  # unreferenced vertices are fine: only its triangles count
    new_loop = np.setdiff1d(np.unique(F[cut]), o.vertices)
    ring_gap = np.linalg.norm(g.neutral.V[o.vertices][:, None] - g.neutral.V[new_loop][None], axis=2).min(axis=1)
    P = g.landmark_positions()

    def gap_to_target_loop(schedule):
        V = fit(g, target, P, schedule=schedule).mesh.V
        return np.linalg.norm(V[o.vertices][:, None] - g.neutral.V[new_loop][None], axis=2).min(axis=1)

    on = gap_to_target_loop(Schedule.default())
    off = gap_to_target_loop(dataclasses.replace(Schedule.default(), opening_weight=0.0))
    assert np.median(ring_gap) > 0.02 * g.w_eye  # a ring is a real distance (0.04 w_eye)
    assert np.allclose(off, ring_gap)  # without the pairs an opening's rim has nothing to follow
    assert np.median(on) < 0.6 * np.median(ring_gap)


def test_a_closed_target_gives_the_openings_nothing_to_pair_with(ict_generic, scans_dir):
    # a closed scan has no boundary edges: the opening weight changes nothing, exactly
    from facexfer import detect_landmarks, read_mesh
    from facexfer.deform import openings
    from facexfer.mesh import boundary_vertices

    g = ict_generic
    scan = read_mesh(scans_dir / "niosh" / "NIOSH_medium_20k.stl")
    assert not boundary_vertices(scan.F, scan.n_vertices).any() and len(openings(scan.V, scan.F, 10 * g.w_eye)) == 0
    P = detect_landmarks(g, scan).positions
    fitted = fit(g, scan, P)
    on = fitted.mesh.V
    off = fit(g, scan, P, schedule=dataclasses.replace(Schedule.default(), opening_weight=0.0)).mesh.V
    assert np.array_equal(on, off)
    # so it is closed at all three of the generic's openings, named by their nearest landmarks
    from facexfer.deform import missing_openings

    missing = missing_openings(g, fitted.mesh, scan, fitted.w_eye)
    assert len(missing) == 3 and {"upper_lid_l", "upper_lid_r"} <= set(missing)
    assert set(missing) - {"upper_lid_l", "upper_lid_r"} <= {"upper_lip", "lower_lip", "mouth_corner_l", "mouth_corner_r"}
    # its nostrils are filled in: the generic's are squeezed inside out unless the repair holds them
    # (37 folded triangles here before the repair stiffened what it releases)
    assert metrics.flipped_triangles(fitted.mesh, g.neutral.with_vertices(fitted.alignment.apply(g.neutral.V))) == 0


def test_turn_is_the_least_rotation_between_normals():
    from facexfer.deform import _turn

    z, x, y = np.eye(3)[[2, 0, 1]]
    a, b = np.tile(z, (3, 1)), np.tile(x, (3, 1))
    # z onto x is a quarter turn about y: z -> x, y stays, x -> -z
    assert np.allclose(_turn(np.array([z, y, x]), a, b), [x, y, -z])
    assert np.allclose(_turn(np.array([x, y, z]), a, a), [x, y, z])  # no turn


def test_pairs_by_normal_find_the_side_whose_normal_agrees():
    # a roof: two planes meeting at a ridge along y. A point just above the left slope, looking for the
    # right slope's normal, pairs with a vertex of the right slope; looking for its own, with the left.
    from facexfer.deform import _TargetIndex

    u = np.linspace(-1.0, 1.0, 21)
    X, Y = np.meshgrid(u, u, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), 0.5 - 0.5 * np.abs(X.ravel())]
    ij = np.arange(21 * 21).reshape(21, 21)
    F = np.vstack([np.c_[ij[:-1, :-1].ravel(), ij[1:, :-1].ravel(), ij[1:, 1:].ravel()],
                   np.c_[ij[:-1, :-1].ravel(), ij[1:, 1:].ravel(), ij[:-1, 1:].ravel()]])
    t = _TargetIndex(Mesh(V, F))
    left, right = np.array([-0.5, 0.0, 1.0]) / np.sqrt(1.25), np.array([0.5, 0.0, 1.0]) / np.sqrt(1.25)
    P = np.array([[-0.3, 0.0, 0.36], [-0.3, 0.0, 0.36]])
    v, C = t.nearest_by_normal(P, np.array([left, right]), scale=1.0)
    assert V[v[0], 0] < 0 < V[v[1], 0]
    # each point is projected onto its vertex's tangent plane
    assert np.allclose(np.einsum("ij,ij->i", C - V[v], t.vertex_normals[v]), 0.0, atol=1e-12)



@pytest.mark.parametrize("weight", [0.0, 0.3])
def test_where_a_cut_target_has_no_data_nothing_pulls(ict_generic, weight):
    # the generic's own neutral with its top cut away: the fit stays the generic, also past the cut,
    # where no target point (closest or by normal) may pull it onto the cut's edge or beyond
    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    keep = V[F].mean(axis=1)[:, 1] < np.percentile(V[:, 1], 80)
    used = np.unique(F[keep])
    index = np.full(len(V), -1)
    index[used] = np.arange(len(used))
    cut = Mesh(V[used], index[F[keep]])
    schedule = dataclasses.replace(Schedule.default(), coarse_normal_weight=weight)
    r = fit(g, cut, g.landmark_positions(), schedule=schedule)
    assert np.abs(r.mesh.V - V).max() <= 1e-9 * np.abs(V).max()


def test_the_fit_compares_with_a_noisy_targets_averaged_normals(ict_generic):
    import facexfer.deform as deform
    from facexfer.mesh import NOISY

    V = ict_generic.neutral.V
    edge = np.median(np.linalg.norm(V[ict_generic.neutral.F[:, 0]] - V[ict_generic.neutral.F[:, 1]], axis=1))
    noisy = Mesh(V + 0.15 * edge * np.random.default_rng(3).standard_normal(V.shape), ict_generic.neutral.F)
    assert noisy.surface_noise() > NOISY
    assert not np.allclose(noisy.matching_normals(), noisy.vertex_normals())
    index = deform._target_index(noisy)
    assert index.vertex_normals is noisy.matching_normals()
    corners = noisy.matching_normals()[noisy.F].sum(axis=1)  # the exact closest points' 60 degree test
    np.testing.assert_allclose(index.face_normals, corners / np.linalg.norm(corners, axis=1, keepdims=True))
    clean = ict_generic.neutral
    index = deform._target_index(clean)
    assert index.vertex_normals is clean.vertex_normals()
    np.testing.assert_array_equal(index.face_normals, clean.face_normals())


@pytest.mark.parametrize("call, error, message", [
    (lambda g: correspond(g.neutral.V, g.neutral, 1.0), TypeError, r"fitted must be a facexfer.Mesh; got ndarray"),
    (lambda g: correspond(g.neutral, g.neutral, 0.0), ValueError, r"w_eye must be a finite number above 0; got 0.0"),
    (lambda g: correspond(g.neutral, g.neutral, float("nan")), ValueError, r"w_eye must be a finite number above 0"),
    (lambda g: correspond(g.neutral, g.neutral, 1.0, max_distance=-1), ValueError, r"max_distance must be a finite"),
    (lambda g: correspond(g.neutral, g.neutral, 1.0, normal_weight=-1), ValueError, r"normal_weight must be a finite"),
], ids=["fitted", "zero w_eye", "nan w_eye", "max_distance", "normal_weight"])
def test_correspondence_checks_its_arguments(ict_generic, call, error, message):
    # each of these once returned every target vertex uncovered, without a word
    with pytest.raises(error, match=message):
        call(ict_generic)


def test_missing_openings_are_the_ones_the_target_is_closed_at(ict_generic):
    import igl

    from facexfer.deform import OPENING_PERIMETER, missing_openings

    g = ict_generic
    V, F = g.neutral.V, g.neutral.F
    assert missing_openings(g, V, g.neutral, g.w_eye) == []  # the generic itself has every opening
    # the mouth filled with a fan of triangles: the eyes are still open, the mouth is not
    loops = [np.asarray(l) for l in igl.boundary_loop_all(F)]
    perimeter = [np.linalg.norm(V[l] - V[np.roll(l, -1)], axis=1).sum() / g.w_eye for l in loops]
    mouth = max((l for l, p in zip(loops, perimeter) if p < OPENING_PERIMETER), key=len)
    centre = len(V)
    fan = np.c_[np.roll(mouth, -1), mouth, np.full(len(mouth), centre)]
    closed = Mesh(np.vstack([V, V[mouth].mean(axis=0)]), np.vstack([F, fan]))
    missing = missing_openings(g, V, closed, g.w_eye)
    assert len(missing) == 1 and missing[0] in {"upper_lip", "lower_lip", "mouth_corner_l", "mouth_corner_r"}
    # the fitted positions are what is looked at: the generic moved away from the target finds no opening there
    assert len(missing_openings(g, V + [0, 0, 1.0 * g.w_eye], g.neutral, g.w_eye)) == 3


def _bump(V, centre, height, radius):
    """V moved along z by a Gaussian bump: a local, smooth change of shape."""
    out = V.copy()
    out[:, 2] += height * np.exp(-np.sum((V - centre) ** 2, axis=1) / (2 * radius ** 2))
    return out


def test_uneven_stretch_is_zero_for_a_similarity_and_grows_with_a_local_change(ict_generic):
    from facexfer.deform import uneven_stretch

    g = ict_generic
    V, w = g.neutral.V, g.w_eye
    assert uneven_stretch(g, V) == 0.0
    sim = Similarity(3.0, rotation_matrix([0.3, 1.0, 0.2], np.radians(70)), np.array([5.0, -2.0, 40.0]))
    assert uneven_stretch(g, sim.apply(V)) < 1e-12  # a uniform scale, turn and move stretch nothing unevenly
    nose = g.landmark_positions()[g.landmark_names.index("nose_tip")]
    small, large = (uneven_stretch(g, _bump(V, nose, h * w, 0.5 * w)) for h in (0.1, 0.4))
    assert 0 < small < large
    # equivariant: the same change seen in another frame and unit reads the same
    assert uneven_stretch(g, sim.apply(_bump(V, nose, 0.4 * w, 0.5 * w))) == pytest.approx(large, rel=1e-9)
    # a change far from every landmark (the back of the head) is not the face's
    back = V[np.argmin(V[:, 2])]
    assert np.linalg.norm(g.landmark_positions() - back, axis=1).min() > 3 * w
    assert uneven_stretch(g, _bump(V, back, 0.4 * w, 0.5 * w)) < 1e-12


def test_uneven_stretch_leaves_out_what_the_target_has_no_data_for(ict_generic):
    from facexfer.deform import uneven_stretch

    g = ict_generic
    V, F, w = g.neutral.V, g.neutral.F, g.w_eye
    chin = g.landmark_positions()[g.landmark_names.index("chin")]
    X = _bump(V, chin, 0.4 * w, 0.4 * w)
    # the target: the generic without the chin (a face mask cut above it); the fit's chin is off it
    keep = np.linalg.norm(V[F].mean(axis=1) - chin, axis=1) > 2.0 * w  # where the bump is below 1e-5 w_eye
    target = Mesh(V, F[keep])
    assert uneven_stretch(g, X) > 0.02
    assert uneven_stretch(g, X, target, w) < 1e-5  # where the fit lies on the target it is the generic
    assert uneven_stretch(g, V, target, w) < 1e-12


@pytest.mark.parametrize("args, message", [
    (lambda g: (g.neutral.V[:10],), r"fitted must be the generic's 11248 vertices, \(n, 3\) and finite; got shape \(10, 3\)"),
    (lambda g: (g.neutral.V * np.nan,), "got shape \\(11248, 3\\) with non-finite values"),
    (lambda g: (g.neutral.V, g.neutral, None), "a target needs a Mesh and its eye width w_eye > 0; got Mesh and w_eye=None"),
    (lambda g: (g.neutral.V, g.neutral.V, 1.0), "got ndarray and w_eye=1.0"),
])
def test_uneven_stretch_names_what_is_wrong(ict_generic, args, message):
    from facexfer.deform import uneven_stretch

    with pytest.raises(ValueError, match=message):
        uneven_stretch(ict_generic, *args(ict_generic))
