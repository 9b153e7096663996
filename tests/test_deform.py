import numpy as np
import pytest

from facexfer import Mesh, fit, metrics, synth
from facexfer.deform import Schedule, correspond
from facexfer.geometry import Similarity, rotation_matrix


def test_generic_onto_itself_is_unchanged(ict_generic):
    g = ict_generic
    r = fit(g, g.neutral, g.landmark_positions())
    assert np.abs(r.mesh.V - g.neutral.V).max() <= 1e-9 * np.abs(g.neutral.V).max()
    assert len(r.steps) == 10 and {"ks", "kb", "km", "kc", "V"} <= set(r.steps[0])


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
