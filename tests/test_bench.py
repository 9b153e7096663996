"""The benchmark runs (the CI smoke test), reports unbuilt stages as absent, and writes its page."""

import json

import numpy as np
import pytest

import facexfer
from facexfer import bench, metrics
from facexfer.cli import main


def test_suite_covers_every_variation():
    specs = bench.suite()
    assert len(specs) >= 30 and len({s.name for s in specs}) == len(specs)
    assert max(s.sigma for s in specs) == 2.5  # issue #22: beyond the ordinary identity weights
    strong = [s for s in specs if s.sigma >= 2.0]
    assert {s.remesh for s in strong} == {"none", "retriangulate"} and len(strong) >= 8
    assert max(s.warp for s in specs) == 0.3 and any(s.caricature for s in specs)
    assert {s.remesh for s in specs} == {"none", "decimate", "subdivide", "retriangulate"}
    assert {s.unit for s in specs} == {"mm", "cm", "m"} and {s.region for s in specs} == {"skin", "face"}
    assert max(s.rotation_deg for s in specs) == 45.0
    assert any(s.noise for s in specs) and any(s.holes for s in specs) and any(s.ragged for s in specs)
    assert any(s.anisotropy != (1.0, 1.0, 1.0) for s in specs)
    assert len(bench.quick_suite()) == 5 and len(bench.scaling_suite()) == 5
    assert set(bench.PEER_SUBSET) <= {s.name for s in specs}


def test_quick_bench_smoke(ict_dir, tmp_path, capsys):
    out = tmp_path / "bench.json"
    # two of the quick suite's five (a plain head, and one turned, in metres): every table, in half the time
    assert main(["bench", "--quick", "--only", "mild-0,rotated-0", "--ict-dir", str(ict_dir), "--json", str(out),
                 "--doc", str(tmp_path / "benchmarks.md")]) == 0
    text = capsys.readouterr().out
    for title in ("Targets", "Landmarks", "Fit", "Fit: what its energy prefers", "Transfer",
                  "Transfer with and without the contacts", "Eyes close and lips meet",
                  "Low confidence against issue #22's bar", "The result's own checks", "Seconds per stage"):
        assert title in text
    results = json.loads(out.read_text())
    recs = results["individuals"]
    assert [r["name"] for r in recs] == ["mild-0", "rotated-0"] and recs[1]["spec"]["unit"] == "m"
    for rec in recs:
        # stages that are not built are "absent", never a number
        for stage, key in (("landmarks", "first_pass"), ("fit", "ours_true_landmarks"), ("transfer", "pipeline")):
            assert rec[stage][key] == "absent" or isinstance(rec[stage][key], dict)
        ideal = rec["landmarks"]["ideal_similarity"]
        assert 0 < ideal["median"] < 0.5 and len(ideal["per_landmark"]) == 20
        assert rec["transfer"]["oracle"]["mean_rel_l2"] < rec["transfer"]["naive"]["mean_rel_l2"]
        assert rec["seconds"]["synth"] > 0
        split = rec["transfer"]["pipeline"]["true_correspondence"]
        assert set(split["rel_l2"]) == set(rec["transfer"]["pipeline"]["rel_l2"]) and 0 < split["mean_rel_l2"] < 1
        assert set(split["functional"]) == set(rec["transfer"]["pipeline"]["functional"])
        # the fit's energy figures: energies of real displacements, and the last step, started from the truth,
        # stays near it (not the aligned generic's error, which is several times larger)
        path = rec["fit"]["path"]
        assert min(path["stretch_truth"], path["stretch_fit"], path["bend_truth"], path["bend_fit"]) > 0
        assert path["restarted_from_truth"]["mean"] < 0.25 * rec["fit"]["similarity_only"]["mean"]
        kept = rec["transfer"]["contacts"]
        assert set(kept) == {"oracle", "pipeline_plain", "pipeline_true_landmarks"}
        assert all(0 < k["mean_rel_l2"] < 1 and "eyelid_ratio_L" in k["functional"] for k in kept.values())
    ref = results["generic"]["functional"]
    assert np.isclose(ref["eyelid_ratio_L"], 0.228, atol=1e-3)
    page = (tmp_path / "benchmarks.md").read_text()
    assert page.startswith("# Benchmarks") and "| row |" in page and "absent" in page
    # the paper's Fig. 5: per-landmark errors of both passes, as a picture beside the page
    from PIL import Image

    assert "](benchmarks_landmarks.png)" in page
    chart = np.asarray(Image.open(tmp_path / "benchmarks_landmarks.png").convert("L"))
    assert chart.shape[0] > 300 and chart.std() > 10  # drawn, not blank


def test_the_transfer_at_the_true_correspondence_is_measured_against_the_truth(ict_dir):
    from facexfer import synth

    src = synth.Source.from_ict(ict_dir)
    ind = synth.make_individual(synth.Spec("s", seed=5, remesh="decimate", vertices=2000), src)
    names = ["jawOpen", "eyeBlink_L"]
    truth = {n: ind.expression_displacement(n) for n in names}
    rest = ind.pose.apply(ind.individual)
    exact = {n: ind.generic_truth_expression(n) - rest for n in names}  # the truth, in the generic's topology
    assert all(e < 1e-12 for e in bench.sampled_at_truth(ind, exact, truth).values())
    # carried exactly, the truth passes the animator's checks as the ICT composition itself does
    carried = bench.carried_at_truth(ind, exact)
    locate = bench._locator(ind, src.generic)
    checks = {k: c for k, c in metrics.FUNCTIONAL_CHECKS.items() if c[0] in names}

    def checked(D):
        return metrics.functional_checks(ind.target.V, lambda n: ind.target.V + D[n], ind.target.F, locate,
                                         ind.w_eye, checks)
    got, want = checked(carried), checked(truth)
    assert set(got) == {"eyelid_ratio_L", "lid_gap_L", "lid_signed_gap_L", "jaw_opening"} and all(np.isclose(got[k], want[k], rtol=1e-9) for k in want)
    assert not np.isclose(checked({n: 0.5 * D for n, D in carried.items()})["eyelid_ratio_L"], want["eyelid_ratio_L"])
    for scale in (0.0, 0.5, 2.0):  # carried linearly: a scaled truth is off by |1 - scale|
        errors = bench.sampled_at_truth(ind, {n: scale * D for n, D in exact.items()}, truth)
        assert np.allclose(list(errors.values()), abs(1 - scale))


def test_lid_centre_errors_are_the_distance_from_the_true_lid_centres(ict_dir):
    from facexfer import synth

    src = synth.Source.from_ict(ict_dir)
    g = src.generic
    ind = synth.make_individual(synth.Spec("s", seed=5, remesh="decimate", vertices=2000), src)
    V = np.where(ind.covered[:, None], ind.generic_positions, 0.0)
    assert bench.lid_centre_errors(V, ind, g) == {"upper": 0.0, "lower": 0.0}
    index = {int(v): i for i, v in enumerate(g.source_index)}
    moved = V.copy()
    moved[index[bench.LID_CENTRES["upper"][0]]] += [0.0, 0.2 * ind.w_eye, 0.0]  # the left upper lid only
    got = bench.lid_centre_errors(moved, ind, g)
    assert np.isclose(got["upper"], 0.1) and got["lower"] == 0.0  # the mean over both eyes
    ind.covered[index[bench.LID_CENTRES["lower"][1]]] = False  # a lid centre the target lacks
    assert bench.lid_centre_errors(V, ind, g) is None


def test_report_rewrites_the_page_from_json(tmp_path):
    results = {"machine": {"python": "3.11", "platform": "test", "processor": "x"}, "date": "2026-01-01",
               "paper": bench.PAPER, "within": 0.08, "peak_rss_mb": 1.0, "scaling": [],
               "generic": {"n_vertices": 3, "w_eye": 1.0,
                           "functional": {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.2, "jaw_opening": 1.4}},
               "individuals": []}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(results))
    assert bench.main(["report", str(path), "--doc", str(tmp_path / "b.md")]) == 0
    assert "Run on 2026-01-01" in (tmp_path / "b.md").read_text()
    # a stored run timed the transfer under the key of the time (it named the count): its column is still shown
    assert bench._stage_key({"deformation transfer (53 expressions)": 0.9}, "deformation transfer") == \
        "deformation transfer (53 expressions)"
    assert bench._stage_key({"deformation transfer": 0.4}, "deformation transfer") == "deformation transfer"


def test_the_functional_bar_counts_each_eye_and_jaw_within_the_band():
    ref = {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.25, "jaw_opening": 1.4}

    def rec(eye_l, eye_r, jaw):
        f = {"eyelid_ratio_L": eye_l, "eyelid_ratio_R": eye_r, "jaw_opening": jaw}
        return {"transfer": {"naive": {"functional": f}, "pipeline": {"functional": f, "true_correspondence": {}}}}
    # 15% band: 0.2 * 1.14 passes, 0.2 * 0.8 fails; 0.25 * 0.86 passes, 0.25 * 1.2 fails; jaw 1.4 * 1.16 fails
    results = {"generic": {"functional": ref},
               "individuals": [rec(0.228, 0.3, 1.4), rec(0.16, 0.215, 1.624), {"transfer": "absent"}]}
    rows = bench._functional_bar(results)
    labels = [label for label, _ in bench.FUNCTIONAL_SOURCES]
    eyes, jaws = (dict(zip(labels, r[1:])) for r in rows)
    assert rows[0][0].startswith("eyelid") and rows[1][0].startswith("jaw")
    assert eyes["naive"] == eyes["pipeline"] == "2 of 4" and jaws["pipeline"] == "1 of 2"
    # a source a record does not have (or has without checks) is absent, not counted as failing
    assert eyes["oracle"] == eyes["pipeline's transfer at the true correspondence"] == "absent"
    assert bench._functional_bar({"generic": {"functional": ref}, "individuals": []}) == []


def test_eyes_close_and_lips_meet_are_counted_by_the_rule_per_row():
    ref = {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.2, "jaw_opening": 1.4, "lid_gap_L": 0.085,
           "lid_gap_R": 0.085, "lip_gap_jawOpen_mouthClose": 0.8}

    def rec(row, lids, lips, error, off=None):
        (gl, sl), (gr, sr) = lids
        f = {"lid_gap_L": gl, "lid_signed_gap_L": sl, "lid_gap_R": gr, "lid_signed_gap_R": sr,
             "lip_gap_jawOpen_mouthClose": lips}
        fit = {} if off is None else {"ours_detected_landmarks": {"lid_centres": {"upper": off[0], "lower": off[1]}},
                                      "ours_true_landmarks": {"lid_centres": None}}
        return {"row": row, "fit": fit, "transfer": {"ict_composition": {"functional": f},
                                                     "oracle": {"functional": f, "mean_rel_l2": 0.1},
                                                     "pipeline": {"functional": f, "mean_rel_l2": error}}}
    # 0.085 + 0.02: 0.104 closes, 0.106 does not; a signed gap of -0.011 is through the lower lid; lips 0.8 + 0.02
    recs = [rec("a", ((0.104, 0.05), (0.106, 0.05)), 0.819, 0.12, (0.01, 0.02)),
            rec("a", ((0.05, -0.011), (0.05, -0.009)), 0.821, 0.13, (0.03, 0.05)),
            rec("b", ((0.2, 0.1), (0.09, 0.0)), 0.5, 0.1)]
    results = {"generic": {"functional": ref}, "individuals": recs}
    rows = {"a": recs[:2], "b": recs[2:]}
    body = bench._meeting_rows(results, rows)
    assert body[0] == ["a", "2 of 4", "2 of 4", "2 of 4", "absent", "1 of 2", "1 of 2", "1 of 2", "absent", "1.25", "1.30",
                       "0.020 / 0.035", "absent"]  # the lid centres' mean offsets; a fit without them is absent
    assert body[1][:4] == ["b", "1 of 2", "1 of 2", "1 of 2"] and body[1][5] == "1 of 1"
    assert body[1][-4:] == ["1.00", "1.00", "absent", "absent"]
    bar = {r[0]: r for r in bench._functional_bar(results)}
    assert bar["eyes close (the lids meet): eyes"][1 + 3] == "3 of 6"  # the pipeline's column
    # figures from before the rule (no lid gaps in the generic's reference): no table, not a failure
    assert bench._meeting_rows({"generic": {"functional": {"eyelid_ratio_L": 0.2}}, "individuals": recs}, rows) == []


def test_the_results_own_checks_are_counted_against_the_truth():
    ref = {"jaw_opening": 1.4, "lid_gap_L": 0.085, "lid_gap_R": 0.085, "lip_gap_jawOpen_mouthClose": 0.8}

    def rec(name, lids, jaw, said):
        f = {"lid_gap_L": lids[0], "lid_signed_gap_L": 0.0, "lid_gap_R": lids[1], "lid_signed_gap_R": 0.0,
             "lip_gap_jawOpen_mouthClose": 0.81, "jaw_opening": jaw}
        return {"name": name, "transfer": {"pipeline": {"functional": f}},
                "quality": {"checks": dict(zip(("eyes_close_L", "eyes_close_R", "jaw_opens", "lips_meet"), said))}}
    # truth: a's eyes close (0.1 <= 0.105) and its jaw is within 15% (1.6 / 1.4 = 1.14); b's left eye stays open
    # (0.2) and its jaw does not (1.1 / 1.4 = 0.79); c's checks were not measured on the result
    recs = [rec("a", (0.1, 0.1), 1.6, (True, False, True, True)),
            rec("b", (0.2, 0.1), 1.1, (True, True, False, False)),
            rec("c", (0.1, 0.1), 1.4, (None, None, None, None))]
    body = bench._self_check_rows({"generic": {"functional": ref}, "individuals": recs})
    assert body == [["eyes close (eyes)", "4", "2", "0", "1", "1", "b L"],
                    ["lips meet (individuals)", "2", "1", "0", "0", "1", ""],
                    ["jaw opens (individuals)", "2", "1", "1", "0", "0", ""]]
    # records from before the result's own checks were kept: no table
    assert bench._self_check_rows({"generic": {"functional": ref}, "individuals": [recs[0], {"name": "d"}]}) == []


def test_the_low_confidence_flag_is_counted_against_the_bar_per_row():
    def rec(name, row, median, within, mean, p95, error, flagged):
        return {"name": name, "row": row, "landmarks": {"refined": {"median": median, "within": within}},
                "fit": {"ours_detected_landmarks": {"mean": mean, "p95": p95}},
                "transfer": {"pipeline": {"mean_rel_l2": error}},
                "confidence": {"low_confidence": flagged, "uneven_stretch": 0.1 if flagged else 0.05}}
    # row a: one meets the bar, one misses its landmark median (5.1%), one misses nothing but its error is
    # 1.6 times the row's median (0.1); row b: p95 of 15.1% missed and flagged, one flagged though meeting it
    recs = [rec("a0", "a", 0.03, 0.9, 0.04, 0.1, 0.1, False), rec("a1", "a", 0.051, 0.9, 0.04, 0.1, 0.1, True),
            rec("a2", "a", 0.03, 0.9, 0.04, 0.1, 0.16, False),
            rec("b0", "b", 0.03, 0.8, 0.06, 0.151, 0.2, True), rec("b1", "b", 0.03, 0.8, 0.06, 0.15, 0.2, True)]
    assert bench.misses_bar(recs[1], 0.1) == ["landmarks_median"] and bench.misses_bar(recs[0], 0.1) == []
    assert bench.misses_bar(recs[2], 0.1) == ["error_over_row_median"]
    body = bench._confidence_rows({"a": recs[:3], "b": recs[3:]})
    assert body[0] == ["a", "3", "2", "1", "1", "0", "0.050-0.100", "a2 (error_over_row_median)"]
    assert body[1] == ["b", "2", "1", "2", "1", "1", "0.100-0.100", ""]
    assert body[2] == ["all rows", "5", "3", "3", "2", "1", "", ""]
    # records from before the flag was measured: no table, not a failure
    assert bench._confidence_rows({"a": [{k: v for k, v in recs[0].items() if k != "confidence"}]}) == []


def test_messy_variants_keep_the_head_first_and_carry_each_defect(ict_generic):
    from facexfer import Mesh
    from facexfer.mesh import fitting_surface

    g = ict_generic
    head = Mesh(10.0 * g.neutral.V, g.neutral.F)
    L, w = 10.0 * g.landmark_positions(), 10.0 * g.w_eye
    variants = bench.messy_variants(head, L, w, [0.0, 1.0, 0.0], list(g.landmark_names))
    assert len(variants) == 13
    n = head.n_vertices
    for defect, (V, F) in variants.items():
        if not defect.startswith("noise"):
            assert np.array_equal(V[:n], head.V), defect  # the head's own vertices first, in their order
        m = Mesh(V, F, tolerant=True)
        said = " ".join(fitting_surface(m)[2])
        expected = {"a face repeating": "1 face repeats a vertex", "7 faces without area": "7 faces have no area",
                    "300 duplicated": "300 faces repeat", "30 faces wound": "30 faces are wound",
                    "5 non-manifold": "5 non-manifold edges", "a UV seam": "vertices repeat another's position"}
        for start, words in expected.items():
            if defect.startswith(start):
                assert words in said, (defect, said)
    V, F = variants["a stand under the head (a box)"]
    assert V[n:, 1].max() < head.V[:, 1].min()  # below the head
    V, F = variants["two eyeballs (closed parts)"]
    centre = V[n:].mean(axis=0)
    assert np.linalg.norm(centre - L[[4, 5, 6, 7]].mean(axis=0)) < 0.6 * w  # between the eyes, behind the lids
    holes = next(k for k in variants if k.startswith("60 small holes"))
    assert 60 <= len(head.F) - len(variants[holes][1]) < 0.05 * len(head.F)


def test_a_messy_real_head_gives_a_result_with_its_vertices_and_faces(ict_generic, tmp_path):
    from facexfer import Mesh, write_mesh

    g = ict_generic
    path = write_mesh(Mesh(10.0 * g.neutral.V, g.neutral.F), tmp_path / "head.ply")
    recs = bench.run_messy(path, g, log=lambda m: None, defects=("7 faces without area", "a UV seam"))
    assert [r["defect"][:5] for r in recs] == ["7 fac", "a UV "]
    for r in recs:
        assert r["status"] == "result" and r["finite"] and r["unchanged"] and not r["low_confidence"]
        assert r["landmarks_vs_clean"] < 0.01 and r["motion_vs_clean"]["mouth"] < 0.02, r
    results = {"individuals": [], "scaling": [], "messy": recs,
               "generic": {"functional": {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.2, "jaw_opening": 1.4}}}
    title, header, body = next(t for t in bench.tables(results) if t[0].startswith("Real heads with each defect"))
    assert [row[2] for row in body] == ["result", "result"] and body[1][4] == "yes"


def test_the_whole_job_is_measured_in_a_process_of_its_own(ict_generic, ict_dir, tmp_path):
    import pytest

    from facexfer import Mesh, synth
    from conftest import grid_mesh

    ind = synth.make_individual(synth.Spec("p", seed=3, remesh="decimate", vertices=2000), synth.Source.from_ict(ict_dir))
    npz = ict_generic.save(tmp_path / "generic.npz")
    fig = bench.measure_process(npz, ind.target, tmp_path)
    assert fig["wall_seconds"] > fig["pipeline_seconds"] > 0
    assert 100 < fig["peak_rss_mb"] < 4000  # the child's own peak, in MB
    V, F = grid_mesh(6, 5)
    with pytest.raises(RuntimeError, match="facexfer transfer failed in the benchmark.*far too few"):
        bench.measure_process(npz, Mesh(V, F), tmp_path)


def test_writing_is_timed_per_format_and_leaves_nothing(ict_generic, tmp_path):
    from facexfer import Mesh

    g = ict_generic
    small = Mesh(2.0 * g.neutral.V, g.neutral.F)
    seconds = bench.measure_writing(g, small, tmp_path)
    assert [k for k in seconds if not k.endswith("MB")] == list(bench.WRITE_FORMATS) and all(s > 0 for s in seconds.values())
    assert seconds["glb MB"] > 2 * seconds["glb-sparse MB"]  # sparse targets: the moving vertices only
    assert list(tmp_path.iterdir()) == []
    results = {"individuals": [], "generic": {"functional": {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.2,
                                                              "jaw_opening": 1.4}},
               "scaling": [{"name": "s", "n_vertices": 11248, "seconds": {}, "memory_mb": {}, "writing": seconds}]}
    title, header, body = next(t for t in bench.tables(results) if t[0].startswith("Writing the outputs"))
    assert header == ["vertices", "glb", "glb-sparse", "ply", "obj", "obj / glb", "glb MB", "glb-sparse MB"]
    assert body == [["11248"] + [f"{seconds[f]:.2f}" for f in ("glb", "glb-sparse", "ply", "obj")]
                    + [f"{seconds['obj'] / seconds['glb']:.1f}", f"{seconds['glb MB']:.1f}", f"{seconds['glb-sparse MB']:.1f}"]]


def test_a_real_head_is_reported_by_what_can_be_checked_without_truth(ict_generic, tmp_path):
    # the generic itself, turned and in millimetres, stands in for a scan: it must come out lying on
    # itself, unfolded and wholly covered; the folder's other files are not taken for heads
    from facexfer import Mesh, write_mesh
    from facexfer.geometry import rotation_matrix

    g = ict_generic
    heads = tmp_path / "heads"
    heads.mkdir()
    R = rotation_matrix([0.3, 1.0, 0.2], np.radians(35.0))
    path = write_mesh(Mesh(10.0 * g.neutral.V @ R.T, g.neutral.F), heads / "self.ply")
    (heads / "notes.txt").write_text("not a mesh")
    assert bench.find_scans(heads) == [path]
    rec = bench.run_scan(path, g)
    assert rec["name"] == "heads/self.ply" and rec["n_vertices"] == g.neutral.n_vertices
    assert rec["flipped"] == 0 and rec["degenerate_expression_triangles"] == 0 and not rec["low_confidence"]
    assert rec["residual"] < 1e-3 and rec["scan_to_fit"] < 1e-3 and rec["covered_share"] == 1.0
    assert rec["missing_openings"] == []  # the generic has its own openings
    assert rec["seconds"]["pipeline"] >= rec["seconds"]["fit"] > 0
    # cut to a face mask around its landmarks, it still finds them where the whole head has them
    mask = bench.run_scan(path, g, reference=rec)
    assert mask["name"] == "heads/self.ply, face mask (2.5 w_eye)"
    assert 300 < mask["n_vertices"] < 0.5 * g.neutral.n_vertices and mask["flipped"] == 0
    assert mask["landmarks_vs_whole"] < 0.01 and "landmarks_vs_whole" not in rec
    results = {"individuals": [], "scaling": [], "generic": {"functional": {"eyelid_ratio_L": 0.2, "eyelid_ratio_R": 0.2,
                                                                           "jaw_opening": 1.4}}, "scans": [rec, mask]}
    title, header, body = next(t for t in bench.tables(results) if t[0].startswith("Real heads"))
    assert body[0][0] == "heads/self.ply" and body[0][header.index("flipped triangles")] == "0"
    column = header.index("landmarks against the whole head's (median)")
    assert body[0][column] == "" and body[1][column].endswith("%")
    assert body[0][header.index("closed where the generic opens (nearest landmark)")] == ""


def test_a_face_mask_keeps_the_triangles_near_the_landmarks():
    from facexfer import Mesh
    from conftest import grid_mesh

    V, F = grid_mesh(6, 5)
    centre = V.mean(axis=0)
    mask = bench.face_mask(Mesh(V, F), centre[None], w_eye=1.0, radius=0.3)
    inside = np.linalg.norm(V - centre, axis=1) < 0.3
    kept = F[inside[F].all(axis=1)]
    assert mask.n_faces == len(kept) > 0
    assert np.allclose(np.sort(mask.V[mask.F].reshape(-1, 3), axis=0), np.sort(V[kept].reshape(-1, 3), axis=0))
    assert mask.n_vertices == len(np.unique(kept))


def test_the_batch_benchmark_runs_every_engine_and_says_the_rates(ict_dir, tmp_path):
    from facexfer import synth

    pytest.importorskip("distributed")
    source = synth.Source.from_ict(ict_dir)
    b = bench.run_batch_bench(source, log=lambda m: None, heads=2, vertices=3000, sheet=tmp_path / "sheet.png",
                              repeats=1)
    assert [r["label"] for r in b["runs"]] == [label for label, _ in bench.BATCH_RUNS]
    for r in b["runs"]:
        assert r["done"] == 2 and r["heads_per_minute"] == pytest.approx(2 / r["wall_seconds"] * 60)
        assert r["peak_memory_mb"] > 50
    assert b["runs"][0]["rate_vs_1_worker"] == 1.0 and (tmp_path / "sheet.png").is_file()
    title, header, body = bench.batch_table(b)
    assert len(body) == 3 and body[1][7] == f"{b['runs'][1]['rate_vs_1_worker']:.2f}"
    for r in b["runs"]:  # the heads' own span is within the call's wall time
        assert 0 < r["seconds_per_head_started"] <= r["seconds_per_head"]


def test_the_big_scan_row_runs_the_job_in_a_process_of_its_own(ict_dir, scans_dir):
    from facexfer import synth

    scan = sorted((scans_dir / "niosh").glob("*.stl"))[0]
    b = bench.run_big_scan(synth.Source.from_ict(ict_dir), scan, log=lambda m: None, levels=1)
    faces = facexfer.read_mesh(scan).n_faces
    assert b["n_faces"] == 4 * faces and b["wall_seconds"] > b["pipeline_seconds"] > 0 and b["peak_rss_mb"] > 100
    title, header, body = bench.big_table(b)
    assert body[0][2] == str(4 * faces) and title.startswith("A scan of a million faces")


def test_the_complete_head_rows_hold_the_issues_bounds(ict_dir, scans_dir):
    """bench --complete on a quick individual and a real head: the generic's topology exactly, rigid parts rigid,
    lids clear of the eyeballs, teeth behind the lips, jawOpen unstretched."""
    from facexfer import synth

    source = synth.Source.from_ict(ict_dir)
    scan = sorted((scans_dir / "niosh").glob("*.stl"))[:1]
    rows = bench.run_complete(source, bench.quick_suite()[:1], scan, log=lambda m: None)
    assert [r["name"] for r in rows] == [bench.quick_suite()[0].name, f"niosh/{scan[0].name}"]
    for r in rows:
        assert r["exact_topology"] and r["rigid_residual"] <= 1e-3 and r["lid_excess"] <= 0.01 + 1e-9
        assert r["teeth_behind_lips"] > 0 and r["jaw_stretch"] <= 3.0
    title, header, body = bench.complete_table(rows)
    assert len(body) == 3 and body[-1][0] == "worst of all" and body[0][1] == "yes"


def test_a_full_run_keeps_the_partial_runs_figures():
    previous = {"batch": {"runs": [1]}, "complete": [{"name": "x"}], "individuals": [{"name": "old"}],
                "messy": [{"scan": "s", "defect": "d"}],
                "scaling": [{"name": "scale-3k", "writing": {"glb": 1.0}}, {"name": "gone", "writing": {}}]}
    new = {"individuals": [{"name": "new"}], "scaling": [{"name": "scale-3k", "seconds": {}}, {"name": "scale-11k"}],
           "complete": [{"name": "measured again"}]}
    got = bench.carry_partial(previous, new)
    assert got["batch"] == {"runs": [1]} and got["complete"] == [{"name": "measured again"}] and "big_scan" not in got
    assert got["messy"] == [{"scan": "s", "defect": "d"}]
    assert got["individuals"] == [{"name": "new"}]
    assert got["scaling"] == [{"name": "scale-3k", "seconds": {}, "writing": {"glb": 1.0}}, {"name": "scale-11k"}]
    assert "writing" not in new["scaling"][0]  # the run's own figures are not changed in place
