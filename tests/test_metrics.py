import numpy as np
import pytest

from facexfer import Mesh, metrics


def test_landmark_errors_hand_computed():
    e = metrics.landmark_errors([[0, 0, 0], [3, 4, 0]], [[0, 0, 1], [0, 0, 0]], w_eye=2.0)
    assert np.allclose(e, [0.5, 2.5])


def test_summary_hand_computed():
    s = metrics.summary([0.01, 0.02, 0.03, 0.5], within=0.08)
    assert s["mean"] == pytest.approx(0.14) and s["median"] == pytest.approx(0.025)
    assert s["within"] == 0.75 and s["max"] == 0.5 and s["n"] == 4
    assert np.isnan(metrics.summary([])["mean"])


def test_correspondence_errors_respect_coverage_and_selection():
    true = np.zeros((4, 3))
    fitted = np.array([[1.0, 0, 0], [0, 2, 0], [0, 0, 3], [9, 9, 9]])
    covered = np.array([True, True, True, False])
    assert np.allclose(metrics.correspondence_errors(fitted, true, covered, 2.0), [0.5, 1.0, 1.5])
    assert np.allclose(metrics.correspondence_errors(fitted, true, covered, 2.0, vertices=[1, 3]), [1.0])


def test_relative_l2():
    assert metrics.relative_l2(np.ones((2, 3)), np.ones((2, 3))) == 0.0
    assert metrics.relative_l2(np.zeros((2, 3)), np.ones((2, 3))) == 1.0
    assert metrics.relative_l2([[2.0, 0, 0]], [[1.0, 0, 0]]) == 1.0


def test_fit_residual_of_a_lifted_plane():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    target = Mesh(V, F)
    assert metrics.fit_residual(Mesh(V + [0, 0, 0.3], F), target, w_eye=0.5) == pytest.approx(0.6)


def test_flipped_and_degenerate_triangles():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    ref = Mesh(V, F)
    folded = V.copy()
    folded[3] = [-0.5, -0.5, 0.0]  # pulls vertex 3 across: face 1 turns over
    assert metrics.flipped_triangles(Mesh(folded, F), ref) == 1
    assert metrics.flipped_triangles(ref, ref) == 0
    squashed = V.copy()
    squashed[2] = [0.5, 0.0, 0.0]  # face 0 collapses onto a line
    assert metrics.degenerate_triangles(squashed, F) == 1 and metrics.degenerate_triangles(V, F) == 0


def test_functional_checks_on_the_ict_generic(ict_generic):
    from facexfer.bench import generic_reference

    ref = generic_reference(ict_generic)
    # the figures quoted for the ICT generic: eyelid gap ratio 0.228 in eyeBlink, jaw opening 1.41 w_eye
    assert ref["eyelid_ratio_L"] == pytest.approx(0.228, abs=5e-4)
    assert ref["eyelid_ratio_R"] == pytest.approx(0.228, abs=5e-4)
    assert ref["jaw_opening"] == pytest.approx(1.41, abs=5e-3)
    # on the neutral itself every ratio is 1 and the opening 0
    same = metrics.functional_checks(ict_generic.neutral.V, lambda n: ict_generic.neutral.V, ict_generic.neutral.F,
                                     lambda v: (int(np.argmax((ict_generic.neutral.F == v).any(1))),
                                                (ict_generic.neutral.F[np.argmax((ict_generic.neutral.F == v).any(1))] == v).astype(float)),
                                     ict_generic.w_eye)
    assert same["eyelid_ratio_L"] == pytest.approx(1.0) and same["jaw_opening"] == pytest.approx(0.0)


def test_signed_gap_combined_expressions_and_the_meeting_rule_hand_computed():
    # two triangles, one an upper lid point (vertex 0) and one a lower (vertex 3), 1 apart along y
    V = np.array([[0.0, 1, 0], [1, 1, 0], [0, 1, 1], [0.0, 0, 0], [1, 0, 0], [0, 0, 1]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    at = {10: (0, np.array([1.0, 0, 0])), 20: (1, np.array([1.0, 0, 0]))}  # "ICT vertex" -> vertex 0 / vertex 3
    down = V.copy()
    down[:3] -= [0, 0.9, 0]                  # the upper lid 0.9 down: 0.1 above the lower lid
    through = V.copy()
    through[:3] += [0.3, -1.2, 0]            # 0.2 below it and 0.3 to the side
    shift = V.copy()
    shift[3:] += [0.0, 0, 0.5]               # a second shape that moves the lower point only, 0.5 along z
    shapes = {"down": down, "through": through, "shift": shift}
    checks = {"gap": ("down", 10, 20, "distance"), "signed": ("down", 10, 20, "signed"),
              "gap_through": ("through", 10, 20, "distance"), "signed_through": ("through", 10, 20, "signed"),
              "combined": ("down+shift", 10, 20, "distance")}
    got = metrics.functional_checks(V, shapes.__getitem__, F, at.get, 2.0, checks)
    assert got["gap"] == pytest.approx(0.05) and got["signed"] == pytest.approx(0.05)  # w_eye 2
    assert got["gap_through"] == pytest.approx(np.hypot(0.3, 0.2) / 2) and got["signed_through"] == pytest.approx(-0.1)
    assert got["combined"] == pytest.approx(np.hypot(0.1, 0.5) / 2)  # the two displacements added
    reference = {"lid_gap_L": 0.04, "lid_gap_R": 0.04, "lip_gap_jawOpen_mouthClose": 0.3}
    assert metrics.meets({"lid_gap_L": 0.05, "lid_signed_gap_L": 0.05}, reference) == {"eyes_close_L": True}
    assert metrics.meets({"lid_gap_L": 0.07, "lid_signed_gap_L": 0.05}, reference) == {"eyes_close_L": False}
    assert metrics.meets({"lid_gap_R": 0.05, "lid_signed_gap_R": -0.02}, reference) == {"eyes_close_R": False}
    assert metrics.meets({"lip_gap_jawOpen_mouthClose": 0.31}, reference) == {"lips_meet": True}
    assert metrics.meets({"lip_gap_jawOpen_mouthClose": 0.33}, reference) == {"lips_meet": False}
    assert metrics.meets({}, reference) == {}


def test_smoothness_energies_hand_computed():
    # a flat unit square in 8 x 8 cells: the cotangent stretch energy of d = (x, 0, 0) is the Dirichlet
    # energy, |grad x|^2 times the area = 1; a translation costs nothing, in either energy
    n = 9
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    q = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    F = np.r_[np.c_[q, q + 1, q + n], np.c_[q + 1, q + n + 1, q + n]]
    stretch, bend = metrics.smoothness_energies(V, F, np.c_[V[:, 0], np.zeros((n * n, 2))])
    assert stretch == pytest.approx(1.0)
    assert metrics.smoothness_energies(V, F, np.tile([0.3, -2.0, 5.0], (n * n, 1))) == pytest.approx((0.0, 0.0), abs=1e-9)
    # a bump in the middle bends; summed over a subset, only its vertices count; twice the bump, four times both
    d = np.zeros((n * n, 3))
    d[40, 2] = 0.1
    s1, b1 = metrics.smoothness_energies(V, F, d)
    s2, b2 = metrics.smoothness_energies(V, F, 2 * d)
    assert b1 > 0 and s1 > 0 and (s2, b2) == pytest.approx((4 * s1, 4 * b1))
    assert metrics.smoothness_energies(V, F, d, vertices=[0, 1])[1] == 0.0
