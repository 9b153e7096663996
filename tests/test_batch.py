"""Many heads: every good head written, every bad one reported with its reason, nothing half written, on the
local pool, in this process, on a Dask LocalCluster and through a scheduler the test starts; a second run
skips, --force redoes; a worker killed mid-head is retried once, then reported; Ctrl-C keeps what finished."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import facexfer
from facexfer import batch
from facexfer.batch import collect, contact_sheet, read_report, run_batch, summary_table
from facexfer.cli import main

EXPRESSIONS = ["jawOpen", "eyeBlink_L", "mouthClose"]


@pytest.fixture(scope="module")
def generic_file(ict_generic, tmp_path_factory):
    path = tmp_path_factory.mktemp("generic") / "generic.npz"
    ict_generic.save(path)
    return path


@pytest.fixture(scope="module")
def heads(ict_generic, tmp_path_factory):
    """Three heads (the generic's mesh, reshaped: the same tessellation, so they run fast), one in a
    subfolder, and a file no mesh reader takes."""
    root = tmp_path_factory.mktemp("heads")
    (root / "more").mkdir()
    V = ict_generic.neutral.V
    for i, (scale, where) in enumerate([((1.03, 0.98, 1.0), "a.ply"), ((0.97, 1.02, 1.01), "more/b.ply"),
                                        ((1.0, 1.04, 0.97), "c.ply")]):
        facexfer.write_mesh(facexfer.Mesh(V * scale * 10.0, ict_generic.neutral.F), root / where)
    (root / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    return root


def _names(report, status):
    return sorted(r["name"] for r in report.records if r["status"] == status)


def _no_half_files(out: Path):
    leftovers = [p for p in out.rglob(".*.tmp*")] + list((out / batch.STATE / "running").glob("*.json"))
    assert leftovers == [], leftovers


def test_collect_folders_files_and_manifests(heads, tmp_path):
    got = collect([heads])
    assert sorted(h.name for h in got) == ["a", "b", "broken", "c"]
    assert {h.name: h.path for h in got}["b"] == heads / "more" / "b.ply"
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    for d in ("x", "y"):
        (tmp_path / d / "head.ply").write_bytes((heads / "a.ply").read_bytes())
    (tmp_path / "x" / "rejected.ply").write_bytes(b"")  # a stem that is one of the batch's own folders
    (tmp_path / "x" / "mr.smith.obj.gz").write_bytes(b"")
    same = collect([tmp_path / "x", tmp_path / "y"])
    assert sorted(h.name for h in same) == ["mr.smith", "rejected_head", "x__head", "y__head"]
    lm = {"eye_outer_r": [0, 0, 0]}
    (tmp_path / "lm.json").write_text(json.dumps(lm))
    (tmp_path / "m.csv").write_text(f"path,name,expressions,landmarks\n{heads / 'a.ply'},first,\"jawOpen, eyeBlink_L\","
                                    f"lm.json\nx/head.ply,,,\n")
    got = collect([tmp_path / "m.csv"])
    assert [h.name for h in got] == ["first", "head"] and got[0].expressions == ["jawOpen", "eyeBlink_L"]
    assert got[0].landmarks == {"names": ["eye_outer_r"], "positions": [[0, 0, 0]]} and got[1].path == tmp_path / "x" / "head.ply"
    (tmp_path / "m.json").write_text(json.dumps([{"path": "x/head.ply", "expressions": ["jawOpen"]}]))
    assert collect([tmp_path / "m.json"])[0].expressions == ["jawOpen"]
    # one path, not a list: that path (not its characters); a folder skipped (a batch's OUT inside an input)
    assert [h.name for h in collect(str(tmp_path / "y"))] == [h.name for h in collect(tmp_path / "y")] == ["head"]
    assert sorted(h.name for h in collect(tmp_path, skip=tmp_path / "x")) == ["head"]
    # a file given twice, or in a folder given as well, is one head (its name had been made from the folders up
    # to the root, '/__tmp__...', and its folder written there, outside OUT)
    assert [h.name for h in collect([tmp_path / "y" / "head.ply", tmp_path / "y" / "head.ply"])] == ["head"]
    assert [h.name for h in collect([tmp_path / "y", tmp_path / "y" / "head.ply"])] == ["head"]
    # one folder, one stem, two formats: told apart by the format
    (tmp_path / "z").mkdir()
    for name in ("head.ply", "head.obj.gz"):
        (tmp_path / "z" / name).write_bytes(b"")
    assert sorted(h.name for h in collect(tmp_path / "z")) == ["head_obj_gz", "head_ply"]
    # a folder facexfer wrote holds outputs, not heads: a result inside an input folder is not collected
    (tmp_path / "y" / "result").mkdir()
    (tmp_path / "y" / "result" / ".facexfer-output").write_text("")
    (tmp_path / "y" / "result" / "jawOpen.ply").write_bytes((heads / "a.ply").read_bytes())
    assert [h.name for h in collect(tmp_path / "y")] == ["head"]


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file or folder"), ("empty_folder", "no heads found"), ("no_path", "line 2: has no path"),
    ("not_a_file", "is not a file"), ("twice", "name 'h' is also line 2's"), ("text", "not a mesh file"),
    ("no_path_column", "a CSV manifest has a 'path' column; its columns are 'file', 'name'"),
    ("up", "line 2: name 'x/../../escaped' is not a folder name"), ("parent", r"line 2: name '\.\.' is not a folder name"),
    ("absolute", "entry 1: name '/evil' is not a folder name"), ("number", "entry 1: name 3 is not a folder name"),
    # an option under a name facexfer does not know would be lost without a word
    ("unknown_column", "unknown columns 'Name', 'expression'; a manifest's columns are path, name, expressions, "
                       "landmarks"),
    ("extra_cell", "line 2: has 1 more cell than the header"),
    ("unknown_key", "entry 1: unknown key 'expresions' \\(a head's are path, name, expressions, landmarks\\)"),
    # pandas' unnamed index column is no column; a misspelt one beside it still is
    ("pandas", r"unknown column 'expresions'; a manifest's columns"),
    # every row's problem at once, by its line in the file (a blank line counted)
    ("several", r"m.csv: 2 rows to mend before the batch runs:\n  line 3: .*nope.ply is not a file\n  line 6: "
                r"has no path"),
])
def test_collect_errors(tmp_path, heads, case, message):
    (tmp_path / "empty").mkdir()
    make = {"missing": lambda: tmp_path / "nope.ply", "empty_folder": lambda: tmp_path / "empty",
            "no_path": lambda: _write(tmp_path / "m.csv", "path,name\n,h\n"),
            "not_a_file": lambda: _write(tmp_path / "m.csv", "path\nnope.ply\n"),
            "twice": lambda: _write(tmp_path / "m.csv", f"path,name\n{heads / 'a.ply'},h\n{heads / 'c.ply'},h\n"),
            "text": lambda: _write(tmp_path / "notes.txt", "hello"),
            "no_path_column": lambda: _write(tmp_path / "m.csv", f"file,name\n{heads / 'a.ply'},h\n"),
            "up": lambda: _write(tmp_path / "m.csv", f"path,name\n{heads / 'a.ply'},x/../../escaped\n"),
            "parent": lambda: _write(tmp_path / "m.csv", f"path,name\n{heads / 'a.ply'},..\n"),
            "absolute": lambda: _write(tmp_path / "m.json", json.dumps([{"path": str(heads / "a.ply"), "name": "/evil"}])),
            "number": lambda: _write(tmp_path / "m.json", json.dumps([{"path": str(heads / "a.ply"), "name": 3}])),
            "unknown_column": lambda: _write(tmp_path / "m.csv", f"path,Name,expression\n{heads / 'a.ply'},Z1,jawOpen\n"),
            "extra_cell": lambda: _write(tmp_path / "m.csv", f"path,name\n{heads / 'a.ply'},h,x\n"),
            "unknown_key": lambda: _write(tmp_path / "m.json", json.dumps([{"path": str(heads / "a.ply"),
                                                                             "expresions": ["jawOpen"]}])),
            "pandas": lambda: _write(tmp_path / "m.csv", f",path,expresions\n0,{heads / 'a.ply'},jawOpen\n"),
            "several": lambda: _write(tmp_path / "m.csv", f"path\n{heads / 'a.ply'}\nnope.ply\n{heads / 'c.ply'}\n"
                                                          f"\n\"\"\n")}
    with pytest.raises(facexfer.FacexferError, match=message):
        collect([make[case]()])


def _write(path, text):
    path.write_text(text)
    return path


def test_local_pool_a_refusal_a_worker_killed_twice_a_second_run_and_force(generic_file, heads, tmp_path):
    out = tmp_path / "out"
    kills = []

    def killer():  # kill the worker that runs head "c", each time it starts it (twice)
        claim = out / batch.STATE / "running" / "c.json"
        seen = set()
        deadline = time.time() + 240
        while len(kills) < 2 and time.time() < deadline:
            try:
                pid = json.loads(claim.read_text())["pid"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.005)
                continue
            if pid not in seen:
                seen.add(pid)
                os.kill(pid, signal.SIGKILL)
                kills.append(pid)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    report = run_batch(generic_file, [heads], out, workers=2, expressions=EXPRESSIONS)
    t.join(timeout=5)
    assert len(kills) == 2
    assert _names(report, "done") == ["a", "b"] and _names(report, "refused") == ["broken"]
    assert _names(report, "failed") == ["c"]
    rec = {r["name"]: r for r in report.records}
    assert "died twice" in rec["c"]["message"] and rec["c"]["attempts"] == 2
    assert "refers to vertex 2" in rec["broken"]["message"]
    assert not (out / "c").exists() and not (out / "broken").exists()
    _no_half_files(out)
    for name in ("a", "b"):  # each as `facexfer transfer` writes it
        back = facexfer.gltf.read_glb(out / name / "expressions.glb")
        assert sorted(back["targets"]) == sorted(EXPRESSIONS) and (out / name / "result.npz").is_file()
    assert [r["name"] for r in read_report(out)] == [r["name"] for r in report.records]
    csv_lines = (out / "report.csv").read_text().splitlines()
    assert csv_lines[0].startswith("name,input,status,skipped") and len(csv_lines) == 5
    # again: the done and refused heads are skipped, the failed one is run (and now finishes)
    mtime = (out / "a" / "expressions.glb").stat().st_mtime_ns
    again = run_batch(generic_file, [heads], out, workers=2, expressions=EXPRESSIONS)
    skipped = sorted(r["name"] for r in again.records if r["skipped"])
    assert skipped == ["a", "b", "broken"] and _names(again, "done") == ["a", "b", "c"]
    assert (out / "a" / "expressions.glb").stat().st_mtime_ns == mtime
    third = run_batch(generic_file, [heads], out, workers=2, expressions=EXPRESSIONS)
    assert all(r["skipped"] for r in third.records)
    # another option is another result: redone; --force redoes all
    other = run_batch(generic_file, [heads], out, workers=2, expressions=["jawOpen"])
    assert not any(r["skipped"] for r in other.records if r["status"] == "done")
    forced = run_batch(generic_file, [heads], out, workers=2, expressions=["jawOpen"], force=True)
    assert not any(r["skipped"] for r in forced.records)
    _no_half_files(out)


def test_in_process_a_head_that_raises_inside_the_fit(generic_file, heads, tmp_path, monkeypatch):
    import facexfer.pipeline as pipeline

    real = pipeline.fit

    def fit(generic, target, landmarks, **kw):
        if target.n_vertices and abs(target.V[:, 1].max() - target.V[:, 1].min()) > 1.035 * _height(generic) * 10:
            raise RuntimeError("a bug in the fit")  # head c only: the tallest
        return real(generic, target, landmarks, **kw)

    monkeypatch.setattr(pipeline, "fit", fit)
    out = tmp_path / "out"
    report = run_batch(generic_file, [heads], out, workers=0, expressions=EXPRESSIONS)
    rec = {r["name"]: r for r in report.records}
    assert rec["c"]["status"] == "failed" and "RuntimeError: a bug in the fit (at test_batch.py:" in rec["c"]["message"]
    assert _names(report, "done") == ["a", "b"] and not (out / "c").exists()
    _no_half_files(out)


def test_a_batch_stopped_by_sigterm_says_terminated_as_transfer_does(generic_file, heads, tmp_path, monkeypatch):
    # the command line's SIGTERM is a KeyboardInterrupt of its own: the batch raised a plain one again, and said
    # 'interrupted', exit 130, where transfer says 'terminated', exit 143
    from facexfer import cli

    def terminated(*a):
        raise cli._Terminated

    monkeypatch.setattr(batch, "run_head", terminated)
    with pytest.raises(cli._Terminated):
        run_batch(generic_file, [heads / "a.ply"], tmp_path / "out", workers=0)
    assert [r["status"] for r in read_report(tmp_path / "out")] == ["not run"]


def _height(generic):
    return generic.neutral.V[:, 1].max() - generic.neutral.V[:, 1].min()


@pytest.fixture(scope="module")
def held_out(ict_dir, ict_generic, tmp_path_factory):
    """An individual of the ICT identity modes, re-triangulated: one whose lids, by the report's rule, do not
    close (the benchmark's moderate-1, whose eyes stay open even with the contacts: issue #22)."""
    from facexfer import ict, synth

    source = synth.Source(ict_generic, ict.load_identity_modes(ict_dir))
    ind = synth.make_individual(synth.Spec("h", seed=201, sigma=1.3, remesh="retriangulate", vertices=8000,
                                           unit="mm"), source)
    path = tmp_path_factory.mktemp("held_out") / "held.ply"
    facexfer.write_mesh(ind.target, path)
    return path


def test_quality_gate_keeps_rejected_heads_apart(generic_file, held_out, tmp_path):
    out = tmp_path / "out"
    report = run_batch(generic_file, [held_out], out, workers=0, expressions=EXPRESSIONS + ["eyeBlink_R"],
                       min_quality=1.0)
    rec = report.records[0]
    assert rec["failed_checks"], rec["checks"]  # the eyes, by the rule the issue sets
    assert rec["status"] == "rejected" and "below 1" in rec["message"]
    assert (out / "rejected" / "held" / "expressions.glb").is_file() and not (out / "held").exists()
    accepted = run_batch(generic_file, [held_out], out, workers=0, expressions=EXPRESSIONS + ["eyeBlink_R"])
    assert accepted.records[0]["status"] == "done" and (out / "held").is_dir()
    assert not (out / "rejected" / "held").exists()  # one place for a head
    # the gate decides where a result goes, not what it is: gated again, not made again
    assert accepted.records[0]["skipped"] and accepted.records[0]["finished"] == rec["finished"]
    again = run_batch(generic_file, [held_out], out, workers=0, expressions=EXPRESSIONS + ["eyeBlink_R"],
                      min_quality=1.0)
    assert again.records[0]["skipped"] and again.records[0]["status"] == "rejected"
    assert (out / "rejected" / "held" / "expressions.glb").is_file() and not (out / "held").exists()


def test_report_table_and_contact_sheet(generic_file, heads, tmp_path):
    from PIL import Image

    out = tmp_path / "out"
    run_batch(generic_file, [heads], out, workers=0, expressions=EXPRESSIONS)
    table = summary_table(read_report(out))
    assert "broken" in table and "refused" in table and "3 done" in table
    sheet = contact_sheet(out, size=96)
    img = np.asarray(Image.open(sheet).convert("L"), dtype=float)
    rows = len(read_report(out))
    assert img.shape == ((96 + 34) * rows, 96 * 3)
    for r in range(rows):  # each cell differs from a blank one: a face, or the grey of a head without one
        for c in range(3):
            cell = img[r * 130:r * 130 + 96, c * 96:(c + 1) * 96]
            assert np.abs(cell - 255).mean() > 5, (r, c)
    assert main(["report", str(out), "--sheet", str(tmp_path / "sheet.png")]) == 0
    assert (tmp_path / "sheet.png").is_file()


def test_a_batch_checks_its_options_and_its_output_folder_before_any_head(generic_file, heads, tmp_path, monkeypatch):
    """Output options save() would refuse, and an output folder that cannot be written, refused before any head
    runs (not once per head after its fit); a run that fails before any head leaves no folder."""
    ran = []
    monkeypatch.setattr(batch, "run_head", lambda *a: ran.append(a))
    for options, message in (({"format": "fbx"}, "unknown output format 'fbx'"),
                             ({"names": "apple"}, "unknown expression naming 'apple'"),
                             ({"unit": "ft"}, "unknown unit 'ft'"), ({"topology": "mesh"}, "unknown topology 'mesh'")):
        with pytest.raises(facexfer.FacexferError, match=message):
            run_batch(generic_file, [heads / "a.ply"], tmp_path / "out", workers=0, **options)
    # a folder nobody may write in, root included (sysfs), as a read-only mount would be
    with pytest.raises(facexfer.FacexferError, match=r"/sys/facexfer-out/report.json: cannot be written"):
        run_batch(generic_file, [heads / "a.ply"], "/sys/facexfer-out", workers=0)
    with pytest.raises(facexfer.FacexferError, match="cannot reach a Dask scheduler"):
        pytest.importorskip("distributed")
        run_batch(generic_file, [heads / "a.ply"], tmp_path / "out", scheduler="tcp://127.0.0.1:1")
    with pytest.raises(facexfer.FacexferError, match="--scheduler bogus: not a scheduler address .*; expected "
                                                     "tcp://HOST:PORT, or local"):
        run_batch(generic_file, [heads / "a.ply"], tmp_path / "out", scheduler="bogus")  # was Dask's ValueError
    # a slip in the batch's expressions is said once, not as every head refused
    with pytest.raises(facexfer.FacexferError, match=r"unknown expression 'jawopen' \(did you mean 'jawOpen'\?\)"):
        run_batch(generic_file, [heads / "a.ply"], tmp_path / "out", workers=0, expressions=["jawopen"])
    assert ran == [] and not (tmp_path / "out").exists()


def test_a_batch_whose_output_is_inside_its_input_folder_runs_again(generic_file, heads, tmp_path):
    """OUT inside an input folder: its outputs are not taken for heads, so the second run skips."""
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "a.ply").write_bytes((heads / "a.ply").read_bytes())
    first = run_batch(generic_file, [inputs], inputs / "out", workers=0, expressions=["jawOpen"], format="obj")
    again = run_batch(generic_file, [inputs], inputs / "out", workers=0, expressions=["jawOpen"], format="obj")
    assert [r["name"] for r in first.records] == [r["name"] for r in again.records] == ["a"]
    assert first.records[0]["status"] == "done" and again.records[0]["skipped"]


def test_a_script_without_a_main_guard_runs_its_batch_once(generic_file, heads, tmp_path):
    """The workers are fresh interpreters that import facexfer, not the caller's script: a script that calls
    run_batch at its top level (no ``if __name__ == "__main__":``) runs it once, and its heads are done."""
    ran = tmp_path / "ran.txt"
    script = tmp_path / "my_batch.py"
    script.write_text(f"from facexfer.batch import run_batch\n"
                      f"with open({str(ran)!r}, 'a') as f:\n    f.write('top\\n')\n"
                      f"report = run_batch({str(generic_file)!r}, [{str(heads / 'a.ply')!r}, {str(heads / 'broken.obj')!r}], "
                      f"{str(tmp_path / 'out')!r}, workers=2, expressions=['jawOpen'])\n"
                      f"print(report.summary())\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert ran.read_text() == "top\n"  # the script's top level ran in this process only
    recs = {r["name"]: r["status"] for r in read_report(tmp_path / "out")}
    assert recs == {"a": "done", "broken": "refused"}
    assert (tmp_path / "out" / "a" / "expressions.glb").is_file()


def test_a_script_without_a_main_guard_is_told_what_dask_needs(generic_file, heads, tmp_path):
    """Dask starts a LocalCluster's workers with multiprocessing's spawn, which runs the calling script again:
    without the guard, the batch ends with facexfer's error naming it (in the workers and in the script),
    not Dask's 'Nanny failed to start' alone."""
    pytest.importorskip("distributed")
    script = tmp_path / "my_dask_batch.py"
    script.write_text(f"from facexfer.batch import run_batch\n"
                      f"run_batch({str(generic_file)!r}, [{str(heads / 'a.ply')!r}], {str(tmp_path / 'out')!r}, "
                      f"workers=1, scheduler='local', expressions=['jawOpen'])\n")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("facexfer.errors.FacexferError: --scheduler local: Dask's LocalCluster did not start")
    assert 'if __name__ == "__main__":' in last
    assert "run_batch was called while this process was being started as a worker" in proc.stderr
    with pytest.raises(facexfer.FacexferError, match="being started as a worker"):  # the workers' side, here
        import multiprocessing as mp

        me = mp.current_process()
        me._inheriting = True
        try:
            run_batch(generic_file, [heads / "a.ply"], tmp_path / "never")
        finally:
            del me._inheriting
    assert not (tmp_path / "never").exists()


def test_batch_refuses_what_it_cannot_do(generic_file, heads, tmp_path, monkeypatch):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "mine.txt").write_text("keep me")
    with pytest.raises(facexfer.FacexferError, match="holds files a facexfer batch did not write"):
        run_batch(generic_file, [heads], tmp_path / "busy")
    with pytest.raises(facexfer.FacexferError, match="no such generic model file"):
        run_batch(tmp_path / "nope.npz", [heads], tmp_path / "out")
    (tmp_path / "earlier" / batch.STATE).mkdir(parents=True)  # an earlier batch's folder, a head put inside it
    (tmp_path / "earlier" / "x.ply").write_bytes((heads / "a.ply").read_bytes())
    with pytest.raises(facexfer.FacexferError, match="holds the input"):
        run_batch(generic_file, [tmp_path / "earlier" / "x.ply"], tmp_path / "earlier")
    with pytest.raises(facexfer.FacexferError, match="from 0 to 1"):
        run_batch(generic_file, [heads], tmp_path / "out", min_quality=2)
    with pytest.raises(facexfer.FacexferError, match="not a facexfer batch folder"):
        read_report(tmp_path / "busy")
    (tmp_path / "edited").mkdir()
    (tmp_path / "edited" / "report.json").write_text('[{"name": "a"}]')  # a record without its status
    with pytest.raises(facexfer.FacexferError, match=r"report.json: head 1 is not a batch record"):
        read_report(tmp_path / "edited")
    for sheet in ("sheet.jpg", "."):  # a PNG is written: not into a .jpg, not as a folder
        with pytest.raises(facexfer.FacexferError, match="the contact sheet is a PNG file"):
            batch.contact_sheet(tmp_path / "edited", tmp_path / sheet)
    import builtins

    real_import = builtins.__import__

    def no_dask(name, *args, **kwargs):
        if name == "dask" or name.startswith(("dask.", "distributed")):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    with pytest.raises(facexfer.FacexferError, match=r"pip install 'facexfer\[dask\]'"):
        run_batch(generic_file, [heads / "a.ply"], tmp_path / "out2", scheduler="local")


def test_on_a_dask_local_cluster(generic_file, heads, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    report = run_batch(generic_file, [heads], out, workers=2, scheduler="local", expressions=EXPRESSIONS)
    assert _names(report, "done") == ["a", "b", "c"] and _names(report, "refused") == ["broken"]
    assert len({r["worker"] for r in report.records}) >= 1
    _no_half_files(out)
    again = run_batch(generic_file, [heads], out, workers=2, scheduler="local", expressions=EXPRESSIONS)
    assert all(r["skipped"] for r in again.records)


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_through_a_scheduler_the_test_starts_with_a_worker_killed(generic_file, heads, tmp_path):
    pytest.importorskip("distributed")
    port = _free_port()
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1", "OMP_NUM_THREADS": "1"}
    bindir = Path(sys.executable).parent
    scheduler = subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([str(bindir / "dask"), "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2",
                               "--nthreads", "1", "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    out = tmp_path / "out"
    killed = []

    def killer():  # once: the scheduler gives the head to another worker
        claim = out / batch.STATE / "running" / "b.json"
        deadline = time.time() + 240
        while not killed and time.time() < deadline:
            try:
                pid = json.loads(claim.read_text())["pid"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.005)
                continue
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    try:
        t = threading.Thread(target=killer, daemon=True)
        t.start()
        code = main(["batch", str(generic_file), str(heads), "-o", str(out), "--scheduler", f"tcp://127.0.0.1:{port}",
                     "--expressions", ",".join(EXPRESSIONS)])
        t.join(timeout=5)
    finally:
        worker.terminate()
        scheduler.terminate()
        worker.wait(timeout=30)
        scheduler.wait(timeout=30)
    assert code == 3  # a refused head in the batch
    recs = {r["name"]: r for r in read_report(out)}
    assert killed and recs["b"]["status"] == "done"  # killed once, done on the second try
    assert sorted(n for n, r in recs.items() if r["status"] == "done") == ["a", "b", "c"]
    _no_half_files(out)


def test_ctrl_c_keeps_finished_heads_and_leaves_no_partial_folder(generic_file, heads, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "facexfer", "batch", str(generic_file), str(heads), "-o", str(out),
                             "--workers", "1", "--expressions", ",".join(EXPRESSIONS)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    heads_dir = out / batch.STATE / "heads"
    while time.time() < deadline and proc.poll() is None:  # once one head is done and another is running
        # the records are written atomically: a name starting with "." is one still being written
        done = [p for p in heads_dir.glob("[!.]*.json")] if heads_dir.is_dir() else []
        running = list((out / batch.STATE / "running").glob("[!.]*.json")) if (out / batch.STATE).is_dir() else []
        if any(json.loads(p.read_text()).get("status") == "done" for p in done) and running:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    finished = [r for r in read_report(out) if r["status"] == "done"]
    assert finished and all((out / r["name"] / "expressions.glb").is_file() for r in finished)
    # every head is in the report: those the stopped run did not finish as not run (a script sees it was cut short)
    status = {r["name"]: r["status"] for r in read_report(out)}
    assert sorted(status) == ["a", "b", "broken", "c"] and "not run" in status.values()
    assert all(not (out / n).exists() for n, s in status.items() if s == "not run")
    _no_half_files(out)


def test_what_a_heads_outputs_leave_out_is_in_the_report(ict_generic, generic_file, tmp_path):
    # an OBJ head with texture coordinates and normals, written as STL: the report says what STL leaves out
    from facexfer.mesh import vertex_normals

    V, F = ict_generic.neutral.V * 10.0, ict_generic.neutral.F
    N = vertex_normals(V, F)
    head = tmp_path / "heads" / "tex.obj"
    head.parent.mkdir()
    head.write_text("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V.tolist()) +
                    "".join(f"vt {x!r} {y!r}\n" for x, y, _ in V.tolist()) +
                    "".join(f"vn {x!r} {y!r} {z!r}\n" for x, y, z in N.tolist()) +
                    "".join("f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in f) + "\n" for f in F.tolist()))
    out = tmp_path / "out"
    report = run_batch(generic_file, [head.parent], out, workers=0, expressions=["jawOpen"], format="stl")
    rec = report.records[0]
    assert rec["status"] == "done"
    assert rec["output_notes"] == ["STL holds positions and faces only: the STL outputs leave out its texture "
                                   "coordinates and normals, which expressions.glb carries"]
    assert read_report(out)[0]["output_notes"] == rec["output_notes"]
    csv_text = (out / "report.csv").read_text()
    assert "output_notes" in csv_text.splitlines()[0] and "STL holds positions and faces only" in csv_text


def test_a_head_stopped_mid_write_leaves_nothing_behind(tmp_path):
    # a worker stopped (terminated) inside a write leaves its temporary files: the batch removes them, and
    # only them, also for a head whose name is a glob pattern
    out = tmp_path / "out"
    state = out / batch.STATE
    (state / "heads").mkdir(parents=True)
    (state / "running").mkdir()
    for name in ("h[1]", "other"):
        (out / f".{name}.abc123.tmp").mkdir()  # its output folder, in flight
        (state / "heads" / f".{name}.json.x1y2.tmp.json").write_text("{")  # its record, half written
        (state / "running" / f"{name}.json").write_text("{}")  # its claim
    (state / "heads" / "h1.json").write_text("{}")  # another head's finished record
    batch._clean_in_flight(out, ["h[1]"])
    assert sorted(p.name for p in out.iterdir()) == [".facexfer-batch", ".other.abc123.tmp"]
    assert sorted(p.name for p in (state / "heads").iterdir()) == [".other.json.x1y2.tmp.json", "h1.json"]
    assert [p.name for p in (state / "running").iterdir()] == ["other.json"]


def test_a_growing_data_set_keeps_its_names_redoes_what_was_deleted_and_one_run_at_a_time(generic_file, heads,
                                                                                           tmp_path):
    """A data set grown folder by folder: a head keeps the name its first run gave it (a stem shared later renamed
    it, and redid it), a head whose outputs were deleted is redone (it was reported done), the report's input is
    a path that opens from anywhere, each stage's seconds are columns of report.csv, and a second batch into the
    same OUT while one runs is refused (both did every head)."""
    import csv
    import shutil

    for folder in ("x", "y"):
        (tmp_path / folder).mkdir()
        shutil.copy(heads / "a.ply", tmp_path / folder / "scan.ply")
    out = tmp_path / "out"
    first = run_batch(generic_file, [tmp_path / "x"], out, workers=0, expressions=EXPRESSIONS)
    assert _names(first, "done") == ["scan"] and first.records[0]["input"] == str((tmp_path / "x" / "scan.ply"))
    grown = run_batch(generic_file, [tmp_path / "x", tmp_path / "y"], out, workers=0, expressions=EXPRESSIONS)
    rec = {r["name"]: r for r in grown.records}
    assert sorted(rec) == ["scan", "y__scan"] and rec["scan"]["skipped"] and not rec["y__scan"]["skipped"]
    assert rec["y__scan"]["input"] == str(tmp_path / "y" / "scan.ply")
    # y alone again: it keeps its name, and does not take x's result's
    alone = run_batch(generic_file, [tmp_path / "y"], out, workers=0, expressions=EXPRESSIONS)
    assert [(r["name"], r["skipped"]) for r in alone.records] == [("y__scan", True)]
    # outputs deleted by hand: redone, not reported done
    (out / "scan" / "expressions.glb").unlink()
    redo = run_batch(generic_file, [tmp_path / "x"], out, workers=0, expressions=EXPRESSIONS)
    assert not redo.records[0]["skipped"] and (out / "scan" / "expressions.glb").is_file()
    with open(out / "report.csv", newline="") as f:
        row = next(csv.DictReader(f))
    assert float(row["seconds_fit"]) > 0 and float(row["seconds_writing"]) > 0
    assert float(row["seconds_landmarks_first_pass"]) < float(row["seconds"])
    # another batch writing OUT (a live process holds its lock): refused before OUT is touched
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = out / batch.STATE / "lock"
        lock.write_text(json.dumps({"pid": sleeper.pid, "host": os.uname().nodename, "started": time.time()}))
        with pytest.raises(facexfer.FacexferError, match=rf"another facexfer batch \(pid {sleeper.pid}\) is writing"):
            run_batch(generic_file, [tmp_path / "x"], out, workers=0, expressions=EXPRESSIONS, force=True)
        assert lock.exists()
    finally:
        sleeper.kill()
        sleeper.wait()
    # its process gone (killed), the lock is taken over, and let go at the end
    assert run_batch(generic_file, [tmp_path / "x"], out, workers=0, expressions=EXPRESSIONS).records[0]["skipped"]
    assert not (out / batch.STATE / "lock").exists()


def test_an_older_records_relative_input_is_not_taken_for_another_file(heads, tmp_path, monkeypatch):
    """Records before inputs were absolute hold the path as typed, from wherever the run was: unknown from here,
    so the head keeps its name (it was renamed scans__a and redone, its old folder left behind)."""
    out = tmp_path / "out"
    (out / batch.STATE / "heads").mkdir(parents=True)
    (out / batch.STATE / "heads" / "a.json").write_text(json.dumps({"name": "a", "input": "scans/a.ply"}))
    monkeypatch.chdir(tmp_path)
    assert [h.name for h in batch._as_before(collect(heads / "a.ply"), out)] == ["a"]
    # an absolute one of another file is: the head does not take its name
    (out / batch.STATE / "heads" / "a.json").write_text(json.dumps({"name": "a", "input": str(heads / "c.ply")}))
    assert [h.name for h in batch._as_before(collect(heads / "a.ply"), out)] == [f"{heads.name}__a"]


def test_a_manifest_written_by_pandas_is_read(heads, tmp_path):
    (tmp_path / "m.csv").write_text(f",path,name\n0,{heads / 'a.ply'},first\n1,{heads / 'c.ply'},\n")
    assert [(h.name, h.path.name) for h in collect(tmp_path / "m.csv")] == [("first", "a.ply"), ("c", "c.ply")]


def test_known_landmarks_that_are_not_numbers_are_refused_by_name(generic_file, heads, tmp_path):
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps([{"path": str(heads / "a.ply"), "landmarks": [["a", "b", "c"]] * 20}]))
    report = run_batch(generic_file, [manifest], tmp_path / "out", workers=0, expressions=EXPRESSIONS)
    rec = report.records[0]
    assert rec["status"] == "refused" and "known landmarks must be [x, y, z] numbers" in rec["message"], rec
