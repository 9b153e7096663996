"""What a result looks like to an animator, measured on the head's own result: a report and a score.

No ground truth is needed. Each check is a yes or no (or not measurable, None), and the score is the share
of the measurable checks that pass:

- ``landmarks``: the pipeline did not flag the head (``Landmarks.low_confidence``: the pre-alignment, the eye
  corners' spacing, the fit's uneven stretch, reported as ``values["uneven_stretch"]``);
- ``fit``: the fitted generic lies on the head: its mean distance to the head's surface at most
  :data:`FIT_RESIDUAL` w_eye (over the ICT narrow face where the generic is the ICT model);
- ``covered``: at least :data:`COVERED` of the head's vertices lie on the fitted generic;
- ``unfolded``: no triangle of the fit is folded over (against the generic in the fit's pose);
- ``eyes_close_L``, ``eyes_close_R``: in ``eyeBlink_L``/``eyeBlink_R`` the lids meet: the gap between the
  lid-centre points (ICT vertices 4161/3768 left, 1961/1554 right) at most the generic's own closed gap
  + :data:`LID_SLACK` w_eye, and the upper lid not through the lower (the signed gap along the neutral's
  lid-to-lid direction at least -:data:`LID_THROUGH` w_eye). The points are where the fit puts those
  vertices, which can lie a few hundredths of w_eye along the lid from the head's own; so the gap is each
  point's distance to the other lid near the other point (its closed skin vertices within
  :data:`LID_REACH` w_eye of it at rest), where that is less than the distance between the points;
- ``jaw_opens``: in ``jawOpen`` the lips part by the generic's opening to within :data:`JAW_TOLERANCE`;
- ``lips_meet``: in ``mouthClose`` with ``jawOpen`` the lips are as close as the generic's + LID_SLACK.

The lid and lip checks need the ICT model's vertices (a generic cut from it, ``metadata["source"]``), the
expressions named, and the head to have skin there (a point of the fitted generic within
:data:`ON_SURFACE` w_eye of the head): otherwise they are not measured. A head closed where the generic
opens (``missing_openings``, a scan's closed lids) is measured as it is: its lids meet in the neutral.
"""

from __future__ import annotations

import os

import numpy as np

from .metrics import FUNCTIONAL_CHECKS, NARROW_FACE_VERTICES, meets
from .metrics import MEET_SLACK as LID_SLACK, THROUGH as LID_THROUGH

__all__ = ["assess", "FIT_RESIDUAL", "COVERED", "LID_SLACK", "LID_THROUGH", "LID_REACH", "JAW_TOLERANCE",
           "ON_SURFACE"]

FIT_RESIDUAL = 0.05
COVERED = 0.5
JAW_TOLERANCE = 0.15
ON_SURFACE = 0.05
#: How far along a lid (w_eye, at rest) the eye check looks for the other lid's point. Chosen on 48 development
#: individuals (the benchmark's kinds, seeds + 5000) against the truth's rule at the true lid centres: with
#: 0.03 the check says "fail" of 17 eyes that close (35 measured point to point) and "pass" of 9 that do not
#: (9 point to point); with 0.05, 4 and 11. Its figures on the benchmark are in docs/benchmarks.md.
LID_REACH = 0.03
# the ICT vertices the benchmark's functional checks measure at: each eye's lid centres, the lips
_LIDS = {side: FUNCTIONAL_CHECKS[f"eyelid_ratio_{side}"][1:3] for side in ("L", "R")}
_LIPS = FUNCTIONAL_CHECKS["jaw_opening"][1:3]


def _ict_index(generic) -> dict | None:
    """ICT vertex -> this generic's vertex, for a generic cut from the ICT model; else None."""
    if "ICT" not in str(generic.metadata.get("source", "")):
        return None
    return generic.source_rows()


def assess(result) -> dict:
    """The checks of this module's doc on a :class:`~facexfer.TransferResult`.

    Returns
    -------
    dict
        ``checks`` {name: True, False or None}, ``values`` {name: the measured number, in w_eye or a
        share}, ``score`` (passed over measured, 0-1), ``failed`` (the names of the checks that failed).
    """
    from . import metrics
    from .geometry import closest_points, interpolate
    from .pipeline import TransferResult

    if not isinstance(result, TransferResult):
        raise TypeError(f"assess: result must be a facexfer.TransferResult (what facexfer.transfer returns); got "
                        f"{type(result).__name__}" + (" (a saved result folder: its report.json has these checks, "
                                                      "facexfer report)" if isinstance(result, (str, os.PathLike)) else ""))
    g, fit, target = result.generic, result.fit, result.target
    w = fit.w_eye
    index = _ict_index(g) if g is not None else None
    checks, values = {}, {}
    checks["landmarks"] = not result.landmarks.low_confidence
    if result.uneven_stretch is not None:  # measured by the pipeline on the skin it fitted
        values["uneven_stretch"] = result.uneven_stretch
    narrow = np.arange(fit.mesh.n_vertices) if index is None else \
        np.array([i for v, i in index.items() if v < NARROW_FACE_VERTICES])
    points = [v for pair in (*_LIDS.values(), _LIPS) for v in pair]
    probes = [index[v] for v in points if index is not None and v in index]
    # one closest-point query (one AABB tree of the head) for the fit's residual and the lid and lip points
    hit = closest_points(fit.mesh.V[np.r_[narrow, probes].astype(np.int64)], target)
    values["fit_residual"] = float(hit.distance[:len(narrow)].mean() / w)
    checks["fit"] = values["fit_residual"] <= FIT_RESIDUAL
    found = {v: k for k, v in enumerate(p for p in points if index is not None and p in index)}
    values["covered"] = float(np.mean(result.correspondence.covered))
    checks["covered"] = values["covered"] >= COVERED
    if g is not None:
        posed = g.neutral.with_vertices(fit.alignment.apply(g.neutral.V))
        values["flipped"] = metrics.flipped_triangles(fit.mesh, posed)
        checks["unfolded"] = values["flipped"] == 0
    if index is not None:
        tail = len(narrow)
        on = {v: (hit.faces[tail + k], hit.bary[tail + k], hit.distance[tail + k]) for v, k in found.items()}
        _functional(result, index, on, checks, values, interpolate)
    else:  # no ICT vertices to find the lids and lips by: not measured (None), but in every report
        checks.update({k: None for k in ("eyes_close_L", "eyes_close_R", "jaw_opens", "lips_meet")})
    measured = {k: v for k, v in checks.items() if v is not None}
    failed = [k for k, v in measured.items() if not v]
    return {"checks": checks, "values": values, "failed": failed,
            "score": (len(measured) - len(failed)) / len(measured) if measured else 0.0}


def _functional(result, index, on, checks, values, interpolate) -> None:
    g, target, w = result.generic, result.target, result.fit.w_eye
    wg = g.w_eye

    def on_head(*ict):
        """(faces, bary) on the head of the fitted generic's points at these ICT vertices (``on``: the
        closest points to them), or None where one is missing or off the head."""
        if any(v not in on or on[v][2] > ON_SURFACE * w for v in ict):
            return None
        return np.array([on[v][0] for v in ict]), np.array([on[v][1] for v in ict])

    def at(X, where):
        return interpolate(X, target.F, *where)

    def generic_gap(name, a, b):
        X = g.expressions[name]
        return float(np.linalg.norm(X[index[a]] - X[index[b]])) / wg

    exprs = result.expressions
    skin = np.ones(target.n_vertices, dtype=bool)
    for part in result.parts:
        skin[part.vertices] = False
    for side, (up, low) in _LIDS.items():
        name = f"eyeBlink_{side}"
        where = on_head(up, low)
        if where is None or name not in exprs or name not in g.expressions:
            checks[f"eyes_close_{side}"] = None
            continue
        rest = at(target.V, where)
        closed = at(exprs[name], where)
        direction = (rest[0] - rest[1]) / max(np.linalg.norm(rest[0] - rest[1]), 1e-300)
        gap = float(np.linalg.norm(closed[0] - closed[1])) / w
        for k in (0, 1):  # to the other lid near the other point (its skin, not an eyeball beside it)
            near = np.flatnonzero(np.linalg.norm(target.V - rest[1 - k], axis=1) <= LID_REACH * w)
            near = near[skin[near]]
            if len(near):
                gap = min(gap, float(np.linalg.norm(exprs[name][near] - closed[k], axis=1).min()) / w)
        signed = float(np.dot(closed[0] - closed[1], direction)) / w
        values[f"lid_gap_{side}"], values[f"lid_signed_gap_{side}"] = gap, signed
        verdict = meets({f"lid_gap_{side}": gap, f"lid_signed_gap_{side}": signed},
                        {f"lid_gap_{side}": generic_gap(name, up, low)})
        checks[f"eyes_close_{side}"] = verdict[f"eyes_close_{side}"]
    where = on_head(*_LIPS)
    if where is None or "jawOpen" not in exprs or "jawOpen" not in g.expressions:
        checks["jaw_opens"] = checks["lips_meet"] = None
        return
    rest = at(target.V, where)
    opened = at(exprs["jawOpen"], where)
    opening = (np.linalg.norm(opened[0] - opened[1]) - np.linalg.norm(rest[0] - rest[1])) / w
    a, b = index[_LIPS[0]], index[_LIPS[1]]
    g_open = (np.linalg.norm(g.expressions["jawOpen"][a] - g.expressions["jawOpen"][b])
              - np.linalg.norm(g.neutral.V[a] - g.neutral.V[b])) / wg
    values["jaw_opening"] = float(opening)
    checks["jaw_opens"] = bool(abs(opening - g_open) <= JAW_TOLERANCE * abs(g_open))
    if "mouthClose" in exprs and "mouthClose" in g.expressions:
        both = exprs["jawOpen"] + exprs["mouthClose"] - target.V
        closed = at(both, where)
        gb = g.expressions["jawOpen"] + g.expressions["mouthClose"] - g.neutral.V
        values["lip_gap_mouthClose"] = float(np.linalg.norm(closed[0] - closed[1])) / w
        checks["lips_meet"] = meets({"lip_gap_jawOpen_mouthClose": values["lip_gap_mouthClose"]},
                                    {"lip_gap_jawOpen_mouthClose": np.linalg.norm(gb[a] - gb[b]) / wg})["lips_meet"]
    else:
        checks["lips_meet"] = None
