import subprocess
import sys
import pytest
from pathlib import Path

import numpy as np

import facexfer
from facexfer import GenericModel, ict
from facexfer.cli import main
from facexfer._files import MARKER


def test_ict_build_from_source(ict_dir, ict_generic, tmp_path, capsys):
    out = tmp_path / "models" / "generic.npz"
    assert main(["ict", "build", "--source", str(ict_dir), "-o", str(out)]) == 0
    g = GenericModel.load(out)
    assert np.array_equal(g.neutral.V, ict_generic.neutral.V) and g.expression_names == ict_generic.expression_names
    captured = capsys.readouterr()
    assert "read 53 ICT expressions" in captured.err and "wrote" in captured.out


def test_ict_build_narrow(ict_dir, tmp_path):
    out = tmp_path / "narrow.npz"
    assert main(["ict", "build", "--source", str(ict_dir), "--region", "narrow", "-o", str(out)]) == 0
    assert GenericModel.load(out).neutral.n_vertices == ict.REGIONS["narrow"] + 1


def test_error_is_one_line_and_nonzero(tmp_path, capsys):
    assert main(["ict", "build", "--source", str(tmp_path / "missing"), "-o", str(tmp_path / "g.npz")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("facexfer: error:") and "missing: no such folder" in err[0]
    assert not (tmp_path / "g.npz").exists()


def test_module_entry_point_help():
    result = subprocess.run([sys.executable, "-m", "facexfer", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "ict" in result.stdout and "demo" in result.stdout


def test_demo_leaves_expressions_and_pictures(ict_dir, tmp_path, capsys):
    from facexfer import read_mesh
    from facexfer.gltf import read_glb

    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--ict-dir", str(ict_dir)]) == 0
    individual = read_mesh(out / "individual.obj")
    names = ict.EXPRESSIONS
    for name in ("neutral",) + names:
        m = read_mesh(out / "expressions" / f"{name}.obj")
        assert np.array_equal(m.F, individual.F)  # the individual's own topology and vertex order
    assert list(read_glb(out / "expressions" / "expressions.glb")["targets"]) == list(names)
    pictures = sorted(p.name for p in (out / "pictures").glob("*.png"))
    assert "neutral.png" in pictures and "jawOpen.png" in pictures
    assert "demo:" in capsys.readouterr().out


def test_transfer_command(ict_dir, ict_generic, tmp_path, capsys):
    from facexfer import read_mesh, write_mesh

    model = ict_generic.save(tmp_path / "generic.npz")
    target = write_mesh(ict_generic.neutral, tmp_path / "me.ply")
    out = tmp_path / "out"
    assert main(["transfer", str(model), str(target), "-o", str(out), "--expressions", "jawOpen,eyeBlink_L",
                 "--format", "ply"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "expressions.glb", "eyeBlink_L.ply", "jawOpen.ply",
                                                      "landmarks.json", "names.json", "neutral.ply", "result.npz"]
    err = capsys.readouterr().err
    for stage in ("landmarks (first pass)", "fit", "deformation transfer (2 expressions)", "interpolation"):
        assert f"[facexfer] {stage}:" in err
    jaw = read_mesh(out / "jawOpen.ply")
    assert np.linalg.norm(jaw.V - ict_generic.neutral.V, axis=1).max() > 0.5  # the mouth opened


def test_transfer_command_with_arkit_names_a_unit_and_sparse_targets(ict_generic, tmp_path, capsys):
    import json

    from facexfer.gltf import read_glb

    from facexfer import write_mesh

    model = ict_generic.save(tmp_path / "generic.npz")
    out = tmp_path / "out"
    target = write_mesh(ict_generic.neutral, tmp_path / "me.obj")
    assert main(["transfer", str(model), str(target), "-o", str(out), "--expressions", "jawOpen,eyeBlink_L",
                 "--names", "arkit", "--unit", "m", "--sparse", "--format", "glb"]) == 0
    said = capsys.readouterr()
    assert "as 2 arkit shapes (none for tongueOut)" in said.out
    assert "[facexfer] glTF in metres; the target's unit: m, as given" in said.err
    glb = read_glb(out / "expressions.glb")
    assert list(glb["targets"]) == ["eyeBlinkLeft", "jawOpen"]  # Apple's order
    assert "sparse" in glb["json"]["accessors"][glb["json"]["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]
    assert np.allclose(glb["positions"], ict_generic.neutral.V, atol=1e-5)  # given as metres: not scaled
    assert json.loads((out / "names.json").read_text())["names"]["eyeBlinkLeft"] == ["eyeBlink_L"]


def test_transfer_command_says_where_a_scan_is_closed(ict_generic, scans_dir, tmp_path, capsys):
    model = ict_generic.save(tmp_path / "generic.npz")
    out = tmp_path / "out"
    assert main(["transfer", str(model), str(scans_dir / "niosh" / "NIOSH_medium_20k.stl"), "-o", str(out),
                 "--expressions", "jawOpen"]) == 0
    captured = capsys.readouterr()
    assert "[facexfer] the target is closed where the generic has openings (near upper_lid_l, upper_lid_r" in captured.err
    assert "; the target is closed near upper_lid_l, upper_lid_r" in captured.out.splitlines()[-1]
    assert captured.out.splitlines()[-1].startswith("wrote 1 expression for ")  # one: not "1 expressions"
    assert "and those that close them further (eyeBlink on a shut eye" in captured.err


def test_transfer_command_failure_is_one_line(ict_generic, tmp_path, capsys):
    model = ict_generic.save(tmp_path / "generic.npz")
    out = tmp_path / "out"
    assert main(["transfer", str(model), str(tmp_path / "missing.obj"), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"facexfer: error: {tmp_path / 'missing.obj'}: no such file"] and not out.exists()
    assert main(["transfer", str(model), str(model), "-o", str(out), "--expressions", "frown"]) == 1
    capsys.readouterr()
    # --ict-dir is where GENERIC 'ict' is read from: with a generic's .npz it would do nothing, so it is refused
    for command in (["transfer", str(model), str(tmp_path / "missing.obj")], ["batch", str(model), str(tmp_path)]):
        assert main(command + ["-o", str(out), "--ict-dir", str(tmp_path)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "is where the ICT model is read from for GENERIC 'ict'" in err[0] and not out.exists()
    # the Python names of what the command line calls 'ict', and a .npz where a FaceXModel folder is expected
    with pytest.raises(facexfer.FacexferError, match=r"ict: no such generic model file \(\.npz\); in Python the ICT "
                                                     r"generic's file is facexfer.ict.generic_file\(\)"):
        facexfer.batch.run_batch("ict", [tmp_path], out)
    with pytest.raises(facexfer.FacexferError, match=r"generic.npz: is a file; expected an ICT-FaceKit FaceXModel "
                                                     r"folder \(a generic-model .npz is read with "
                                                     r"facexfer.GenericModel.load\)"):
        ict.load_generic(model)


def test_transfer_refuses_an_output_folder_it_would_wipe_before_any_work(ict_generic, tmp_path, capsys):
    from facexfer import write_mesh
    from facexfer._files import atomic_folder

    model = ict_generic.save(tmp_path / "generic.npz")
    scans = tmp_path / "scans"
    head = write_mesh(ict_generic.neutral, scans / "head.obj")
    assert main(["transfer", str(model), str(head), "-o", str(scans)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds files facexfer did not write (1: head.obj)" in err[0]
    # an earlier output folder may be replaced, but not when it holds the target itself
    with atomic_folder(tmp_path / "earlier") as tmp:
        write_mesh(ict_generic.neutral, tmp / "head.obj")
    assert main(["transfer", str(model), str(tmp_path / "earlier" / "head.obj"), "-o", str(tmp_path / "earlier")]) == 1
    assert "which this command reads" in capsys.readouterr().err
    with atomic_folder(tmp_path / "models") as tmp:
        ict_generic.save(tmp / "generic.npz")
    assert main(["transfer", str(tmp_path / "models" / "generic.npz"), str(head), "-o", str(tmp_path / "models")]) == 1
    assert "which this command reads" in capsys.readouterr().err  # nor the generic
    assert (scans / "head.obj").is_file() and (tmp_path / "earlier" / "head.obj").is_file()
    assert (tmp_path / "models" / "generic.npz").is_file()
    assert main(["ict", "build", "--source", str(tmp_path), "-o", str(scans)]) == 1  # a folder, not a file
    assert "scans: is a folder; expected the path of a file" in capsys.readouterr().err


def test_expression_names_on_the_command_line():
    import pytest

    from facexfer import FacexferError
    from facexfer.cli import _expression_list

    assert _expression_list(None) is None
    assert _expression_list("jawOpen, eyeBlink_L") == ["jawOpen", "eyeBlink_L"]
    for text in ("jawOpen,", "", " , "):
        with pytest.raises(FacexferError, match="has an empty name"):
            _expression_list(text)


def test_sigterm_while_writing_leaves_nothing_half_written(ict_generic, tmp_path, capsys, monkeypatch):
    import os
    import signal

    import facexfer.io as fio
    from facexfer import write_mesh

    model = ict_generic.save(tmp_path / "generic.npz")
    target = write_mesh(ict_generic.neutral, tmp_path / "me.obj")
    written = []

    def write_then_terminated(mesh, path, *rest):  # the signal arrives after the second file, as `kill` sends it
        written.append(write_mesh(mesh, path, *rest))
        if len(written) == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(fio, "write_mesh", write_then_terminated)  # what save's writer calls, file by file
    before = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "out"
    assert main(["transfer", str(model), str(target), "-o", str(out), "--expressions", "jawOpen,eyeBlink_L"]) == 143
    assert len(written) == 2 and capsys.readouterr().err.strip().splitlines()[-1] == "facexfer: terminated"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["generic.npz", "me.obj"]  # no temp folder, no output
    assert signal.getsignal(signal.SIGTERM) is before  # handed back


def test_a_full_disk_is_said_in_one_line_and_leaves_nothing(ict_generic, tmp_path):
    import resource
    import subprocess
    import sys

    from facexfer import write_mesh

    model = ict_generic.save(tmp_path / "generic.npz")
    target = write_mesh(ict_generic.neutral, tmp_path / "me.ply")
    # a file-size limit (as `ulimit -f` sets; a full disk fails the same write): the result's files outgrow it
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, resource.RLIM_INFINITY))  # noqa: E731
    done = subprocess.run([sys.executable, "-m", "facexfer", "transfer", str(model), str(target), "-o",
                           str(tmp_path / "out"), "--expressions", "jawOpen", "--format", "glb"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600, preexec_fn=limit)
    last = done.stderr.strip().splitlines()[-1]
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert last == f"facexfer: error: {tmp_path / 'out'}: File too large", last
    assert sorted(p.name for p in tmp_path.iterdir()) == ["generic.npz", "me.ply"]


def test_a_host_programs_sigterm_handler_is_left_alone(ict_generic, tmp_path, monkeypatch):
    import signal

    import facexfer.pipeline as pipeline

    model = ict_generic.save(tmp_path / "generic.npz")
    seen = []

    def host(signum, frame):
        seen.append(signum)

    during = []
    monkeypatch.setattr(pipeline, "read_mesh", lambda path: during.append(signal.getsignal(signal.SIGTERM)) or
                        (_ for _ in ()).throw(FileNotFoundError(path)))
    before = signal.signal(signal.SIGTERM, host)
    try:
        try:
            main(["transfer", str(model), str(tmp_path / "me.obj"), "-o", str(tmp_path / "out")])
        except FileNotFoundError:
            pass
        assert during == [host] and signal.getsignal(signal.SIGTERM) is host
    finally:
        signal.signal(signal.SIGTERM, before)


def test_modules_load_on_first_use():
    code = ("import sys, facexfer; assert 'facexfer.synth' not in sys.modules; facexfer.synth.make_individual; "
            "facexfer.metrics.functional_checks; facexfer.ict.generic; print(callable(facexfer.transfer))\n"
            "try:\n    facexfer.no_such_thing\nexcept AttributeError as e:\n    print(e)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["True", "module 'facexfer' has no attribute 'no_such_thing'"]
    # every public module, as the README names them (facexfer.batch.run_batch, facexfer.quality.assess, ...)
    public = sorted(p.stem for p in Path(facexfer.__file__).parent.glob("*.py") if not p.stem.startswith("_"))
    code = ("import sys, facexfer, types; names = sys.argv[1:]; "
            "print(all(isinstance(getattr(facexfer, n), (types.ModuleType, types.FunctionType)) for n in names)); "
            "print(facexfer.batch.run_batch.__name__, facexfer.quality.assess.__name__, facexfer.export.export_fbx.__name__)")
    result = subprocess.run([sys.executable, "-c", code, *public], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["True", "run_batch assess export_fbx"]
    assert {"batch", "quality", "export", "units", "obj", "appearance"} <= set(public)


def test_transfer_closes_the_eyes_by_default_and_no_contacts_gives_the_plain_transfer(ict_generic, tmp_path):
    from facexfer import Mesh, read_mesh, write_mesh
    from facexfer.metrics import MEET_SLACK

    g = ict_generic
    V = g.neutral.V.copy()  # an individual whose left eye opens 30% taller than the generic's
    corners = [g.landmark_index("eye_inner_l"), g.landmark_index("eye_outer_l")]
    centre = g.landmark_positions()[corners].mean(axis=0)
    near = np.linalg.norm(V - centre, axis=1) < 1.5 * g.w_eye
    V[near, 1] = centre[1] + 1.3 * (V[near, 1] - centre[1])
    model = g.save(tmp_path / "generic.npz")
    target = write_mesh(Mesh(V, g.neutral.F), tmp_path / "tall.ply")
    up, low = 4161, 3768  # the left lid centres (the ICT skin generic keeps the ICT vertex order)
    closed = np.linalg.norm(g.expressions["eyeBlink_L"][up] - g.expressions["eyeBlink_L"][low]) / g.w_eye
    gaps = {}
    for flag in ([], ["--no-contacts"]):
        out = tmp_path / ("plain" if flag else "default")
        assert main(["transfer", str(model), str(target), "-o", str(out), "--expressions", "eyeBlink_L",
                     "--format", "obj", *flag]) == 0
        X = read_mesh(out / "eyeBlink_L.obj").V
        gaps[bool(flag)] = np.linalg.norm(X[up] - X[low]) / g.w_eye
    assert gaps[False] <= closed + MEET_SLACK < gaps[True]  # closed by default, left open without the contacts


def test_every_option_of_every_command_is_in_its_docs_row():
    """docs/cli.md's table names each command's options as its --help does (a BooleanOptionalAction by its
    --no- form, --output as -o; view and render take animate's capture options, as their rows say)."""
    import argparse
    import re

    rows = [r for r in (Path(__file__).parents[1] / "docs" / "cli.md").read_text().splitlines()
            if r.startswith("| `facexfer ")]

    def commands(parser, words):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from commands(sub, words + [name])
                return
        yield words, parser

    def usage(words):  # the usage cells of the rows of this command (render has two)
        key = "| `facexfer " + " ".join(words)
        return " ".join(r.split("` |")[0] for r in rows if r.startswith(key + " ") or r.startswith(key + "`"))

    missing = {}
    for words, parser in commands(facexfer.cli.build_parser(), []):
        cell = usage(words)
        assert cell, f"docs/cli.md has no row for facexfer {' '.join(words)}"
        if words[0] in ("view", "render"):
            cell += " " + usage(["animate"])
        for action in parser._actions:
            forms = [o for o in action.option_strings if o != "--help" and o != "-h"]
            if isinstance(action, argparse.BooleanOptionalAction):
                forms = [o for o in forms if o.startswith("--no-")] + forms
            if forms and not any(re.search(re.escape(o) + r"(?![\w-])", cell) for o in forms):
                missing.setdefault(" ".join(words), []).append(forms[0])
    assert missing == {}


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out == f"facexfer {facexfer.__version__}\n"


def test_a_smoothing_window_given_is_a_smoothing_asked_for():
    from facexfer.cli import _prepare, build_parser

    # --smooth-window 7 without --smooth was ignored without a word
    parse = lambda *extra: build_parser().parse_args(["animate", "r", "take.csv", "-o", "a.glb", *extra])  # noqa: E731
    assert _prepare(parse())["smooth"] is None
    assert _prepare(parse("--smooth"))["smooth"] == 5 and _prepare(parse("--smooth-window", "7"))["smooth"] == 7
    assert _prepare(parse("--smooth-window", "5"))["smooth"] == 5  # the default's value, given, smooths too
