"""The benchmark: how good and how fast facexfer is, on individuals with known answers.

``facexfer bench`` (or ``python -m facexfer.bench``) runs a fixed, seeded suite
of individuals (:func:`suite`) through every stage that exists and through the
baselines, and prints one table per stage: accuracy (in the individual's eye
widths), seconds (median of repeats), peak memory and target size. Stages that
are not built yet are reported as absent, never as zero.

``--json FILE`` keeps every figure; ``--doc docs/benchmarks.md`` writes the
benchmark page (and its scaling plot) from those figures, and
``python -m facexfer.bench report FILE.json --doc docs/benchmarks.md`` rewrites
the page from a saved run without running again.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import tempfile
import time
import tracemalloc
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import baselines, metrics, quality, synth
from .errors import FacexferError
from .geometry import fit_similarity
from .deform import MAX_UNEVEN_STRETCH, Schedule, fit
from .pipeline import precompute, transfer
from .transfer import DeformationTransfer, generic_anchors, generic_contacts

ABSENT = "absent"
NARROW_FACE = np.arange(metrics.NARROW_FACE_VERTICES)  # ICT narrow face area: the part that carries the expressions
WITHIN = 0.08                  # the paper's landmark bar: 8% of w_eye
PAPER = {"seconds": "120-180 s per individual (2.2 GHz Core 2 Duo, ~3.8k vertices)",
         "landmarks": "most landmark errors below 8% of w_eye"}


# -- the suite ---------------------------------------------------------------

def suite() -> list[synth.Spec]:
    """The full benchmark suite: 48 individuals, every variation, each tagged with its row.

    Every target is re-triangulated (about 20k vertices) unless its row is about topology: a target
    that kept the generic's own tessellation would hand vertex-matching methods the answer.
    """
    S = lambda name, **kw: synth.Spec(name, **{"remesh": "retriangulate", "vertices": 20000, **kw})
    out = []
    for i in range(4):
        out.append(S(f"mild-{i}", seed=100 + i, sigma=0.7, row="identity sigma 0.7"))
    for i in range(4):
        out.append(S(f"moderate-{i}", seed=200 + i, sigma=1.3, row="identity sigma 1.3"))
    for i in range(3):
        out.append(S(f"strong-{i}", seed=300 + i, sigma=2.0, row="identity sigma 2 (strong)"))
    # beyond what the identity modes make at ordinary weights (issue #22): stronger identities, also at the
    # generic's own tessellation and unposed, and faces out of the identity space
    for i in range(2):
        out.append(S(f"strong-own-{i}", seed=310 + i, sigma=2.0, remesh="none",
                     row="identity sigma 2, own tessellation"))
    for i in range(3):
        out.append(S(f"stronger-{i}", seed=320 + i, sigma=2.5, row="identity sigma 2.5"))
    for i in range(2):
        out.append(S(f"stronger-own-{i}", seed=330 + i, sigma=2.5, remesh="none",
                     row="identity sigma 2.5, own tessellation"))
    for i, amplitude in enumerate((0.1, 0.2, 0.3)):
        out.append(S(f"warped-{i}", seed=340 + i, warp=amplitude, row="warped (up to 0.3 w_eye)"))
    for i, factor in enumerate((0.1, 0.2)):
        out.append(S(f"caricature-{i}", seed=350 + i, caricature=factor, row="caricature"))
    for i, (name, a) in enumerate([("narrow", (0.88, 1.0, 1.0)), ("long", (1.0, 1.12, 1.0)),
                                   ("child", (0.9, 0.85, 0.9))]):
        out.append(S(f"aniso-{name}", seed=400 + i, sigma=1.0, anisotropy=a, row="anisotropic"))
    for i in range(2):
        out.append(S(f"face-{i}", seed=500 + i, region="face", row="face-only crop"))
    for i in range(2):
        out.append(S(f"decimated-{i}", seed=600 + i, remesh="decimate", vertices=2000, row="decimated ~2k"))
    out.append(S("same-topology", seed=650, remesh="none", row="generic's own tessellation"))
    out.append(S("subdivided-45k", seed=700, remesh="subdivide", subdivisions=1, row="subdivided ~45k"))
    out.append(S("subdivided-180k", seed=701, remesh="subdivide", subdivisions=2, row="subdivided ~180k"))
    for i in range(3):
        out.append(S(f"rotated-{i}", seed=900 + i, rotation_deg=45.0, translation=(3.0, -2.0, 5.0),
                     row="rotated 45 deg"))
    for i in range(2):
        out.append(S(f"mm-{i}", seed=1000 + i, unit="mm", rotation_deg=20.0, translation=(40.0, 1500.0, -80.0),
                     row="millimetres"))
    for i in range(2):
        out.append(S(f"m-{i}", seed=1100 + i, unit="m", rotation_deg=20.0, translation=(0.3, 1.6, 0.1), row="metres"))
    for i in range(2):
        out.append(S(f"noisy-{i}", seed=1200 + i, noise=0.01, row="noisy"))
    for i in range(2):  # above mesh.NOISY, where the normals are averaged
        out.append(S(f"noisier-{i}", seed=1210 + i, noise=0.02, row="noisy, twice the noise"))
    for i in range(2):
        out.append(S(f"holed-{i}", seed=1300 + i, holes=3, row="holes"))
    for i in range(2):
        out.append(S(f"ragged-{i}", seed=1400 + i, region="face", ragged=True, row="ragged face crop"))
    return out


def quick_suite() -> list[synth.Spec]:
    """Five individuals that between them touch every kind of variation (the CI smoke test)."""
    by_name = {s.name: s for s in suite()}
    return [by_name["mild-0"], by_name["strong-0"], by_name["decimated-0"].with_(unit="mm", rotation_deg=30.0),
            by_name["holed-0"].with_(noise=0.01, region="face"), by_name["rotated-0"].with_(unit="m")]


def scaling_suite() -> list[synth.Spec]:
    """One individual at five sizes, about 3k to 180k vertices."""
    base = synth.Spec("scale", seed=42, sigma=1.0, row="scaling")
    return [base.with_(name="scale-3k", remesh="decimate", vertices=3000),
            base.with_(name="scale-11k"),
            base.with_(name="scale-20k", remesh="retriangulate", vertices=20000),
            base.with_(name="scale-45k", remesh="subdivide", subdivisions=1),
            base.with_(name="scale-180k", remesh="subdivide", subdivisions=2)]


#: Individuals the (slow) peers run on; ours runs on them too, so the comparison is like for like.
PEER_SUBSET = ("mild-0", "moderate-0", "strong-0", "decimated-0", "face-0", "holed-0")


# -- measuring ---------------------------------------------------------------

def measure(fn, repeats: int = 1, memory: bool = True):
    """Run ``fn`` ``repeats`` times: (last result, median seconds, peak traced MB or None)."""
    seconds = []
    result = None
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        result = fn()
        seconds.append(time.perf_counter() - start)
    peak = None
    if memory:
        tracemalloc.start()
        try:
            fn()
            peak = tracemalloc.get_traced_memory()[1] / 1e6
        finally:
            tracemalloc.stop()
    return result, statistics.median(seconds), peak


def _locator(ind: synth.Individual, generic):
    """ICT vertex -> (face, barycentric) of its true position on the target, None if not covered."""
    index = generic.source_rows()

    def locate(ict_vertex):
        i = index.get(ict_vertex)
        if i is None or not ind.covered[i]:
            return None
        return int(ind.generic_faces[i]), ind.generic_bary[i]
    return locate


def _generic_locator(generic):
    from .generic import landmark_at_vertex

    index = generic.source_rows()
    return lambda v: landmark_at_vertex(generic.neutral, index[v]) if v in index else None


def generic_reference(generic) -> dict:
    """Functional figures of the generic's own expressions: what a transfer should reproduce."""
    return metrics.functional_checks(generic.neutral.V, lambda n: generic.expressions[n], generic.neutral.F,
                                     _generic_locator(generic), generic.w_eye)


def run_individual(spec: synth.Spec, source: synth.Source, peers=(), repeats: int = 1) -> dict:
    """Every figure for one individual."""
    generic = source.generic
    ind, synth_s, _ = measure(lambda: synth.make_individual(spec, source), memory=False)
    rec = {"name": spec.name, "row": spec.row, "spec": asdict(spec), "n_vertices": ind.target.n_vertices,
           "n_faces": ind.target.n_faces, "w_eye": ind.w_eye, "covered": int(ind.covered.sum()),
           "seconds": {"synth": synth_s}, "memory_mb": {}}

    # landmarks: the ideal-similarity start; the detector when it exists
    ideal = baselines.ideal_similarity_landmarks(generic, ind.target, ind.landmarks)
    err = metrics.landmark_errors(ideal, ind.landmarks, ind.w_eye)
    rec["landmarks"] = {"ideal_similarity": {**metrics.summary(err, WITHIN), "per_landmark": err.tolist()},
                        "first_pass": ABSENT, "refined": ABSENT}

    # fit: where the landmark similarity alone puts the generic; the peers; ours when it exists
    sim = fit_similarity(generic.landmark_positions(), ind.landmarks)
    start = metrics.correspondence_errors(sim.apply(generic.neutral.V), ind.generic_positions, ind.covered,
                                          ind.w_eye, NARROW_FACE)
    rec["fit"] = {"similarity_only": metrics.summary(start), "ours_true_landmarks": ABSENT,
                  "ours_detected_landmarks": ABSENT, "peers": {}}
    for peer in peers:
        if not baselines.peer_available(peer):
            rec["fit"]["peers"][peer] = "not installed"
            continue
        V, secs, _ = measure(lambda: baselines.peer_fit(peer, generic.neutral.V, generic.neutral.F,
                                                        generic.landmark_faces, generic.landmark_bary,
                                                        ind.target, ind.landmarks, ind.w_eye), memory=False)
        e = metrics.correspondence_errors(V, ind.generic_positions, ind.covered, ind.w_eye, NARROW_FACE)
        rec["fit"]["peers"][peer] = {**metrics.summary(e), "seconds": secs}

    # transfer: naive copying from the true-landmark alignment; the ICT composition's own checks
    names = generic.expression_names
    naive, secs, mem = measure(lambda: baselines.naive_transfer(generic, ind.target, ind.landmarks), repeats)
    rec["seconds"]["naive_transfer"] = secs
    rec["memory_mb"]["naive_transfer"] = mem
    truth = {n: ind.expression_displacement(n) for n in names}
    locate = _locator(ind, generic)
    F = ind.target.F
    rec["transfer"] = {
        "naive": {"rel_l2": {n: metrics.relative_l2(naive[n], truth[n]) for n in names},
                  "functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + naive[n], F,
                                                          locate, ind.w_eye)},
        "ict_composition": {"functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + truth[n],
                                                                    F, locate, ind.w_eye)},
        "oracle": ABSENT, "pipeline": ABSENT,
    }
    rec["transfer"]["naive"]["mean_rel_l2"] = float(np.mean(list(rec["transfer"]["naive"]["rel_l2"].values())))

    # the oracle: deformation transfer onto the true individual, carried to the target by the true correspondence
    def oracle(contacts=None):
        true_fitted = ind.pose.apply(ind.individual)
        dt = DeformationTransfer(generic.neutral.V, generic.neutral.F, true_fitted, anchors=generic_anchors(generic),
                                 w_eye=generic.w_eye)
        moved = dt.transfer([generic.expressions[n] for n in names], contacts)
        return {n: ind.to_target(X - true_fitted) for n, X in zip(names, moved)}
    orc, secs, mem = measure(oracle, repeats)
    rec["seconds"]["oracle_transfer"] = secs
    rec["memory_mb"]["oracle_transfer"] = mem
    rec["transfer"]["oracle"] = {
        "rel_l2": {n: metrics.relative_l2(orc[n], truth[n]) for n in names},
        "functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + orc[n], F, locate, ind.w_eye)}
    rec["transfer"]["oracle"]["mean_rel_l2"] = float(np.mean(list(rec["transfer"]["oracle"]["rel_l2"].values())))

    # ours: the fit from the true landmarks (the fit's own quality) ...
    fitted, secs, mem = measure(lambda: fit(generic, ind.target, ind.landmarks), repeats, memory=False)
    rec["seconds"]["fit_true_landmarks"] = secs
    rec["fit"]["ours_true_landmarks"] = _fit_figures(fitted, ind, generic, secs)
    rec["fit"]["path"] = fit_path_figures(generic, ind, fitted)
    # ... and the whole pipeline, as users get it
    stage_seconds = []

    def pipeline():
        r = transfer(generic, ind.target)
        stage_seconds.append(r.timings)
        return r
    result, secs, _ = measure(pipeline, repeats, memory=False)
    rec["seconds"]["pipeline"] = secs
    for stage in result.timings:  # each stage's median over the repeats, as the whole pipeline's
        rec["seconds"][stage] = statistics.median(t[stage] for t in stage_seconds)
    for key, lm in (("first_pass", result.landmarks_first_pass), ("refined", result.landmarks)):
        e = metrics.landmark_errors(lm.positions, ind.landmarks, ind.w_eye)
        rec["landmarks"][key] = {**metrics.summary(e, WITHIN), "per_landmark": e.tolist(),
                                 "low_confidence": lm.low_confidence, "residual": lm.residual}
    rec["fit"]["ours_detected_landmarks"] = _fit_figures(result.fit, ind, generic, None)
    rec["confidence"] = {"low_confidence": bool(result.landmarks.low_confidence), "reason": result.landmarks.reason,
                         "uneven_stretch": result.uneven_stretch}
    own = quality.assess(result)  # the result's own checks, without the ground truth (what a batch reports)
    rec["quality"] = {"checks": own["checks"], "values": own["values"]}
    pipe = {n: result.expressions[n] - ind.target.V for n in names}
    rec["transfer"]["pipeline"] = {
        "rel_l2": {n: metrics.relative_l2(pipe[n], truth[n]) for n in names},
        "functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + pipe[n], F, locate, ind.w_eye),
        "flipped_or_degenerate": int(sum(metrics.degenerate_triangles(result.expressions[n], F) for n in names))}
    rec["transfer"]["pipeline"]["mean_rel_l2"] = float(np.mean(list(rec["transfer"]["pipeline"]["rel_l2"].values())))
    # the same fitted generic's displacements carried to the target by the true correspondence instead of the
    # pipeline's own: what is left is the transfer on the fitted shape; the difference is where the fit put
    # the target's points along the surface
    carried = carried_at_truth(ind, result.generic_expressions)
    sampled = sampled_at_truth(ind, result.generic_expressions, truth, carried)
    rec["transfer"]["pipeline"]["true_correspondence"] = {
        "rel_l2": sampled, "mean_rel_l2": float(np.mean(list(sampled.values()))),
        "functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + carried[n], F, locate,
                                                ind.w_eye)}

    # the contacts (transfer(..., contacts=True), the default): the oracle with them, the pipeline without them
    # (the plain deformation transfer), and the pipeline with them given the true landmarks
    found = generic_contacts(generic)

    def pipeline_with(landmarks, contacts):
        r = transfer(generic, ind.target, landmarks=landmarks, contacts=contacts)
        return {n: r.expressions[n] - ind.target.V for n in names}
    rec["transfer"]["contacts"] = {}
    for key, run in (("oracle", lambda: oracle([found.get(n) for n in names])),
                     ("pipeline_plain", lambda: pipeline_with(None, False)),
                     ("pipeline_true_landmarks", lambda: pipeline_with(ind.landmarks, True))):
        D = run()
        errors = [metrics.relative_l2(D[n], truth[n]) for n in names]
        rec["transfer"]["contacts"][key] = {
            "mean_rel_l2": float(np.mean(errors)),
            "functional": metrics.functional_checks(ind.target.V, lambda n: ind.target.V + D[n], F, locate, ind.w_eye)}
    return rec


#: The animator's checks pass within this fraction of the generic's own figure (issue #6).
FUNCTIONAL_BAND = 0.15
#: Columns of the functional-bar table: label -> the path of a record's functional checks under "transfer".
FUNCTIONAL_SOURCES = (("naive", ("naive",)), ("oracle", ("oracle",)), ("ICT composition", ("ict_composition",)),
                      ("pipeline", ("pipeline",)),
                      ("pipeline's transfer at the true correspondence", ("pipeline", "true_correspondence")),
                      ("contacts: oracle", ("contacts", "oracle")),
                      ("pipeline without contacts", ("contacts", "pipeline_plain")),
                      ("contacts: pipeline, true landmarks", ("contacts", "pipeline_true_landmarks")))


def _within_band(found: dict, ref: dict, key: str) -> bool:
    """Whether a functional figure is within FUNCTIONAL_BAND of the generic's own."""
    return abs(found[key] / ref[key] - 1) <= FUNCTIONAL_BAND


def _functional_of(rec, path):
    """A record's functional-check figures at ``path`` under "transfer", or None where it has none."""
    node = rec.get("transfer")
    for key in path:
        node = node.get(key) if isinstance(node, dict) else None
    found = node.get("functional") if isinstance(node, dict) else None
    return found if isinstance(found, dict) else None


def _meets_count(recs, path, reference, keys) -> tuple:
    """(passed, measured) of issue #22's ``keys`` (metrics.meets) over these records' figures at ``path``."""
    passed = total = 0
    for rec in recs:
        found = _functional_of(rec, path)
        verdict = metrics.meets(found, reference) if found is not None and "lid_gap_L" in reference else {}
        for k in keys:
            if k in verdict:
                total += 1
                passed += verdict[k]
    return passed, total


EYES, LIPS = ("eyes_close_L", "eyes_close_R"), ("lips_meet",)


def _functional_bar(results) -> list:
    """Rows of the functional-bar table, per source: how many eyes and jaws pass within FUNCTIONAL_BAND, and
    how many eyes close and lips meet by issue #22's rule (:func:`facexfer.metrics.meets`)."""
    ref = results["generic"]["functional"]
    checks = (("eyelid ratio: eyes", ("eyelid_ratio_L", "eyelid_ratio_R")), ("jaw opening: individuals", ("jaw_opening",)))
    rows = []
    for label, keys in checks:
        cells = [label]
        for _, path in FUNCTIONAL_SOURCES:
            passed = total = 0
            for rec in results["individuals"]:
                found = _functional_of(rec, path)
                for k in keys:
                    if found is not None and k in found:
                        total += 1
                        passed += _within_band(found, ref, k)
            cells.append(f"{passed} of {total}" if total else ABSENT)
        rows.append(cells)
    for label, keys in (("eyes close (the lids meet): eyes", EYES), ("lips meet (jawOpen + mouthClose): individuals", LIPS)):
        counts = [_meets_count(results["individuals"], path, ref, keys) for _, path in FUNCTIONAL_SOURCES]
        if any(total for _, total in counts):
            rows.append([label] + [f"{p} of {t}" if t else ABSENT for p, t in counts])
    return rows if any(c != ABSENT for r in rows for c in r[1:]) else []


#: Issue #22's bar for a fit from detected landmarks: refined landmarks' median error and share within 8% of
#: w_eye, the narrow face's correspondence mean and p95, and the expression error over its row's median.
BAR = {"landmarks_median": 0.05, "landmarks_within": 0.80, "correspondence_mean": 0.06, "correspondence_p95": 0.15,
       "error_over_row_median": 1.5}


def misses_bar(rec, row_median: float) -> list:
    """What of :data:`BAR` this individual's pipeline result misses (empty where it meets it all), or None
    for a record without the figures."""
    lm, fitted = rec["landmarks"].get("refined"), rec["fit"].get("ours_detected_landmarks")
    pipe = rec["transfer"].get("pipeline")
    if not all(isinstance(x, dict) for x in (lm, fitted, pipe)):
        return None
    found = {"landmarks_median": lm["median"] > BAR["landmarks_median"],
             "landmarks_within": lm["within"] < BAR["landmarks_within"],
             "correspondence_mean": fitted["mean"] > BAR["correspondence_mean"],
             "correspondence_p95": fitted["p95"] > BAR["correspondence_p95"],
             "error_over_row_median": pipe["mean_rel_l2"] > BAR["error_over_row_median"] * row_median}
    return [k for k, v in found.items() if v]


def _confidence_rows(rows) -> list:
    """Per row and over all: individuals, how many miss issue #22's bar, how many are flagged low confidence,
    the misses caught, the false alarms (flagged though meeting the bar), and the misses not caught."""
    body, totals = [], [0, 0, 0, 0, 0]
    for row, recs in rows.items():
        if any("confidence" not in r for r in recs):
            return []
        median = statistics.median(r["transfer"]["pipeline"]["mean_rel_l2"] for r in recs)
        misses = [misses_bar(r, median) for r in recs]
        if any(m is None for m in misses):
            return []
        flagged = [r["confidence"]["low_confidence"] for r in recs]
        counts = [len(recs), sum(bool(m) for m in misses), sum(flagged),
                  sum(bool(m) and f for m, f in zip(misses, flagged)), sum(not m and f for m, f in zip(misses, flagged))]
        totals = [a + b for a, b in zip(totals, counts)]
        uncaught = [f"{r['name']} ({', '.join(m)})" for r, m, f in zip(recs, misses, flagged) if m and not f]
        stretch = [r["confidence"]["uneven_stretch"] for r in recs]
        body.append([row, *map(str, counts), f"{min(stretch):.3f}-{max(stretch):.3f}", "; ".join(uncaught)])
    body.append(["all rows", *map(str, totals), "", ""])
    return body


#: The result's own checks (:func:`facexfer.quality.assess`) set against the truth: label, the checks' names.
SELF_CHECKS = (("eyes close (eyes)", EYES), ("lips meet (individuals)", LIPS),
               ("jaw opens (individuals)", ("jaw_opens",)))


def _self_check_rows(results) -> list:
    """Per check of :data:`SELF_CHECKS`, over every individual: what the result's own check said against what
    the ground truth says of the pipeline's result (issue #22's rule for the lids and lips, the jaw within
    FUNCTIONAL_BAND of the generic's opening): measured by both, said and true alike (pass, fail), said to pass
    but failing (a confident wrong answer), said to fail but passing, and the names of the first kind."""
    ref = results["generic"]["functional"]
    if "lid_gap_L" not in ref or any("quality" not in r for r in results["individuals"]):
        return []
    body = []
    for label, keys in SELF_CHECKS:
        counts, wrong = [0, 0, 0, 0, 0], []
        for rec in results["individuals"]:
            found = _functional_of(rec, ("pipeline",)) or {}
            truth = metrics.meets(found, ref)
            if "jaw_opening" in found:
                truth["jaw_opens"] = _within_band(found, ref, "jaw_opening")
            for k in keys:
                said, true = rec["quality"]["checks"].get(k), truth.get(k)
                if said is None or true is None:
                    continue
                counts[0] += 1
                counts[1 if said and true else 2 if not said and not true else 3 if said else 4] += 1
                if said and not true:
                    wrong.append(rec["name"] + (f" {k[-1]}" if k.startswith("eyes") else ""))
        body.append([label, *map(str, counts), ", ".join(wrong)])
    return body


def _meeting_rows(results, rows) -> list:
    """Per row: eyes that close and lips that meet (issue #22's rule) for the ICT composition, the oracle,
    the pipeline and the pipeline without contacts, and the pipeline's expression error over the oracle's."""
    ref = results["generic"]["functional"]
    if "lid_gap_L" not in ref:
        return []
    paths = (("ict_composition",), ("oracle",), ("pipeline",), ("contacts", "pipeline_plain"))
    body = []
    for row, recs in rows.items():
        cells = [row]
        for keys in (EYES, LIPS):
            for path in paths:
                p, t = _meets_count(recs, path, ref, keys)
                cells.append(f"{p} of {t}" if t else ABSENT)
        ratio = [r["transfer"]["pipeline"]["mean_rel_l2"] / r["transfer"]["oracle"]["mean_rel_l2"] for r in recs]
        cells += [_num(_mean(ratio), "{:.2f}"), _num(max(ratio), "{:.2f}")]
        for key in ("ours_detected_landmarks", "ours_true_landmarks"):
            found = [(r.get("fit") or {}).get(key) for r in recs]
            lids = [f.get("lid_centres") if isinstance(f, dict) else None for f in found]
            cells.append(ABSENT if None in lids or not lids else
                         f"{_mean([x['upper'] for x in lids]):.3f} / {_mean([x['lower'] for x in lids]):.3f}")
        body.append(cells)
    return body


def carried_at_truth(ind: synth.Individual, displacements: dict) -> dict:
    """name -> fitted-generic displacements (n, 3) carried to the target's vertices (n_target, 3) by the
    individual's true correspondence (``Individual.to_target``) instead of the pipeline's own."""
    return {n: ind.to_target(D) for n, D in displacements.items()}


def sampled_at_truth(ind: synth.Individual, displacements: dict, truth: dict, carried: dict | None = None) -> dict:
    """name -> relative L2 error of fitted-generic displacements (n, 3) carried to the target's vertices by
    the individual's true correspondence (:func:`carried_at_truth`, or ``carried`` if already done).

    It splits the pipeline's error in two: what remains here comes from the transfer on the fitted shape;
    the rest of the pipeline's error comes from where the dense correspondence samples those displacements.
    """
    carried = carried_at_truth(ind, displacements) if carried is None else carried
    return {n: metrics.relative_l2(carried[n], truth[n]) for n in displacements}


def _flipped(fitted, generic) -> int:
    """Folded triangles of a fit, against the generic in the fit's own pose (so that a rotated target's
    normals are not counted as flips)."""
    return metrics.flipped_triangles(fitted.mesh, generic.neutral.with_vertices(fitted.alignment.apply(generic.neutral.V)))


def _fit_figures(fitted, ind, generic, seconds) -> dict:
    e = metrics.correspondence_errors(fitted.mesh.V, ind.generic_positions, ind.covered, ind.w_eye, NARROW_FACE)
    covered = NARROW_FACE[ind.covered[NARROW_FACE]]
    return {**metrics.summary(e), "residual": metrics.fit_residual(fitted.mesh, ind.target, ind.w_eye, covered),
            "flipped": _flipped(fitted, generic), "seconds": seconds,
            "lid_centres": lid_centre_errors(fitted.mesh.V, ind, generic)}


#: The ICT vertices at the lid centres that issue #22's eye rule measures: upper lids, lower lids (left, right).
LID_CENTRES = {"upper": tuple(metrics.FUNCTIONAL_CHECKS[f"lid_gap_{s}"][1] for s in "LR"),
               "lower": tuple(metrics.FUNCTIONAL_CHECKS[f"lid_gap_{s}"][2] for s in "LR")}


def lid_centre_errors(V, ind: synth.Individual, generic) -> dict | None:
    """How far a fit (generic vertex order, target frame) puts the lid-centre points from their true places
    on the target: ``{"upper": mean, "lower": mean}`` over both eyes, in w_eye; None where the generic or the
    target lacks one of them. A lid the fit places off its margin keeps that offset when it closes, so these
    bound how well the eyes can close from that fit."""
    index = generic.source_rows()
    out = {}
    for lid, ict in LID_CENTRES.items():
        rows = [index.get(v) for v in ict]
        if None in rows or not ind.covered[rows].all():
            return None
        out[lid] = float(np.mean(np.linalg.norm(np.asarray(V)[rows] - ind.generic_positions[rows], axis=1)) / ind.w_eye)
    return out


def fit_path_figures(generic, ind: synth.Individual, fitted) -> dict:
    """Why the fit from the true landmarks ends where it does: is the true correspondence what its energy
    prefers, and does the fit keep it once there?

    The stretch and bend energies (:func:`metrics.smoothness_energies`, over the narrow face, in w_eye) of
    the displacement from the true-landmark similarity that the fit's smoothness terms penalise, for the
    true correspondence and for the fit; and the correspondence error of the fit's last step started
    from the true correspondence (``Schedule.default().tail(1)``, ``initial=`` the truth).
    """
    sim = fit_similarity(generic.landmark_positions(), ind.landmarks)
    aligned, unit = sim.apply(generic.neutral.V), sim.s * generic.w_eye
    truth = ind.pose.apply(ind.individual)  # every generic vertex, also where the target has no data
    out = {}
    for key, X in (("truth", truth), ("fit", fitted.mesh.V)):
        out["stretch_" + key], out["bend_" + key] = metrics.smoothness_energies(
            generic.neutral.V, generic.neutral.F, (X - aligned) / unit, NARROW_FACE)
    restarted = fit(generic, ind.target, ind.landmarks, schedule=Schedule.default().tail(1), initial=truth)
    out["restarted_from_truth"] = metrics.summary(metrics.correspondence_errors(
        restarted.mesh.V, ind.generic_positions, ind.covered, ind.w_eye, NARROW_FACE))
    return out


#: Mesh files taken as real heads from the scans folder.
SCAN_SUFFIXES = (".stl", ".ply", ".obj", ".off")


def scan_folders() -> list[Path]:
    """Where the real heads are looked for, in order: ``$FACEXFER_SCANS_DIR``; ``shared/data/scans``
    beside the working folder or beside facexfer's own checkout (as for the ICT model)."""
    import os

    from ._files import beside_checkout

    places = [Path(os.environ["FACEXFER_SCANS_DIR"])] if os.environ.get("FACEXFER_SCANS_DIR") else []
    return places + beside_checkout("scans", __file__)


def find_scans(folder=None) -> list[Path]:
    """The mesh files under ``folder`` (default: the first of :func:`scan_folders` that exists), sorted."""
    folders = [Path(folder)] if folder is not None else [p for p in scan_folders() if p.is_dir()][:1]
    return sorted(f for d in folders for f in d.rglob("*") if f.suffix.lower() in SCAN_SUFFIXES)


#: The real heads are also cut to a face mask: the part within this many w_eye of their landmarks (about
#: 0.4 of a head's extent: it ends in front of the ears).
MASK_RADIUS = 2.5


def face_mask(head, landmarks, w_eye: float, radius: float = MASK_RADIUS):
    """The triangles of ``head`` with every corner within ``radius`` w_eye of the landmarks' centroid, as a
    mesh of its own (unreferenced vertices dropped, the rest in their order)."""
    from .mesh import Mesh

    inside = np.linalg.norm(head.V - np.mean(landmarks, axis=0), axis=1) < radius * w_eye
    F, used = synth._keep_faces(head.F, inside[head.F].all(axis=1))
    return Mesh(head.V[used], F)


def _box(lo, hi, n: int = 6):
    """A closed box from ``lo`` to ``hi``, each side an n x n grid (two triangles a square) with its own
    vertices, wound outwards."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    V, F, count = [], [], 0
    s = np.linspace(0.0, 1.0, n + 1)
    uu, vv = (a.ravel() for a in np.meshgrid(s, s, indexing="ij"))
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    quads = np.stack([i, i + n + 1, i + n + 2, i + 1], axis=1)
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for side in (0.0, 1.0):
            P = np.zeros((len(uu), 3))
            P[:, axis], P[:, u], P[:, v] = side, uu, vv
            tri = np.r_[quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]] + count
            outward = (np.cross(np.eye(3)[u], np.eye(3)[v])[axis] > 0) == (side == 1.0)
            F.append(tri if outward else tri[:, ::-1])
            V.append(lo + P * (hi - lo))
            count += len(P)
    return np.concatenate(V), np.concatenate(F)


def _sphere(centre, radius: float, subdivisions: int = 3):
    """A closed sphere: an octahedron subdivided and pushed onto it."""
    import igl

    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    V, F = igl.upsample(V, F, subdivisions)
    return np.asarray(centre) + radius * V / np.linalg.norm(V, axis=1, keepdims=True), np.asarray(F, dtype=np.int64)


def messy_variants(head, landmarks, w_eye: float, up, names, seed: int = 0) -> dict:
    """A real head with each defect issue #22 names injected alone: name -> (V, F). The head's own vertices
    stay first and in their order (what is added comes after them), so each variant's expressions can be
    compared with the clean head's at those vertices.

    ``landmarks`` (the clean head's, in ``names`` order), ``w_eye`` and ``up`` (the face's up direction)
    place the holes away from the landmarks, the fringe on the brow, the eyeballs behind the lids and the
    stand under the chin.
    """
    rng = np.random.default_rng(seed)
    V, F = head.V, head.F
    n, L = len(V), np.asarray(landmarks)
    at = lambda *ks: L[[names.index(k) for k in ks]].mean(axis=0)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    centroid = V[F].mean(axis=1)
    out = {}
    out["a face repeating a vertex"] = (V, np.r_[F, [[F[0, 0], F[0, 1], F[0, 1]]]])
    out["7 faces without area"] = (np.r_[V, (V[F[:7, 0]] + V[F[:7, 1]]) / 2],
                                   np.r_[F, np.c_[F[:7, 0], F[:7, 1], n + np.arange(7)]])
    out["300 duplicated faces"] = (V, np.r_[F, F[rng.choice(len(F), 300, replace=False)]])
    flipped = F.copy()
    some = rng.choice(len(F), 30, replace=False)
    flipped[some] = flipped[some][:, ::-1]
    out["30 faces wound the other way"] = (V, flipped)
    height = centroid @ up
    lower = F.copy()
    low = height < np.quantile(height, 0.4)
    lower[low] = lower[low][:, ::-1]
    out["the lower 40% of the faces wound the other way"] = (V, lower)
    k = rng.choice(len(F), 5, replace=False)  # a fin on each of 5 edges: a third face on the edge
    normal = np.cross(V[F[k, 1]] - V[F[k, 0]], V[F[k, 2]] - V[F[k, 0]])
    tips = V[F[k, 0]] + 0.3 * w_eye * normal / np.linalg.norm(normal, axis=1, keepdims=True)
    out["5 non-manifold edges"] = (np.r_[V, tips], np.r_[F, np.c_[F[k, 0], F[k, 1], n + np.arange(5)]])
    # a seam: every face right of the face's middle uses its own copies of the vertices on the dividing line
    side = (centroid - at("nasion")) @ np.cross(up, at("nose_tip") - at("nasion"))
    right = side > 0
    shared = np.intersect1d(F[right], F[~right])
    copy = np.full(n, -1)
    copy[shared] = n + np.arange(len(shared))
    seamed = F.copy()
    seamed[right] = np.where(copy[F[right]] >= 0, copy[F[right]], F[right])
    out[f"a UV seam ({len(shared)} vertices split)"] = (np.r_[V, V[shared]], seamed)
    out["500 unreferenced vertices"] = (np.r_[V, V[rng.choice(n, 500, replace=False)] + 0.01 * w_eye], F)
    far = np.linalg.norm(V[:, None] - L[None], axis=2).min(axis=1) > 0.5 * w_eye
    centres = V[rng.choice(np.flatnonzero(far), 60, replace=False)]
    hit = (np.linalg.norm(centroid[:, None] - centres[None], axis=2) < 0.08 * w_eye).any(axis=1)
    out[f"60 small holes ({int(hit.sum())} faces cut)"] = (V, F[~hit])
    # a hair fringe: 200 little triangles floating just in front of the brow
    brow = at("brow_outer_r", "brow_inner_r", "brow_inner_l", "brow_outer_l")
    spots = brow + rng.normal(0.0, 0.6 * w_eye, (200, 3)) * [1.0, 0.3, 0.3] + 0.2 * w_eye * up
    tri = spots[:, None] + rng.normal(0.0, 0.03 * w_eye, (200, 3, 3))
    out["a hair fringe (200 islands)"] = (np.r_[V, tri.reshape(-1, 3)], np.r_[F, n + np.arange(600).reshape(-1, 3)])
    # eyeballs: closed spheres behind each eye's lids
    front = np.cross(at("eye_outer_l") - at("eye_outer_r"), up)
    front /= np.linalg.norm(front)
    balls, faces = [V], [F]
    for s in ("r", "l"):
        centre = at(f"eye_outer_{s}", f"eye_inner_{s}") - 0.45 * w_eye * front
        BV, BF = _sphere(centre, 0.4 * w_eye)
        faces.append(BF + sum(len(b) for b in balls))
        balls.append(BV)
    out["two eyeballs (closed parts)"] = (np.concatenate(balls), np.concatenate(faces))
    # a stand: a box under the head, twice its width and depth, as tall as it (along the head's main up axis)
    lo, hi = V.min(axis=0), V.max(axis=0)
    width, a = hi - lo, int(np.argmax(np.abs(up)))
    size = 2.0 * width
    size[a] = width[a]
    base = (lo + hi) / 2 - size / 2
    base[a] = lo[a] - 1.02 * width[a] if up[a] > 0 else hi[a] + 0.02 * width[a]
    BV, BF = _box(np.zeros(3), np.ones(3))
    out["a stand under the head (a box)"] = (np.r_[V, base + BV * size], np.r_[F, BF + n])
    out["noise (1% of w_eye)"] = (V + rng.normal(0.0, 0.01 * w_eye, V.shape), F)
    return out


#: The expressions whose motion each messy variant is compared by with the clean head's, mouth and eyes apart:
#: where a scan is closed over the eyes, a vertex on the line where the lids meet takes either lid's motion.
MESSY_COMPARED = {"mouth": ("jawOpen", "mouthClose", "mouthSmile_L"), "eyes": ("eyeBlink_L", "eyeBlink_R")}


def run_messy(path: Path, generic, log=print, defects=None) -> list:
    """Issue #22's acceptance on a real head: each of :func:`messy_variants` through the whole pipeline (all
    expressions). Per variant: a result, or the message it was refused with (status "refused"), or the
    exception that escaped (status "traceback", with its type); for a result: every output finite, the
    vertices and faces as given, the landmarks against the clean head's (median, w_eye), the largest relative
    difference of :data:`MESSY_COMPARED`'s motion from the clean head's at the head's own vertices (mouth and
    eyes), what was tolerated, the low-confidence flag, and the seconds. ``defects``: only these of the
    variants (their names' beginnings), default all."""
    from .io import read_mesh
    from .mesh import Mesh

    head = read_mesh(path)
    clean = transfer(generic, head)
    w = clean.fit.w_eye
    up = clean.fit.alignment.R @ np.array([0.0, 1.0, 0.0])
    out = []
    variants = messy_variants(head, clean.landmarks.positions, w, up, list(generic.landmark_names))
    for defect, (V, F) in variants.items():
        if defects is not None and not any(defect.startswith(d) for d in defects):
            continue
        rec = {"head": f"{path.parent.name}/{path.name}", "defect": defect, "n_vertices": len(V), "n_faces": len(F)}
        start = time.perf_counter()
        try:
            given = Mesh(V, F, tolerant=True)
            r = transfer(generic, given)
        except FacexferError as e:
            rec.update(status="refused", message=str(e))
        except Exception as e:  # noqa: BLE001 - what the benchmark exists to catch: a traceback, not an answer
            rec.update(status="traceback", message=f"{type(e).__name__}: {e}")
        else:
            used = np.unique(F[(F < len(head.V)).all(axis=1)])  # the head's own vertices still in a face
            rec.update(
                status="result", low_confidence=bool(r.landmarks.low_confidence), tolerated=list(r.tolerated),
                finite=bool(all(np.isfinite(X).all() for X in r.expressions.values())),
                unchanged=bool(np.array_equal(r.target.V, V) and np.array_equal(r.target.F, F)
                               and all(X.shape == V.shape for X in r.expressions.values())),
                landmarks_vs_clean=float(np.median(np.linalg.norm(r.landmarks.positions - clean.landmarks.positions,
                                                                  axis=1)) / w),
                motion_vs_clean={part: max(metrics.relative_l2(r.expressions[n][used] - V[used],
                                                               clean.expressions[n][used] - head.V[used])
                                           for n in names) for part, names in MESSY_COMPARED.items()})
        rec["seconds"] = time.perf_counter() - start
        out.append(rec)
        log(f"  messy {rec['head']}: {defect}: {rec['status']}, {rec['seconds']:.1f} s")
    return out


def run_scan(path: Path, generic, repeats: int = 1, reference=None) -> dict:
    """The pipeline on a real head, which has no ground truth: what can still be checked is that the
    fitted model lies on the scan, has no folded triangles and covers the face, and how long it took.

    With ``reference`` (the whole head's record), the head is cut to its :func:`face_mask` first, and the
    mask's landmarks are compared with the whole head's (median distance, in w_eye).
    """
    from .io import read_mesh

    target = read_mesh(path)
    name = f"{path.parent.name}/{path.name}"
    if reference is not None:
        target = face_mask(target, reference["landmarks"], reference["w_eye"])
        name += f", face mask ({MASK_RADIUS:g} w_eye)"
    stage_seconds = []

    def pipeline():
        r = transfer(generic, target)
        stage_seconds.append(r.timings)
        return r
    result, secs, _ = measure(pipeline, repeats, memory=False)
    fitted = result.fit
    covered = result.correspondence.covered
    rec = {"name": name, "n_vertices": target.n_vertices, "w_eye": fitted.w_eye,
           "landmarks": result.landmarks.positions.tolist(),
           "seconds": {"pipeline": secs, **{k: statistics.median(t[k] for t in stage_seconds) for k in result.timings}},
           "alignment_residual": result.landmarks.residual, "low_confidence": bool(result.landmarks.low_confidence),
           # the generic's nostrils and inner lips have no counterpart on a closed scan: the model's distance
           # to the scan counts them, the scan's distance to the model (where it is covered) does not
           "residual": metrics.fit_residual(fitted.mesh, target, fitted.w_eye, NARROW_FACE),
           "scan_to_fit": float(np.mean(result.correspondence.distance[covered]) / fitted.w_eye),
           "flipped": _flipped(fitted, generic),
           "covered_share": float(np.mean(covered)),
           "missing_openings": list(result.missing_openings),
           "degenerate_expression_triangles": int(sum(metrics.degenerate_triangles(X, target.F)
                                                      for X in result.expressions.values()))}
    if reference is not None:
        rec["landmarks_vs_whole"] = float(np.median(np.linalg.norm(
            result.landmarks.positions - np.asarray(reference["landmarks"]), axis=1)) / reference["w_eye"])
    return rec


def run(specs, source: synth.Source, peers=(), peer_subset=PEER_SUBSET, scaling=(), repeats: int = 1,
        scaling_repeats: int = 3, log=print, process: bool = True, scans=()) -> dict:
    results = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                           "processor": platform.processor() or platform.machine()},
               "date": time.strftime("%Y-%m-%d"), "paper": PAPER, "within": WITHIN,
               "generic": {"n_vertices": source.generic.neutral.n_vertices, "w_eye": source.generic.w_eye,
                           "landmark_names": list(source.generic.landmark_names),
                           "functional": generic_reference(source.generic)},
               "individuals": [], "scaling": []}
    if scans:
        results["scans"] = []
    for i, spec in enumerate(specs, 1):
        use_peers = peers if spec.name in peer_subset else ()
        start = time.perf_counter()
        rec = run_individual(spec, source, use_peers, repeats)
        results["individuals"].append(rec)
        log(f"  [{i}/{len(specs)}] {spec.name}: {rec['n_vertices']} vertices, {time.perf_counter() - start:.1f} s")
    if scans:
        results["messy"] = [rec for path in scans for rec in run_messy(Path(path), source.generic, log=log)]
    for path in scans:
        whole = run_scan(Path(path), source.generic, repeats=max(repeats, 3))
        mask = run_scan(Path(path), source.generic, repeats=max(repeats, 3), reference=whole)
        for rec in (whole, mask):
            results["scans"].append(rec)
            log(f"  real head {rec['name']}: {rec['n_vertices']} vertices, {rec['flipped']} folded triangles")
    with tempfile.TemporaryDirectory() as tmp:
        generic_npz = source.generic.save(Path(tmp) / "generic.npz") if scaling else None
        for spec in scaling:
            rec = run_individual(spec, source, (), scaling_repeats)
            entry = {"name": spec.name, "n_vertices": rec["n_vertices"], "seconds": rec["seconds"],
                     "memory_mb": rec["memory_mb"]}
            if process:
                target = synth.make_individual(spec, source).target
                entry["process"] = measure_process(generic_npz, target, Path(tmp))
                entry["writing"] = measure_writing(source.generic, target, Path(tmp))
            results["scaling"].append(entry)
            log(f"  scaling {spec.name}: {rec['n_vertices']} vertices")
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return results


_CHILD = """
import json, resource, sys
from facexfer.cli import main
code = main(sys.argv[2:])
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
try:  # the high-water mark of this program's own memory (ru_maxrss also counts the parent's, copied at fork)
    with open("/proc/self/status") as status:
        peak = next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmHWM"))
except (OSError, StopIteration):
    pass
with open(sys.argv[1], "w") as out:
    json.dump({"code": code, "peak_rss_mb": peak}, out)
sys.exit(code)
"""


def measure_process(generic_npz: Path, target, folder: Path) -> dict:
    """The whole job as a user runs it, in a process of its own: wall seconds and peak memory (RSS).

    Runs ``facexfer transfer GENERIC.npz TARGET.ply -o OUT --format glb`` (all expressions, one
    glTF; PLY in and glb out keep file writing out of the figure) in a fresh interpreter, which
    reports its own memory high-water mark (``VmHWM``), so the peak is that job's alone.
    """
    import shutil
    import subprocess

    from .io import write_mesh

    target_path = write_mesh(target, folder / "target.ply")
    out, report = folder / "out", folder / "process.json"
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(report), "transfer", str(generic_npz), str(target_path),
                           "-o", str(out), "--format", "glb"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        err = proc.stderr.decode(errors="replace").strip().splitlines()
        raise RuntimeError(f"facexfer transfer failed in the benchmark: {err[-1] if err else proc.returncode}")
    timings = json.loads((out / "landmarks.json").read_text())["timings"]
    shutil.rmtree(out)
    return {"wall_seconds": wall, "pipeline_seconds": float(sum(timings.values())),
            "peak_rss_mb": json.loads(report.read_text())["peak_rss_mb"]}


#: Output formats whose writing the benchmark times (``TransferResult.save``'s ``format``; glb-sparse: the glTF
#: with ``sparse=True``).
WRITE_FORMATS = ("glb", "glb-sparse", "ply", "obj")


def measure_writing(generic, target, folder: Path) -> dict:
    """Seconds that ``TransferResult.save`` takes for each of :data:`WRITE_FORMATS`, all expressions (one run
    each, in this process; glb writes the glTF alone, the others a mesh file per expression and the glTF),
    and the glTF's size in MB, dense and sparse."""
    import shutil

    result = transfer(generic, target)
    seconds = {}
    for fmt in WRITE_FORMATS:
        out = folder / f"written-{fmt}"
        start = time.perf_counter()
        result.save(out, format=fmt.split("-")[0], sparse=fmt.endswith("sparse"))
        seconds[fmt] = time.perf_counter() - start
        if fmt.startswith("glb"):
            seconds[f"{fmt} MB"] = (out / "expressions.glb").stat().st_size / 1e6
        shutil.rmtree(out)
    return seconds


def run_writing(source, log=print) -> list[dict]:
    """:func:`measure_writing` on each individual of the scaling suite: its entries' ``writing``."""
    import tempfile

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in scaling_suite():
            target = synth.make_individual(spec, source).target
            out.append({"name": spec.name, "n_vertices": target.n_vertices,
                        "writing": measure_writing(source.generic, target, Path(tmp))})
            log(f"  writing {spec.name}: {target.n_vertices} vertices")
    return out


# -- reporting ---------------------------------------------------------------

def _rows(results):
    rows = {}
    for rec in results["individuals"]:
        rows.setdefault(rec["row"], []).append(rec)
    return rows


def _stage_key(seconds: dict, key: str) -> str:
    """``key`` in a record's seconds, or the key an earlier facexfer timed that stage under (a stored run's
    'deformation transfer (53 expressions)', before the key stopped naming the count)."""
    return key if key in seconds else next((k for k in seconds if k.startswith(key + " (")), key)


def _pct(x):
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{100 * x:.1f}%"


def _num(x, fmt="{:.3f}"):
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else fmt.format(x)


def _mean(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and np.isnan(v))]
    return float(np.mean(values)) if values else None


def _eyelid(functional):
    """Mean eyelid ratio over both eyes of these functional-check records, formatted."""
    return _num(_mean([f.get("eyelid_ratio_L") for f in functional] + [f.get("eyelid_ratio_R") for f in functional]))


def _status(recs, getter):
    """Mean of a figure over records, or 'absent' if the stage is not built."""
    values = [getter(r) for r in recs]
    if any(v == ABSENT for v in values):
        return ABSENT
    return _mean(values)


def messy_table(rows) -> tuple:
    """(title, header, body) of the messy real heads' table (:func:`run_messy`'s records)."""
    return ("Real heads with each defect injected (issue #22: facexfer bench makes them from each real head; all 53 "
            "expressions; the motion of jawOpen, mouthClose, mouthSmile_L and of eyeBlink_L/R against the clean "
            "head's at its own vertices, the worst of each group)",
            ["head", "defect", "result", "finite", "vertices and faces as given",
             "landmarks against the clean head's (median)", "mouth motion against the clean head's", "eyes",
             "low confidence", "tolerated", "seconds"],
            [[r["head"], r["defect"], r["status"] if r["status"] == "result" else f"{r['status']}: {r['message']}",
              *_messy_cells(r), f"{r['seconds']:.1f}"] for r in rows])


def _messy_cells(r) -> tuple:
    """A messy variant's figures for its table row (blank where it gave no result)."""
    if r["status"] != "result":
        return ("",) * 7
    return ("yes" if r["finite"] else "NO", "yes" if r["unchanged"] else "NO", _pct(r["landmarks_vs_clean"]),
            _pct(r["motion_vs_clean"]["mouth"]), _pct(r["motion_vs_clean"]["eyes"]),
            "yes" if r["low_confidence"] else "no", "; ".join(t.split(":")[0] for t in r["tolerated"]))


def tables(results) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, rows) for each table; used for the terminal and for the docs page."""
    rows = _rows(results)
    out = []
    out.append(("Targets", ["row", "individuals", "vertices", "covered generic vertices"],
                [[row, str(len(recs)), f"{min(r['n_vertices'] for r in recs)}-{max(r['n_vertices'] for r in recs)}",
                  f"{min(r['covered'] for r in recs)}-{max(r['covered'] for r in recs)}"] for row, recs in rows.items()]))

    def lm(recs, key, field):
        v = _status(recs, lambda r: r["landmarks"][key] if r["landmarks"][key] == ABSENT
                    else r["landmarks"][key][field])
        return v if v == ABSENT else (_pct(v))
    out.append(("Landmarks (error in w_eye; within = share of landmarks within 8%)",
                ["row", "ideal similarity: median", "within 8%", "first pass: median", "within 8%",
                 "refined: median", "within 8%"],
                [[row, lm(recs, "ideal_similarity", "median"), lm(recs, "ideal_similarity", "within"),
                  lm(recs, "first_pass", "median"), lm(recs, "first_pass", "within"),
                  lm(recs, "refined", "median"), lm(recs, "refined", "within")] for row, recs in rows.items()]))

    def fit(recs, key):
        v = _status(recs, lambda r: r["fit"][key] if r["fit"][key] == ABSENT else r["fit"][key]["mean"])
        if v == ABSENT:
            return ABSENT, ABSENT
        return _pct(v), _pct(_mean([r["fit"][key]["p95"] for r in recs]))
    body = []
    for row, recs in rows.items():
        ours = [r["fit"]["ours_true_landmarks"] for r in recs]
        detected = [r["fit"]["ours_detected_landmarks"] for r in recs]
        body.append([row, *fit(recs, "similarity_only"), *fit(recs, "ours_true_landmarks"),
                     *fit(recs, "ours_detected_landmarks"),
                     _pct(_mean([o["residual"] for o in ours])) if ours[0] != ABSENT else ABSENT,
                     *(str(max(o["flipped"] for o in fits)) if fits[0] != ABSENT else ABSENT
                       for fits in (ours, detected))])
    out.append(("Fit: correspondence over the narrow face (mean, p95 in w_eye), residual, flipped triangles",
                ["row", "similarity only: mean", "p95", "ours (true lm): mean", "p95", "ours (detected lm): mean",
                 "p95", "residual (true lm)", "flipped, true lm (max)", "flipped, detected lm (max)"], body))

    if all("path" in r["fit"] for r in results["individuals"]):
        body = []
        for row, recs in rows.items():
            paths = [r["fit"]["path"] for r in recs]
            body.append([row, _num(_mean([p["stretch_truth"] / p["stretch_fit"] for p in paths]), "{:.2f}"),
                         _num(_mean([p["bend_truth"] / p["bend_fit"] for p in paths]), "{:.1f}"),
                         _pct(_mean([p["restarted_from_truth"]["mean"] for p in paths])),
                         _pct(_mean([p["restarted_from_truth"]["p95"] for p in paths])),
                         _pct(_mean([r["fit"]["ours_true_landmarks"]["mean"] for r in recs]))])
        out.append(("Fit: what its energy prefers (true landmarks, narrow face): the smoothness energies of the true "
                    "correspondence over the fit's (both on the surface), and the fit's last step started from the "
                    "true correspondence",
                    ["row", "stretch: truth over fit", "bend: truth over fit", "last step from the truth: mean",
                     "p95", "ours (true lm): mean"], body))

    peer_rows = []
    for rec in results["individuals"]:
        for peer, fig in rec["fit"]["peers"].items():
            if isinstance(fig, dict):
                peer_rows.append([rec["name"], peer, _pct(fig["mean"]), _pct(fig["p95"]), _num(fig["seconds"], "{:.2f}")])
            else:
                peer_rows.append([rec["name"], peer, fig, "", ""])
    if peer_rows:
        out.append(("Fit: peers from the same true-landmark similarity (narrow face)",
                    ["individual", "peer", "mean", "p95", "seconds"], peer_rows))

    ref = results["generic"]["functional"]
    body = []
    for row, recs in rows.items():
        naive_f = [r["transfer"]["naive"]["functional"] for r in recs]
        ict_f = [r["transfer"]["ict_composition"]["functional"] for r in recs]
        oracle_f = [r["transfer"]["oracle"]["functional"] for r in recs]
        pipe_f = [r["transfer"]["pipeline"]["functional"] for r in recs]

        def jaw(fs):
            return _num(_mean([f.get("jaw_opening") for f in fs]))
        sampled = [r["transfer"]["pipeline"].get("true_correspondence") for r in recs]
        body.append([row, _pct(_mean([r["transfer"]["naive"]["mean_rel_l2"] for r in recs])),
                     _pct(_mean([r["transfer"]["oracle"]["mean_rel_l2"] for r in recs])),
                     _pct(_mean([r["transfer"]["pipeline"]["mean_rel_l2"] for r in recs])),
                     ABSENT if None in sampled else _pct(_mean([s["mean_rel_l2"] for s in sampled])),
                     _eyelid(naive_f), _eyelid(oracle_f), _eyelid(ict_f), _eyelid(pipe_f),
                     ABSENT if None in sampled or any("functional" not in s for s in sampled)
                     else _eyelid([s["functional"] for s in sampled]),
                     jaw(naive_f), jaw(oracle_f), jaw(ict_f), jaw(pipe_f)])
    out.append((f"Transfer: expression error (relative L2 of displacement against the ICT composition) and "
                f"functional checks (generic: eyelid ratio {ref['eyelid_ratio_L']:.3f}/{ref['eyelid_ratio_R']:.3f}, "
                f"jaw opening {ref['jaw_opening']:.2f} w_eye)",
                ["row", "naive: error", "oracle: error", "pipeline: error",
                 "pipeline's transfer at the true correspondence: error", "naive: eyelid ratio",
                 "oracle: eyelid ratio", "ICT composition: eyelid ratio", "pipeline: eyelid ratio",
                 "pipeline's transfer at the true correspondence: eyelid ratio", "naive: jaw", "oracle: jaw", "ICT composition: jaw", "pipeline: jaw"], body))

    body = []
    for row, recs in rows.items():
        kept = [r["transfer"].get("contacts") for r in recs]
        if any(k is None or "pipeline_plain" not in k for k in kept):
            continue  # no contacts figures, or figures from before the contacts were the default
        cells = [row]
        for key in ("oracle", "pipeline_plain", "pipeline_true_landmarks"):
            cells += [_pct(_mean([k[key]["mean_rel_l2"] for k in kept])), _eyelid([k[key]["functional"] for k in kept])]
        body.append(cells)
    if body:
        out.append(("Transfer with and without the contacts (transfer(..., contacts=True), the default; the pipeline "
                    "rows above have them): error and eyelid ratio",
                    ["row", "oracle with contacts: error", "eyelid ratio", "pipeline without contacts: error",
                     "eyelid ratio", "pipeline with contacts, true landmarks: error", "eyelid ratio"], body))
    meeting = _meeting_rows(results, rows)
    if meeting:
        out.append((f"Eyes close and lips meet (issue #22's rule: in eyeBlink the lid-centre gap at most the generic's "
                    f"{ref['lid_gap_L']:.3f} + {metrics.MEET_SLACK} w_eye and the upper lid not through the lower by "
                    f"more than {metrics.THROUGH}; in jawOpen + mouthClose the lips at most the generic's "
                    f"{ref['lip_gap_jawOpen_mouthClose']:.3f} + {metrics.MEET_SLACK}), per row; the pipeline's "
                    "expression error over the oracle's (mean, worst individual); how far the fit puts the "
                    "lid-centre points from their true places (upper / lower, mean over the row's eyes, w_eye)",
                    ["row", "eyes close: ICT composition", "oracle", "pipeline", "pipeline without contacts",
                     "lips meet: ICT composition", "oracle", "pipeline", "pipeline without contacts",
                     "error over the oracle's: mean", "worst", "lid centres off: fit from detected landmarks",
                     "fit from true landmarks"], meeting))

    own = _self_check_rows(results)
    if own:
        out.append(("The result's own checks (facexfer.quality.assess, as a batch's report gives them, no ground "
                    "truth) against the truth of the same result, over every row",
                    ["check", "measured", "both pass", "both fail", "said to pass, failing", "said to fail, passing",
                     "said to pass, failing: who"], own))

    confidence = _confidence_rows(rows)
    if confidence:
        out.append((f"Low confidence against issue #22's bar (refined landmarks median at most "
                    f"{BAR['landmarks_median']:.0%} and at least {BAR['landmarks_within']:.0%} within 8% of w_eye; "
                    f"correspondence from detected landmarks at most {BAR['correspondence_mean']:.0%} mean and "
                    f"{BAR['correspondence_p95']:.0%} p95; expression error at most {BAR['error_over_row_median']} "
                    f"times the row's median): the result's low-confidence flag (the pre-alignment residual, the eye "
                    f"corners' spacing, the fit's uneven stretch over {MAX_UNEVEN_STRETCH}, a bound chosen on other "
                    f"seeds, and that stretch with the refinement pass's landmark moves, a bound chosen on these "
                    f"individuals: docs/method.md)",
                    ["row", "individuals", "miss the bar", "flagged", "misses flagged", "flagged, meeting the bar",
                     "uneven stretch (range)", "misses not flagged (what they miss)"], confidence))

    bar = _functional_bar(results)
    if bar:
        out.append((f"Functional checks against the bar (within {FUNCTIONAL_BAND:.0%} of the generic's eyelid ratio and "
                    "jaw opening), counted eye by eye and individual by individual over every row",
                    ["check"] + [label for label, _ in FUNCTIONAL_SOURCES], bar))

    if results.get("scans"):
        sec = lambda r, key: _num(r["seconds"].get(_stage_key(r["seconds"], key)), "{:.2f}")
        out.append(("Real heads (no ground truth): the pipeline as users get it, seconds the median of 3 runs",
                    ["scan", "vertices", "alignment residual", "low confidence", "fit residual (narrow face)",
                     "scan to fit (covered)", "flipped triangles", "scan vertices covered",
                     "closed where the generic opens (nearest landmark)", "landmarks against the whole head's (median)", "landmarks (first pass)", "fit",
                     "landmarks (refinement pass)", "transfer", "whole pipeline"],
                    [[r["name"], str(r["n_vertices"]), _pct(r["alignment_residual"]), "yes" if r["low_confidence"] else "no",
                      _pct(r["residual"]), _pct(r.get("scan_to_fit")), str(r["flipped"]), _pct(r["covered_share"]),
                      ", ".join(r["missing_openings"]) if "missing_openings" in r else "",
                      _pct(r["landmarks_vs_whole"]) if "landmarks_vs_whole" in r else "",
                      sec(r, "landmarks (first pass)"), sec(r, "fit"), sec(r, "landmarks (refinement pass)"),
                      sec(r, "deformation transfer"), sec(r, "pipeline")] for r in results["scans"]]))

    if results.get("messy"):
        out.append(messy_table(results["messy"]))

    body = []
    for row, recs in rows.items():
        sec = lambda key: _num(_mean([r["seconds"].get(_stage_key(r["seconds"], key)) for r in recs]), "{:.2f}")
        body.append([row, sec("synth"), sec("landmarks (first pass)"), sec("fit_true_landmarks"),
                     sec("deformation transfer"), sec("pipeline"),
                     _num(_mean([r["seconds"]["oracle_transfer"] for r in recs]), "{:.3f}"),
                     _num(_mean([r["memory_mb"]["oracle_transfer"] for r in recs]), "{:.0f}"),
                     _num(_mean([r["seconds"]["naive_transfer"] for r in recs]), "{:.3f}"),
                     _num(_mean([r["memory_mb"]["naive_transfer"] for r in recs]), "{:.0f}")])
    out.append(("Seconds per stage (one run each, mean over the row; the scaling table has medians of repeats) "
                "and peak traced memory (MB)",
                ["row", "make target", "landmarks (first pass)", "fit", "transfer (53 expr.)",
                 "whole pipeline", "oracle transfer", "oracle MB", "naive transfer", "naive MB"], body))

    if results["scaling"]:
        sec = lambda s, key: _num(s["seconds"].get(_stage_key(s["seconds"], key)), "{:.2f}")
        out.append(("Scaling: one individual at five sizes (seconds, median of repeats)",
                    ["vertices", "landmarks (first pass)", "fit", "landmarks (refinement pass, with the refit)",
                     "transfer", "interpolation", "whole pipeline"],
                    [[str(s["n_vertices"]), sec(s, "landmarks (first pass)"), sec(s, "fit"),
                      sec(s, "landmarks (refinement pass)"),
                      sec(s, "deformation transfer"), sec(s, "interpolation"), sec(s, "pipeline")]
                     for s in results["scaling"]]))
        proc = [s for s in results["scaling"] if "process" in s]
        if proc:
            out.append(("The whole job in a process of its own (facexfer transfer GENERIC.npz TARGET.ply -o OUT "
                        "--format glb: all expressions; one run each)",
                        ["vertices", "wall seconds (process start to exit)", "pipeline seconds", "peak memory (RSS, MB)"],
                        [[str(s["n_vertices"]), _num(s["process"]["wall_seconds"], "{:.2f}"),
                          _num(s["process"]["pipeline_seconds"], "{:.2f}"), _num(s["process"]["peak_rss_mb"], "{:.0f}")]
                         for s in proc]))
        written = [s for s in results["scaling"] if "writing" in s]
        if written:
            out.append(writing_table(written))
    if results.get("batch"):
        out.append(batch_table(results["batch"]))
    if results.get("big_scan"):
        out.append(big_table(results["big_scan"]))
    if results.get("complete"):
        out.append(complete_table(results["complete"]))
    return out


#: The batch benchmark: this many heads of about this many vertices, all expressions, .glb output.
BATCH_HEADS, BATCH_VERTICES = 20, 20000
#: Its runs: a label, and run_batch's options.
BATCH_RUNS = (("local pool, 1 worker", {"workers": 1}), ("local pool, 2 workers", {"workers": 2}),
              ("Dask LocalCluster, 2 workers", {"workers": 2, "scheduler": "local"}))


def run_batch_bench(source, log=print, heads: int = BATCH_HEADS, vertices: int = BATCH_VERTICES,
                    sheet: Path | None = None, repeats: int = 3) -> dict:
    """Heads per minute of ``facexfer batch`` over ``heads`` individuals (ICT identity modes, re-triangulated
    to ``vertices``, in mm) with each of :data:`BATCH_RUNS`: wall time from the call to the report (worker
    start-up and the generic's loading included; the median of ``repeats`` runs, the runs taking turns,
    with the slowest and fastest), seconds per head inside a worker, peak memory per worker. ``sheet``: the
    contact sheet of the first four heads of the 2-worker run is written there."""
    import statistics
    import tempfile

    from .batch import contact_sheet, run_batch
    from .io import write_mesh

    with tempfile.TemporaryDirectory(prefix="facexfer-bench-batch-") as tmp:
        tmp = Path(tmp)
        (tmp / "heads").mkdir()
        for i in range(heads):
            ind = synth.make_individual(synth.Spec(f"head{i:02d}", seed=300 + i, sigma=1.0, remesh="retriangulate",
                                                   vertices=vertices, unit="mm"), source)
            write_mesh(ind.target, tmp / "heads" / f"head{i:02d}.ply")
        log(f"  batch: {heads} heads of {ind.target.n_vertices} vertices written")
        generic = tmp / "generic.npz"
        precompute(source.generic)
        source.generic.save(generic)
        walls, last, spans = {label: [] for label, _ in BATCH_RUNS}, {}, {label: [] for label, _ in BATCH_RUNS}
        for k in range(max(1, repeats)):  # the runs take turns, so a slow spell of the machine is shared
            for label, options in BATCH_RUNS:
                out = tmp / f"{label.replace(' ', '_').replace(',', '')}_{k}"
                start = time.perf_counter()
                try:
                    report = run_batch(generic, [tmp / "heads"], out, **options)
                except FacexferError as exc:  # Dask not installed: said in the table
                    last[label] = {"absent": str(exc)}
                    continue
                walls[label].append(time.perf_counter() - start)
                last[label] = {"report": report, "out": out}
                # the heads' own span, the workers started and the generic loaded: from the first head begun to the
                # last ended
                timed = [r for r in report.records if "started" in r and "finished" in r]
                if timed:
                    spans[label].append(max(r["finished"] for r in timed) - min(r["started"] for r in timed))
                log(f"  batch, {label}, run {k + 1}: {report.summary()} in {walls[label][-1]:.1f} s")
        runs = []
        for label, options in BATCH_RUNS:
            if "absent" in last[label]:
                runs.append({"label": label, "absent": last[label]["absent"]})
                continue
            recs = last[label]["report"].records
            ok = [r for r in recs if r["status"] in ("done", "rejected")]
            wall = statistics.median(walls[label])
            runs.append({"label": label, "heads": len(recs), "done": len(ok), "wall_seconds": wall,
                         "wall_seconds_runs": walls[label], "heads_per_minute": len(recs) / wall * 60,
                         "seconds_per_head": wall / len(recs),
                         "seconds_per_head_started": statistics.median(spans[label]) / len(recs) if spans[label]
                         else None,
                         "in_worker_seconds_median": statistics.median(r["seconds"] for r in ok) if ok else None,
                         "peak_memory_mb": max(r.get("peak_memory_mb", 0) for r in recs),
                         "workers": len({r.get("worker") for r in recs})})
            if sheet is not None and options == {"workers": 2}:
                contact_sheet(last[label]["out"], sheet, size=180, limit=4)
    one = next((r for r in runs if r["label"] == BATCH_RUNS[0][0] and "absent" not in r), None)
    for r in runs:
        if one and "absent" not in r:
            r["rate_vs_1_worker"] = r["heads_per_minute"] / one["heads_per_minute"]
    return {"heads": heads, "vertices": int(ind.target.n_vertices), "expressions": len(source.generic.expression_names),
            "format": "glb", "runs": runs}


#: The complete-head table's expressions: the jaw, the lips closed, a blink and the eyes' looks.
COMPLETE_EXPRESSIONS = ("jawOpen", "mouthClose", "eyeBlink_L", "eyeBlink_R", "eyeLookUp_L", "eyeLookDown_R",
                        "eyeLookIn_L", "eyeLookOut_R")


def run_complete(source, specs, scans, log=print) -> list:
    """Issue #24's figures on every individual of ``specs`` and every real head of ``scans``: the complete head
    in the generic's topology (:func:`facexfer.interior.complete_head_checks`), and whether its vertices,
    faces and texture coordinates are the generic's exactly (written and read back as OBJ)."""
    import tempfile

    from .interior import complete_head_checks, complete_layout
    from .io import read_mesh
    from .pipeline import transfer

    g = source.generic
    n, (F, (uv, corner_uv)) = g.neutral.n_vertices + len(g.interior.V), complete_layout(g)
    uv = uv[corner_uv]
    heads = [(s.name, lambda s=s: synth.make_individual(s, source).target) for s in specs]
    heads += [(f"{p.parent.name}/{p.name}", lambda p=p: read_mesh(p)) for p in scans]
    rows = []
    for name, make in heads:
        r = transfer(g, make(), expressions=list(COMPLETE_EXPRESSIONS))
        with tempfile.TemporaryDirectory() as tmp:
            r.save(Path(tmp) / "out", topology="generic", format="obj")
            back = read_mesh(Path(tmp) / "out" / "neutral.obj")
        uv_error = np.abs(back.appearance.uv[back.appearance.corner_uv] - uv).max()
        exact = bool(back.n_vertices == n and np.array_equal(back.F, F) and  # UVs: to the OBJ's 6 digits
                     uv_error <= 1e-5 * max(1.0, np.abs(uv).max()))
        rows.append({"name": name, "exact_topology": exact, **complete_head_checks(g, r)})
        log(f"  complete head: {name}: {rows[-1]['lid_excess']:.4f} lid excess, "
            f"{rows[-1]['teeth_behind_lips']:.3f} teeth behind lips")
    return rows


def complete_table(rows: list) -> tuple:
    def worst(key, f=max):
        return f(r[key] for r in rows)

    return ("The complete head (facexfer transfer ... --topology generic: the fitted skin with the generic's interior "
            f"placed; {len(COMPLETE_EXPRESSIONS)} expressions: {', '.join(COMPLETE_EXPRESSIONS)}; lengths in w_eye; "
            "the issue's bounds: rigid residual 0.001, lid excess 0.01, jawOpen stretch 3, teeth behind the lips)",
            ["head", "vertices, faces, UVs the generic's", "jawOpen stretch (max edge over the generic's)",
             "rigid parts' residual", "lids into an eyeball beyond the generic's (worst)",
             "teeth behind the lips (nearest; the generic's)", "moved back: eyeballs; teeth"],
            [[r["name"], "yes" if r["exact_topology"] else "NO", f"{r.get('jaw_stretch', float('nan')):.2f}",
              f"{r['rigid_residual']:.1e}", f"{r['lid_excess']:+.4f}",
              f"{r['teeth_behind_lips']:.3f} ({r['teeth_behind_lips_generic']:.3f})",
              f"{max(r['moved_back'].get('eyeball_l', 0), r['moved_back'].get('eyeball_r', 0)):.3f}; "
              f"{max(r['moved_back'].get('upper_teeth', 0), r['moved_back'].get('lower_teeth', 0)):.3f}"]
             for r in rows] +
            [["worst of all", "yes" if all(r["exact_topology"] for r in rows) else "NO",
              f"{worst('jaw_stretch'):.2f}", f"{worst('rigid_residual'):.1e}", f"{worst('lid_excess'):+.4f}",
              f"{worst('teeth_behind_lips', min):.3f}", ""]])


def run_big_scan(source, scan: Path, log=print, levels: int = 3) -> dict:
    """The whole job on a scan of a million faces or more, written as .glb, in a process of its own
    (:func:`measure_process`): a real head (``scan``) subdivided ``levels`` times (each face into four)."""
    import igl

    from .io import read_mesh
    from .mesh import Mesh

    head = read_mesh(scan)
    V, F = igl.upsample(head.V, head.F, levels)
    with tempfile.TemporaryDirectory(prefix="facexfer-bench-big-") as tmp:
        generic = Path(tmp) / "generic.npz"
        precompute(source.generic)
        source.generic.save(generic)
        got = measure_process(generic, Mesh(V, F), Path(tmp))
    log(f"  big scan: {len(F)} faces in {got['wall_seconds']:.1f} s, {got['peak_rss_mb']:.0f} MB")
    return {"scan": f"{scan.parent.name}/{scan.name}", "subdivided": levels, "n_vertices": int(len(V)),
            "n_faces": int(len(F)), **got}


def big_table(b: dict) -> tuple:
    return ("A scan of a million faces (a real head subdivided; facexfer transfer GENERIC.npz SCAN.ply -o OUT "
            "--format glb, all expressions, in a process of its own)",
            ["scan", "vertices", "faces", "wall seconds (process start to exit)", "pipeline seconds",
             "peak memory (RSS, MB)"],
            [[f"{b['scan']}, subdivided {b['subdivided']} times", str(b["n_vertices"]), str(b["n_faces"]),
              f"{b['wall_seconds']:.1f}", f"{b['pipeline_seconds']:.1f}", f"{b['peak_rss_mb']:.0f}"]])


def batch_table(b: dict) -> tuple:
    runs = max((len(r.get("wall_seconds_runs", [])) for r in b["runs"]), default=1)
    return (f"Many heads (facexfer batch: {b['heads']} heads of {b['vertices']} vertices, all {b['expressions']} "
            f"expressions, .glb output; wall time from the call to the report, worker start-up and the generic's "
            f"loading included: the median of {runs} runs taking turns, with the fastest and slowest)",
            ["run", "heads done", "wall seconds", "fastest-slowest", "heads per minute", "seconds per head",
             "seconds per head, workers started (first head begun to last ended)", "rate against 1 worker",
             "seconds per head in a worker (median)", "peak memory per worker (MB)"],
            [[r["label"], *([ABSENT] * 9)] if "absent" in r else
             [r["label"], f"{r['done']}/{r['heads']}", f"{r['wall_seconds']:.1f}",
              f"{min(r.get('wall_seconds_runs', [r['wall_seconds']])):.1f}-"
              f"{max(r.get('wall_seconds_runs', [r['wall_seconds']])):.1f}", f"{r['heads_per_minute']:.1f}",
              f"{r['seconds_per_head']:.2f}", _num(r.get("seconds_per_head_started"), "{:.2f}"),
              _num(r.get("rate_vs_1_worker"), "{:.2f}"),
              _num(r["in_worker_seconds_median"], "{:.2f}"), f"{r['peak_memory_mb']:.0f}"] for r in b["runs"]])


def writing_table(entries) -> tuple:
    """The writing table of scaling entries that have ``writing`` figures."""
    def ratio(w):
        return _num(w["obj"] / w["glb"] if w.get("obj") and w.get("glb") else None, "{:.1f}")

    return ("Writing the outputs (TransferResult.save, all expressions, in one process; seconds, one run each): glb "
            "is the glTF alone (glb-sparse with sparse=True), ply and obj a mesh file per expression and the glTF "
            "(facexfer writes OBJ itself, meshio PLY); the glTF's size in MB",
            ["vertices", *WRITE_FORMATS, "obj / glb", "glb MB", "glb-sparse MB"],
            [[str(s["n_vertices"]), *(_num(s["writing"].get(f), "{:.2f}") for f in WRITE_FORMATS), ratio(s["writing"]),
              _num(s["writing"].get("glb MB"), "{:.1f}"), _num(s["writing"].get("glb-sparse MB"), "{:.1f}")]
             for s in entries])


def _precompute_note(loading) -> str:
    if "precompute_seconds" not in loading:
        return ""
    return (f"; precomputing what the model file keeps (landmark patches, coarse generic, anchors: "
            f"facexfer.pipeline.precompute, once per generic) {loading['precompute_seconds']:.2f} s")


def format_table(title, header, body) -> str:
    """A table as text: its title, then aligned columns."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *body)]
    return "\n".join([title, "  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths),
                      *("  ".join(str(c).ljust(w) for c, w in zip(row, widths)) for row in body)])


def format_text(results) -> str:
    lines = []
    if "loading" in results:
        lo = results["loading"]
        lines += [f"Loading the ICT generic: from the FaceXModel folder {lo['ict_folder_seconds']:.2f} s, "
                  f"from the .npz {lo['npz_seconds']:.3f} s (median of {lo.get('repeats', 3)})"
                  + _precompute_note(lo), ""]
    for title, header, body in tables(results):
        lines += [format_table(title, header, body), ""]
    lines.append(f"peak process memory (RSS): {results['peak_rss_mb']:.0f} MB")
    return "\n".join(lines)


def format_markdown(results, plot_name: str | None = None, landmark_chart: str | None = None,
                    contact_sheet: str | None = None) -> str:
    out = ["# Benchmarks", "",
           "Generated by `facexfer bench --json docs/benchmarks.json --doc docs/benchmarks.md` (`./run.sh bench`) "
           "from the figures of one run, kept in `docs/benchmarks.json`; `python -m facexfer.bench report "
           "docs/benchmarks.json --doc docs/benchmarks.md` rewrites this page from them. Do not edit by hand. "
           "Lengths are in units of each individual's eye width `w_eye`. Stages that are "
           "not built yet are marked *absent*.", "",
           f"Run on {results['date']}: Python {results['machine']['python']}, {results['machine']['platform']}, "
           f"{len(results['individuals'])} individuals.", "",
           "The paper's figures, for comparison: " + "; ".join(f"{k}: {v}" for k, v in results["paper"].items()) + ".",
           ""]
    if "loading" in results:
        lo = results["loading"]
        out += [f"Loading the ICT generic: from the FaceXModel folder {lo['ict_folder_seconds']:.2f} s, from the "
                f".npz {lo['npz_seconds']:.3f} s (median of {lo.get('repeats', 3)})" + _precompute_note(lo) + ".", ""]
    for title, header, body in tables(results):
        out += [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        out += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
        out.append("")
        if landmark_chart and title.startswith("Landmarks"):
            out += [f"![median error per landmark, both passes, like the paper's Fig. 5]({landmark_chart})", ""]
        if contact_sheet and title.startswith("Many heads"):
            out += ["`facexfer report` of the 2-worker run, its first four heads: each head's neutral, jawOpen and "
                    "eyeBlink_L, its status and the checks it failed (pictures rendered by facexfer; expressions "
                    "from the ICT Face Model, MIT License, Copyright (c) 2020 USC Institute for Creative "
                    "Technologies).", "", f"![contact sheet of a batch]({contact_sheet})", ""]
    if plot_name:
        out += [f"![seconds per stage against target size]({plot_name})", ""]
    out.append(f"Peak process memory (RSS) over the whole run: {results['peak_rss_mb']:.0f} MB.")
    return "\n".join(out) + "\n"


def _pyplot():
    """matplotlib's pyplot on the file-only backend, or None when matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, dpi: int) -> bool:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return True


def write_plot(results, path: Path) -> bool:
    """Seconds per stage against vertex count, as a PNG (needs matplotlib)."""
    plt = _pyplot()
    if plt is None or not results["scaling"]:
        return False
    n = [s["n_vertices"] for s in results["scaling"]]
    fig, ax = plt.subplots(figsize=(6, 4))
    stages = ["landmarks (first pass)", "fit", "landmarks (refinement pass)",
              "deformation transfer", "interpolation", "pipeline"]
    stages = [k for k in stages if all(_stage_key(s["seconds"], k) in s["seconds"] for s in results["scaling"])]
    for stage in stages:
        ax.loglog(n, [s["seconds"][_stage_key(s["seconds"], stage)] for s in results["scaling"]], "o-", label=stage)
    ax.set_xlabel("target vertices")
    ax.set_ylabel("seconds")
    ax.set_title("facexfer: seconds per stage against target size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(plt, fig, path, 120)


def write_landmark_chart(results, path: Path) -> bool:
    """Per-landmark median error of both passes (and the ideal similarity), like the paper's Fig. 5."""
    plt = _pyplot()
    recs = [r for r in results["individuals"] if isinstance(r["landmarks"]["refined"], dict)]
    if plt is None or not recs:
        return False
    k = len(recs[0]["landmarks"]["ideal_similarity"]["per_landmark"])
    names = results["generic"].get("landmark_names") or [f"landmark {i}" for i in range(k)]
    beyond = {s.row for s in suite() if s.sigma >= 2.0 or s.warp or s.caricature}
    groups = [("identity sigma up to 1.3 and every pose, unit and topology row",
               [r for r in recs if r["row"] not in beyond]),
              ("strong identities (sigma 2 and 2.5), warped faces and caricatures",
               [r for r in recs if r["row"] in beyond])]
    groups = [(t, g) for t, g in groups if g]
    fig, axes = plt.subplots(len(groups), 1, figsize=(11, 3.6 * len(groups)), squeeze=False)
    x = np.arange(k)
    for ax, (title, group) in zip(axes[:, 0], groups):
        for j, (key, label) in enumerate((("ideal_similarity", "ideal similarity (true landmarks)"),
                                          ("first_pass", "first pass"), ("refined", "refinement pass"))):
            med = np.median([r["landmarks"][key]["per_landmark"] for r in group], axis=0)
            ax.bar(x + (j - 1) * 0.27, 100 * med, 0.27, label=label)
        ax.axhline(100 * results.get("within", WITHIN), color="k", lw=0.8, ls="--", label="8% of w_eye")
        ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel("median error (% of w_eye)")
        ax.set_title(f"{title}: {len(group)} individuals")
        ax.legend(fontsize=8)
    return _save(plt, fig, path, 110)


def write_doc(results, doc: Path) -> None:
    from ._files import atomic_path

    plot = doc.with_name(doc.stem + "_scaling.png")
    has_plot = write_plot(results, plot)
    chart = doc.with_name(doc.stem + "_landmarks.png")
    has_chart = write_landmark_chart(results, chart)
    sheet = doc.with_name(doc.stem + "_contact_sheet.png")  # bench --batch writes it
    with atomic_path(doc) as tmp:
        tmp.write_text(format_markdown(results, plot.name if has_plot else None, chart.name if has_chart else None,
                                       sheet.name if sheet.is_file() and results.get("batch") else None))


# -- command line --------------------------------------------------------------

def build_parser(parser=None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="facexfer bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 individuals, no peers, no scaling (< 1 minute)")
    parser.add_argument("--json", type=Path, default=None, help="write every figure to this JSON file")
    parser.add_argument("--doc", type=Path, default=None, help="write the benchmark page (markdown + plot)")
    parser.add_argument("--no-peers", action="store_true", help="skip MeshMonk and trimesh")
    parser.add_argument("--repeats", type=int, default=1, help="timing repeats per suite individual (default 1)")
    parser.add_argument("--scaling-repeats", type=int, default=3, help="timing repeats per scaling size (default 3)")
    parser.add_argument("--only", default=None, help="comma-separated individual names")
    parser.add_argument("--ict-dir", type=Path, default=None, help="a local FaceXModel folder with identities")
    parser.add_argument("--writing", action="store_true",
                        help="only the writing table (the scaling sizes), merged into an existing --json's figures")
    parser.add_argument("--batch", action="store_true",
                        help="only the batch table (heads per minute, 1 and 2 workers and a Dask LocalCluster), "
                             "merged into an existing --json's figures; with --doc, the contact sheet beside it")
    parser.add_argument("--big", action="store_true",
                        help="only the million-face scan row (the first real head, subdivided), merged into an "
                             "existing --json's figures")
    parser.add_argument("--complete", action="store_true",
                        help="only the complete-head table (--topology generic with the interior placed) over the suite "
                             "and the real heads, merged into an existing --json's figures")
    parser.add_argument("--messy", action="store_true",
                        help="only the real heads with each defect injected (issue #22), merged into an existing "
                             "--json's figures")
    parser.add_argument("--scans", type=Path, default=None,
                        help="a folder of real heads (default: $FACEXFER_SCANS_DIR, else shared/data/scans beside the "
                             "working folder or the checkout, if there)")
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["report"]:
        rp = argparse.ArgumentParser(prog="facexfer.bench report")
        rp.add_argument("json", type=Path)
        rp.add_argument("--doc", type=Path, required=True)
        a = rp.parse_args(argv[1:])
        write_doc(json.loads(a.json.read_text()), a.doc)
        return 0
    return run_cli(build_parser().parse_args(argv))


def measure_loading(ict_dir=None, repeats: int = 3) -> dict:
    """Seconds to build the ICT generic from its FaceXModel folder and to load it from the .npz (medians)."""
    import tempfile

    from . import ict
    from .generic import GenericModel

    folder = ict.locate(ict_dir)
    model, from_folder, _ = measure(lambda: ict.load_generic(folder), repeats, memory=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = model.save(Path(tmp) / "generic.npz")
        _, from_npz, _ = measure(lambda: GenericModel.load(path), repeats, memory=False)
    return {"ict_folder_seconds": from_folder, "npz_seconds": from_npz, "repeats": repeats}


def run_cli(args) -> int:
    start = time.perf_counter()
    print("facexfer bench: loading the ICT model and its identity modes", file=sys.stderr)
    source = synth.Source.from_ict(args.ict_dir)
    if args.writing:
        return _writing_only(args, source)
    if args.batch:
        return _batch_only(args, source)
    if args.big:
        return _big_only(args, source)
    if args.complete:
        return _complete_only(args, source)
    if args.messy:
        return _messy_only(args, source)
    loading = measure_loading(args.ict_dir, repeats=1 if args.quick else 3)
    # what `facexfer ict build` and ict.generic() store with the model: no individual pays for it
    _, loading["precompute_seconds"], _ = measure(lambda: precompute(source.generic), memory=False)
    specs = quick_suite() if args.quick else suite()
    if args.only:
        wanted = set(args.only.split(","))
        specs = [s for s in suite() + quick_suite() if s.name in wanted]
        specs = list({s.name: s for s in specs}.values())
    peers = () if (args.quick or args.no_peers) else baselines.PEERS
    scaling = () if (args.quick or args.only) else scaling_suite()
    scans = () if (args.quick or args.only) and args.scans is None else find_scans(args.scans)
    if not scans and not (args.quick or args.only):
        print("facexfer bench: no real heads found (--scans, or shared/data/scans beside the checkout)",
              file=sys.stderr)
    results = run(specs, source, peers=peers, scaling=scaling, repeats=args.repeats,
                  scaling_repeats=args.scaling_repeats, log=lambda m: print(m, file=sys.stderr), scans=scans)
    results["loading"] = loading
    results["total_seconds"] = time.perf_counter() - start
    if args.json and args.json.is_file():  # the partial runs' tables (--batch, --big, --complete, --messy, --writing) stay
        results = carry_partial(json.loads(args.json.read_text()), results)
    print(format_text(results))
    print(f"total: {results['total_seconds']:.1f} s")
    if args.json:
        from ._files import atomic_path
        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps(results, indent=1, default=float))
    if args.doc:
        write_doc(results, args.doc)
    return 0


def _big_only(args, source) -> int:
    """``bench --big``: the million-face row alone; merged into an existing ``--json``'s figures."""
    scans = find_scans(args.scans)
    if not scans:
        raise FacexferError("bench --big needs a real head to subdivide: --scans, or shared/data/scans beside the "
                            "checkout")
    b = run_big_scan(source, scans[0], log=lambda m: print(m, file=sys.stderr))
    print(format_table(*big_table(b)))
    _merge_figures(args, lambda results: results.update(big_scan=b))
    return 0


def _messy_only(args, source) -> int:
    """``bench --messy``: the messy real heads' table alone; merged into an existing ``--json``'s figures."""
    scans = find_scans(args.scans)
    if not scans:
        raise FacexferError("bench --messy needs real heads: --scans, or shared/data/scans beside the checkout")
    rows = [rec for path in scans for rec in run_messy(path, source.generic, log=lambda m: print(m, file=sys.stderr))]
    print(format_table(*messy_table(rows)))
    _merge_figures(args, lambda results: results.update(messy=rows))
    return 0


def _complete_only(args, source) -> int:
    """``bench --complete``: the complete-head table alone; merged into an existing ``--json``'s figures."""
    specs = quick_suite() if args.quick else suite()
    if args.only:
        specs = [s for s in suite() + quick_suite() if s.name in set(args.only.split(","))]
    rows = run_complete(source, specs, find_scans(args.scans), log=lambda m: print(m, file=sys.stderr))
    print(format_table(*complete_table(rows)))
    _merge_figures(args, lambda results: results.update(complete=rows))
    return 0


#: What the partial runs (--batch, --big, --complete) write into the figures; a full run does not measure them.
PARTIAL = ("batch", "big_scan", "complete", "messy")


def carry_partial(previous: dict, results: dict) -> dict:
    """``results`` of a full run with the partial runs' figures of ``previous`` kept: its :data:`PARTIAL`
    sections, and the writing figures (``--writing``) of the scaling sizes it also has."""
    out = dict(results)
    for key in PARTIAL:
        if key in previous and key not in out:
            out[key] = previous[key]
    writing = {s["name"]: s["writing"] for s in previous.get("scaling", []) if "writing" in s}
    out["scaling"] = [({**s, "writing": writing[s["name"]]} if s["name"] in writing and "writing" not in s else s)
                      for s in out.get("scaling", [])]
    return out


def _merge_figures(args, update) -> None:
    """A partial run's figures merged into an existing ``--json`` (``update(results)`` puts them in) and its
    page rewritten with ``--doc``; nothing without ``--json``."""
    from ._files import atomic_path

    if not args.json:
        return
    results = json.loads(args.json.read_text()) if args.json.is_file() else {}
    update(results)
    with atomic_path(args.json) as tmp:
        tmp.write_text(json.dumps(results, indent=1, default=float))
    if args.doc:
        write_doc(results, args.doc)


def _batch_only(args, source) -> int:
    """``bench --batch``: the batch table alone; merged into an existing ``--json``'s figures."""
    sheet = args.doc.with_name(args.doc.stem + "_contact_sheet.png") if args.doc else None
    b = run_batch_bench(source, log=lambda m: print(m, file=sys.stderr), sheet=sheet)
    print(format_table(*batch_table(b)))
    _merge_figures(args, lambda results: results.update(batch=b))
    return 0


def _writing_only(args, source) -> int:
    """``bench --writing``: the writing table alone; merged into the scaling entries of an existing ``--json``."""
    entries = run_writing(source, log=lambda m: print(m, file=sys.stderr))
    print(format_table(*writing_table(entries)))

    def update(results):
        by_name = {s["name"]: s for s in results.get("scaling", [])}
        for e in entries:
            by_name.setdefault(e["name"], {"name": e["name"], "n_vertices": e["n_vertices"], "seconds": {},
                                           "memory_mb": {}})["writing"] = e["writing"]
        results["scaling"] = list(by_name.values())

    _merge_figures(args, update)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
