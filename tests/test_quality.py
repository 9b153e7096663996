"""The animator's checks on a head's own result: the generic transferred onto itself passes them all (its lids
meet, its jaw opens, its lips meet, as the generic's do); the same result with its expressions halved fails
exactly the lid and jaw checks, a half mouthClose the lips; a generic not cut from the ICT model is not measured there."""

from dataclasses import replace

import numpy as np
import pytest

import facexfer
from facexfer.quality import assess

NAMES = ["eyeBlink_L", "eyeBlink_R", "jawOpen", "mouthClose"]


@pytest.fixture(scope="module")
def onto_itself(ict_generic):
    g = ict_generic
    return facexfer.transfer(g, g.neutral, expressions=NAMES, landmarks=g.landmark_positions())


def test_the_generic_onto_itself_passes_every_check(onto_itself):
    q = assess(onto_itself)
    assert q["checks"] == {"landmarks": True, "fit": True, "covered": True, "unfolded": True, "eyes_close_L": True,
                           "eyes_close_R": True, "jaw_opens": True, "lips_meet": True}
    assert q["score"] == 1.0 and q["failed"] == []
    assert q["values"]["fit_residual"] < 1e-3 and q["values"]["covered"] > 0.99
    assert abs(q["values"]["jaw_opening"] - 1.41) < 0.15 * 1.41  # the generic's own opening, in w_eye


def test_half_strength_expressions_fail_the_lid_jaw_and_lip_checks(onto_itself):
    r = onto_itself
    V = r.target.V
    half = replace(r, expressions={n: V + 0.5 * (X - V) for n, X in r.expressions.items()})
    q = assess(half)
    # jawOpen + mouthClose at half strength still meet: half of a sum that closes (the checks are linear)
    assert sorted(q["failed"]) == ["eyes_close_L", "eyes_close_R", "jaw_opens"]
    assert q["score"] == pytest.approx(5 / 8)
    # the lids stop halfway: the gap is about half the neutral opening, well above the generic's closed gap
    assert q["values"]["lid_gap_L"] > assess(r)["values"]["lid_gap_L"] + 0.05


def test_a_mouth_close_that_stops_short_fails_the_lips(onto_itself):
    r = onto_itself
    V = r.target.V
    short = replace(r, expressions={n: V + 0.5 * (X - V) if n == "mouthClose" else X for n, X in r.expressions.items()})
    assert assess(short)["failed"] == ["lips_meet"]


def test_lids_through_each_other_fail(onto_itself):
    r = onto_itself
    V = r.target.V
    over = replace(r, expressions={n: V + 1.6 * (X - V) if n.startswith("eyeBlink") else X
                                   for n, X in r.expressions.items()})
    q = assess(over)
    assert q["checks"]["eyes_close_L"] is False and q["values"]["lid_signed_gap_L"] < -0.01


def test_a_generic_not_cut_from_the_ict_model_is_not_measured_there(onto_itself):
    r = onto_itself
    g = replace(r.generic, metadata={"source": "my own"})
    q = assess(replace(r, generic=g))
    assert all(q["checks"][k] is None for k in ("eyes_close_L", "eyes_close_R", "jaw_opens", "lips_meet"))
    assert q["score"] == 1.0  # over the four checks that need no ICT vertices


def test_the_lid_gap_is_to_the_other_lid_near_its_centre_on_the_skin(onto_itself, monkeypatch):
    import facexfer.quality as quality

    r = onto_itself
    g, idx = r.generic, r.generic.source_rows()
    V, X, w = r.target.V, r.expressions["eyeBlink_L"], r.fit.w_eye
    up, low = idx[4161], idx[3768]  # onto itself, the fit's lid-centre points are the head's own vertices
    by_hand = np.linalg.norm(X[up] - X[low]) / w
    for a, b in ((up, low), (low, up)):  # each closed point to the other lid's closed vertices near it at rest
        near = np.linalg.norm(V - V[b], axis=1) <= quality.LID_REACH * w
        by_hand = min(by_hand, np.linalg.norm(X[near] - X[a], axis=1).min() / w)
    assert assess(r)["values"]["lid_gap_L"] == pytest.approx(by_hand, rel=1e-9)
    assert by_hand < np.linalg.norm(X[up] - X[low]) / w - 0.005  # the lids' nearest points, not the two vertices'
    # both lids' vertices there marked as a separate part (an eyeball scanned over them, say): not looked at
    both = np.flatnonzero(np.minimum(np.linalg.norm(V - V[up], axis=1), np.linalg.norm(V - V[low], axis=1))
                          <= 0.1 * g.w_eye)
    apart = replace(r, parts=[facexfer.parts.Part(vertices=both, closed=True, motion="still", area_share=0.01)])
    assert assess(apart)["values"]["lid_gap_L"] == pytest.approx(np.linalg.norm(X[up] - X[low]) / w, rel=1e-9)
    monkeypatch.setattr(quality, "LID_REACH", 0.0)  # and without the reach, the two points' own distance
    assert assess(r)["values"]["lid_gap_L"] == pytest.approx(np.linalg.norm(X[up] - X[low]) / w, rel=1e-9)


def test_a_real_scan_written_at_six_decimals_is_fitted_without_folds(ict_generic, scans_dir, tmp_path):
    """The unfolded check read 9 folds under the nostrils for NIOSH large written as OBJ at 6 decimals (each vertex
    at most 5e-7 mm off) and none for the same head as STL: the refinement's fold repair had stopped after 6
    rounds with folds left."""
    import facexfer

    head = facexfer.read_mesh(scans_dir / "niosh" / "NIOSH_large_20k.stl")
    path = tmp_path / "scan.obj"
    path.write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in head.V) +
                    "".join(f"f {a} {b} {c}\n" for a, b, c in head.F + 1))
    r = facexfer.transfer(ict_generic, path, expressions=["jawOpen"])
    q = assess(r)
    assert q["values"]["flipped"] == 0 and q["checks"]["unfolded"]
