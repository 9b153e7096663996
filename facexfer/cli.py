"""The ``facexfer`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ._checks import counted
from ._files import check_not_inside, check_output_file, check_output_folder
from .errors import FacexferError
from .progress import Progress


def _ict_build(args) -> int:
    from . import ict

    check_output_file(args.output)
    if args.source is not None:
        folder = ict.locate(args.source)
    else:
        folder = ict.locate(download=True, progress=True) if not args.download else ict.fetch(progress=True)
    model = ict.load_generic(folder, region=args.region, progress=True)
    _precompute(model)
    model.save(args.output)
    print(f"wrote {args.output}: {model!r} from {folder}")
    return 0


def _generic_build(args) -> int:
    from .generic import build_generic

    check_output_file(args.output)
    out = args.output.resolve()
    for item in (args.neutral, args.landmarks, *args.expressions):
        if item.resolve() == out:
            raise FacexferError(f"-o {args.output}: is {item}, one of this command's inputs; give the path of a "
                                f"new .npz")
    sources = args.expressions[0] if len(args.expressions) == 1 and args.expressions[0].is_dir() else args.expressions
    model = build_generic(args.neutral, sources, args.landmarks)
    _precompute(model)
    model.save(args.output)
    print(f"wrote {args.output}: {model!r} from {args.neutral}")
    return 0


def _precompute(model) -> None:
    """Store what every transfer needs of the model in it, so no target pays for it."""
    from .pipeline import precompute

    with Progress(True).stage("precomputing (landmark patches, coarse generic)"):
        precompute(model)


def _ict_fetch(args) -> int:
    from . import ict

    folder = ict.fetch(args.output, identities=not args.no_identities, base_url=args.base_url, progress=True)
    print(f"ICT Face Model ready in {folder}")
    return 0


def _bench(args) -> int:
    from .bench import run_cli

    return run_cli(args)


def _ict_generic(ict_dir=None, identities=False):
    """The ICT skin generic (built once and cached beside the downloaded model) and its FaceXModel folder."""
    from . import ict

    folder = ict.locate(ict_dir, identities=identities, progress=True)
    return ict.generic(ict_dir, identities=identities, progress=True), folder


def _load_generic(spec: str, ict_dir):
    from .generic import GenericModel

    if spec == "ict":
        return _ict_generic(ict_dir)[0]
    _no_ict_dir(spec, ict_dir)
    return GenericModel.load(spec)


def _no_ict_dir(spec, ict_dir) -> None:
    """--ict-dir names where the ICT model is for GENERIC ``ict``; with a generic's .npz it would do nothing."""
    if ict_dir is not None:
        raise FacexferError(f"--ict-dir {ict_dir}: is where the ICT model is read from for GENERIC 'ict'; the generic "
                            f"here is {spec}, which holds its own model: give one or the other")


def _expression_list(text):
    """``--expressions``: comma-separated names, spaces around them ignored; None for all."""
    if text is None:
        return None
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise FacexferError(f"--expressions {text!r}: has an empty name; expected comma-separated names such as "
                            f"jawOpen,eyeBlink_L")
    return names


def _transfer(args) -> int:
    import json
    import time

    from .pipeline import transfer

    start = time.perf_counter()
    check_output_folder(args.output)  # before the work, not after it
    check_not_inside(args.output, args.target, *([] if args.generic == "ict" else [args.generic]),
                     *([args.ict_dir] if args.ict_dir else []))
    names = _expression_list(args.expressions)
    generic = _load_generic(args.generic, args.ict_dir)
    result = transfer(generic, args.target, expressions=names, refine_landmarks=not args.no_refine, progress=True,
                      contacts=args.contacts)
    out = result.save(args.output, format=args.format, progress=True, names=args.names, unit=args.unit,
                      sparse=args.sparse, topology=args.topology)
    lm = result.landmarks
    manifest = json.loads((out / "names.json").read_text())
    named = "" if args.names == "ict" else (f" as {counted(len(manifest['names']), args.names + ' shape')}"
                                            + (f" (none for {', '.join(manifest['missing'])})" if manifest["missing"] else ""))
    print(f"wrote {counted(len(result.expressions), 'expression')}{named} for {args.target} "
          f"({counted(result.target.n_vertices, 'vertex', 'vertices')}) to {out} in {time.perf_counter() - start:.1f} s"
          + (f"; tolerated: {'; '.join(result.tolerated)}" if result.tolerated else "")
          + (f"; warning: {lm.reason}" if lm.low_confidence else "")
          + (f"; the target is closed near {', '.join(result.missing_openings)}, where the generic has openings"
             if result.missing_openings else ""))
    return 0


def _batch(args) -> int:
    from .batch import run_batch

    if args.generic == "ict":
        from . import ict

        generic = ict.generic_file(args.ict_dir, progress=True)
    else:
        _no_ict_dir(args.generic, args.ict_dir)
        generic = Path(args.generic)
    report = run_batch(generic, args.inputs, args.output, workers=args.workers, scheduler=args.scheduler,
                       force=args.force, min_quality=args.min_quality, format=args.format, names=args.names,
                       unit=args.unit, sparse=args.sparse, expressions=_expression_list(args.expressions),
                       topology=args.topology, progress=True)
    print(f"{args.output}: {report.summary()}; report.json, report.csv (`facexfer report {args.output}`)")
    return 0 if not (report.count("failed") or report.count("refused")) else 3


def _report(args) -> int:
    from .batch import contact_sheet, read_report, sheet_path, summary_table

    if not args.no_sheet:
        sheet_path(args.batch, args.sheet)  # refused before the table, not after it
    print(summary_table(read_report(args.batch)))
    if not args.no_sheet:
        sheet = contact_sheet(args.batch, args.sheet)
        print(f"wrote {sheet}")
    return 0


def _export(args) -> int:
    from .export import export_fbx

    with Progress(True).stage("writing the FBX (Blender)"):
        got = export_fbx(args.result, args.fbx)
    print(f"wrote {args.fbx}: {counted(got['meshes'], 'mesh', 'meshes')} with "
          f"{counted(max(len(got['shape_keys']) - 1, 0), 'blend shape')}"
          + (f" and its animation ({counted(got['frames'], 'frame')} at {got['fps']:.4g} fps)" if got["frames"] else "")
          + " (Blender's FBX exporter)")
    return 0


_CAPTURE_OPTIONS = ("neutral_frame", "smooth", "fps", "start", "end", "capture_fps", "no_head")


def _prepare(args) -> dict:
    """The capture options shared by animate, view and render, as :meth:`Capture.prepared` takes them."""
    # a window given is a smoothing asked for (it was ignored without --smooth)
    window = 5 if args.smooth_window is None else args.smooth_window
    return {"neutral_frame": args.neutral_frame,
            "smooth": window if args.smooth or args.smooth_window is not None else None,
            "fps": args.fps, "start": args.start, "end": args.end}


def _no_capture_options(args) -> None:
    """Capture options given without --capture would be ignored: refused instead."""
    given = [o for o in _CAPTURE_OPTIONS if getattr(args, o) not in (None, False)]
    if args.smooth_window is not None:
        given.append("smooth_window")
    if given:
        raise FacexferError(f"--{given[0].replace('_', '-')} is an option of a capture; give --capture CAPTURE")


def _capture(args):
    from .capture import read_capture

    return read_capture(args.capture, fps=args.capture_fps)


def _animate(args) -> int:
    from .animation import animate

    got = animate(args.result, _capture(args), args.output, head=not args.no_head, progress=True, **_prepare(args))
    print(f"wrote {args.output}: {got.summary()}")
    return 0


def _view(args) -> int:  # pragma: no cover - opens a window
    from .viewer import show

    if args.capture is None:
        _no_capture_options(args)
        show(args.result)
    else:
        show(args.result, capture=_capture(args), head=not args.no_head, **_prepare(args))
    return 0


def _render(args) -> int:
    from .viewer import render, render_capture

    if args.capture is None:
        _no_capture_options(args)
        if args.frames != 8:
            raise FacexferError("--frames is the frame strip's, of a capture; give --capture CAPTURE")
        if args.output.suffix.lower() in (".png", ".mp4", ".jpg", ".jpeg"):
            raise FacexferError(f"-o {args.output}: without --capture, render writes the viewer's views, a picture "
                                f"each, into a folder; give a folder (or --capture CAPTURE for one {args.output.suffix})")
        with Progress(True).stage("rendering the views"):
            paths = render(args.result, args.output)
        print(f"wrote {counted(len(paths), 'picture')} to {args.output}")
        return 0
    with Progress(True).stage(f"rendering {args.capture} played on the result"):
        render_capture(args.result, _capture(args), args.output, frames=args.frames, head=not args.no_head,
                       **_prepare(args))
    print(f"wrote {args.output}: {args.capture} played on {args.result}")
    return 0


def _capture_options(p, required: bool) -> None:
    """The options of a command that plays a capture."""
    if required:
        p.add_argument("capture", type=Path, help="a Live Link Face CSV, or MediaPipe blendshapes (CSV or JSON)")
    else:
        p.add_argument("--capture", type=Path, default=None,
                       help="play a Live Link Face CSV or MediaPipe blendshapes (CSV or JSON)")
    p.add_argument("--neutral-frame", type=int, default=None, metavar="K",
                   help="subtract frame K's weights and rotations (a capture that does not start at rest)")
    p.add_argument("--smooth", action="store_true", help="smooth the weights and rotations (Savitzky-Golay)")
    p.add_argument("--smooth-window", type=int, default=None, metavar="N",
                   help="frames the smoothing filter spans (odd, at least 3; default 5; given, it smooths)")
    p.add_argument("--fps", type=float, default=None, help="resample at this rate (default: the capture's frames)")
    p.add_argument("--start", type=float, default=None, help="seconds from the capture's first frame")
    p.add_argument("--end", type=float, default=None, help="seconds from the capture's first frame")
    p.add_argument("--capture-fps", type=float, default=None,
                   help="the rate a Live Link Face timecode counts in (default: inferred from its frame numbers)")
    p.add_argument("--no-head", action="store_true", help="do not turn the head with the capture's head rotation")


def _demo(args) -> int:
    """The main job on a demo individual that facexfer makes itself from the ICT identity modes."""
    import time

    from . import ict, synth
    from .io import write_mesh
    from .pipeline import transfer

    start = time.perf_counter()
    out = args.output
    check_output_file(out / "individual.obj")
    for sub in ("expressions", "pictures"):
        check_output_folder(out / sub)
    generic, folder = _ict_generic(args.ict_dir, identities=True)
    source = synth.Source(generic, ict.load_identity_modes(folder))
    spec = synth.Spec("demo", seed=7, sigma=1.2, remesh="retriangulate", vertices=20000, rotation_deg=25.0,
                      rotation_axis=(0.3, 1.0, 0.1), unit="mm", translation=(12.0, 1650.0, -40.0))
    individual = synth.make_individual(spec, source)
    out.mkdir(parents=True, exist_ok=True)
    write_mesh(individual.target, out / "individual.obj")
    result = transfer(generic, out / "individual.obj", progress=True)
    result.save(out / "expressions", format="obj", progress=True)
    pictures = []
    try:
        from .render import render_result
        pictures = render_result(result, out / "pictures")
    except ImportError as exc:  # polyscope missing: the expressions are still there
        print(f"facexfer: no pictures ({exc}); pip install polyscope", file=sys.stderr)
    except RuntimeError as exc:  # no OpenGL/EGL on this machine
        print(f"facexfer: no pictures (polyscope could not start headless: {exc})", file=sys.stderr)
    print(f"demo: individual {out / 'individual.obj'} ({individual.target.n_vertices} vertices, mm, rotated), "
          f"{len(result.expressions)} expressions in {out / 'expressions'}, {len(pictures)} pictures in "
          f"{out / 'pictures'}; {time.perf_counter() - start:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facexfer", description="Give any 3D face mesh the expressions "
                                     "of a generic face model, automatically.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"facexfer {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    ict_p = sub.add_parser("ict", help="the ICT Face Model: fetch it, build a generic model from it")
    ict_sub = ict_p.add_subparsers(dest="ict_command", required=True)
    build = ict_sub.add_parser("build", help="build a generic-model .npz from the ICT Face Model")
    src = build.add_mutually_exclusive_group()
    src.add_argument("--source", type=Path, help="a local FaceXModel folder (.obj or .obj.gz files)")
    src.add_argument("--download", action="store_true", help="download (or reuse the cached download)")
    build.add_argument("--region", choices=["skin", "face", "narrow"], default="skin",
                       help="skin: face, head and neck (default); face; narrow: the narrow face area")
    build.add_argument("-o", "--output", type=Path, required=True, help="the .npz to write")
    build.set_defaults(func=_ict_build)
    fetch = ict_sub.add_parser("fetch", help="download the ICT Face Model files (checksummed, resumable)")
    fetch.add_argument("-o", "--output", type=Path, default=None, help="destination (default: the cache)")
    fetch.add_argument("--no-identities", action="store_true", help="skip the 20 identity modes")
    fetch.add_argument("--base-url", default=None, help="serve the repository files from elsewhere")
    fetch.set_defaults(func=_ict_fetch)

    gen_p = sub.add_parser("generic", help="your own generic model: build it from its meshes and landmarks")
    gen_sub = gen_p.add_subparsers(dest="generic_command", required=True)
    gbuild = gen_sub.add_parser("build", help="build a generic-model .npz from a neutral mesh, its expression "
                                "meshes and its landmarks")
    gbuild.add_argument("neutral", type=Path, help="the neutral face (OBJ, PLY, STL, OFF, .gz)")
    gbuild.add_argument("--expressions", type=Path, nargs="+", required=True,
                        help="a folder of expression meshes (each named for its file: jawOpen.obj is jawOpen), or "
                             "the files; each the neutral's mesh moved, same vertices in the same order")
    gbuild.add_argument("--landmarks", type=Path, required=True,
                        help="a JSON object of landmark name -> vertex index or [x, y, z] on the neutral; must "
                             "include eye_outer_r, eye_inner_r, eye_inner_l, eye_outer_l")
    gbuild.add_argument("-o", "--output", type=Path, required=True, help="the .npz to write")
    gbuild.set_defaults(func=_generic_build)

    bench = sub.add_parser("bench", help="the benchmark: accuracy and speed on individuals with known answers")
    from .bench import build_parser as bench_parser
    bench_parser(bench)
    bench.set_defaults(func=_bench)

    view = sub.add_parser("view", help="open the polyscope viewer on a result folder")
    view.add_argument("result", type=Path, help="a folder written by `facexfer transfer`")
    _capture_options(view, required=False)
    view.set_defaults(func=_view)
    render = sub.add_parser("render", help="write the viewer's views of a result folder as PNGs (headless), or a "
                            "capture played on it as a frame strip or video")
    render.add_argument("result", type=Path, help="a folder written by `facexfer transfer`")
    render.add_argument("-o", "--output", type=Path, required=True,
                        help="folder for the PNGs; with --capture, a .png (frame strip) or .mp4 (video)")
    render.add_argument("--frames", type=int, default=8, help="with --capture and a .png: frames in the strip (8)")
    _capture_options(render, required=False)
    render.set_defaults(func=_render)

    anim = sub.add_parser("animate", help="play a recorded performance (Live Link Face CSV, MediaPipe "
                          "blendshapes) on a result: a .glb with its animation")
    anim.add_argument("result", type=Path, help="a folder written by `facexfer transfer`")
    _capture_options(anim, required=True)
    anim.add_argument("-o", "--output", type=Path, required=True, help="the .glb to write")
    anim.set_defaults(func=_animate)

    export = sub.add_parser("export", help="a result in another engine's format, through Blender (FBX)")
    export.add_argument("result", type=Path, help="a folder written by `facexfer transfer`, or its .glb")
    export.add_argument("--fbx", type=Path, required=True, help="the .fbx to write (blend shapes, embedded texture)")
    export.set_defaults(func=_export)

    tr = sub.add_parser("transfer", help="give a face mesh the generic's expressions")
    tr.add_argument("generic", help="a generic-model .npz, or 'ict' for the ICT Face Model")
    tr.add_argument("target", type=Path, help="the individual's neutral face (OBJ, PLY, STL, OFF, .gz; .glb, .gltf)")
    tr.add_argument("-o", "--output", type=Path, required=True,
                    help="output folder: new, empty or an earlier facexfer output (replaced atomically)")
    tr.add_argument("--expressions", default=None, help="comma-separated names (default: all)")
    tr.add_argument("--format", default="obj", choices=["obj", "ply", "stl", "off", "glb"],
                    help="per-expression mesh files (default obj; glb: only the glTF with morph targets)")
    tr.add_argument("--names", default="ict", choices=["ict", "arkit", "livelink"],
                    help="expression names: the generic's (ict), Apple's ARKit camelCase (eyeBlinkLeft) or Live Link "
                         "Face's PascalCase (EyeBlinkLeft); names.json in the output maps them")
    tr.add_argument("--unit", default="auto", choices=["auto", "m", "cm", "mm", "in"],
                    help="the target's unit, for the glTF, which is in metres (auto: from the eye width)")
    tr.add_argument("--sparse", action="store_true",
                    help="the glTF's morph targets as sparse accessors (about half the size)")
    tr.add_argument("--topology", default="target", choices=["target", "generic", "both"],
                    help="whose vertices and faces the meshes have: the target's (its own UVs and vertex order), the "
                         "generic's (the fitted generic, its UVs and openings: one vertex order for every head), or "
                         "both (the generic's in OUT/generic)")
    tr.add_argument("--ict-dir", type=Path, default=None, help="a local FaceXModel folder (with GENERIC=ict)")
    tr.add_argument("--no-refine", action="store_true", help="skip the second landmark pass")
    tr.add_argument("--contacts", action=argparse.BooleanOptionalAction, default=True,
                    help="close lids and lips as far as the generic's expressions do (default; --no-contacts: the "
                         "plain deformation transfer)")
    tr.set_defaults(func=_transfer)

    bt = sub.add_parser("batch", help="many heads: each written as `transfer` writes it, on a local pool or a Dask "
                        "cluster, with a report")
    bt.add_argument("generic", help="a generic-model .npz, or 'ict' for the ICT Face Model")
    bt.add_argument("inputs", type=Path, nargs="+",
                    help="mesh files, folders of them (recursively) or manifests (.csv/.json with a path column)")
    bt.add_argument("-o", "--output", type=Path, required=True,
                    help="the batch folder: new, empty or an earlier batch's (a folder per head, report.json/.csv)")
    bt.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core); 0: here")
    bt.add_argument("--scheduler", default=None,
                    help="run on Dask distributed: a scheduler's address (tcp://host:8786) or 'local' for a "
                         "LocalCluster (pip install 'facexfer[dask]')")
    bt.add_argument("--force", action="store_true", help="redo heads already done")
    bt.add_argument("--min-quality", type=float, default=None,
                    help="reject heads whose share of checks passed is below this (0-1): written to OUT/rejected/")
    bt.add_argument("--expressions", default=None, help="comma-separated names (default: all)")
    bt.add_argument("--format", default="glb", choices=["obj", "ply", "stl", "off", "glb"],
                    help="per-expression files (default glb: the glTF alone)")
    bt.add_argument("--names", default="ict", choices=["ict", "arkit", "livelink"], help="expression names")
    bt.add_argument("--unit", default="auto", choices=["auto", "m", "cm", "mm", "in"], help="the heads' unit")
    bt.add_argument("--sparse", action="store_true", help="the glTF's morph targets as sparse accessors")
    bt.add_argument("--topology", default="target", choices=["target", "generic", "both"],
                    help="whose vertices and faces the meshes have: the target's (its own UVs and vertex order), the "
                         "generic's (the fitted generic, its UVs and openings: one vertex order for every head), or "
                         "both (the generic's in OUT/generic)")
    bt.add_argument("--ict-dir", type=Path, default=None, help="a local FaceXModel folder (with GENERIC=ict)")
    bt.set_defaults(func=_batch)
    rp = sub.add_parser("report", help="a batch's report as a table, and a contact sheet of its heads")
    rp.add_argument("batch", type=Path, help="a folder written by `facexfer batch`")
    rp.add_argument("--sheet", type=Path, default=None, help="the contact sheet PNG (default BATCH/contact_sheet.png)")
    rp.add_argument("--no-sheet", action="store_true", help="the table only")
    rp.set_defaults(func=_report)

    demo = sub.add_parser("demo", help="the main job on the ICT model (local copy, else downloaded)")
    demo.add_argument("-o", "--output", type=Path, default=Path("out/demo"), help="output folder (out/demo)")
    demo.add_argument("--ict-dir", type=Path, default=None, help="a local FaceXModel folder")
    demo.set_defaults(func=_demo)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that a half-written output is removed as on Ctrl-C."""


def _terminate(signum, frame):
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise _Terminated


def main(argv=None) -> int:
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    # only where nobody else handles SIGTERM (a host program's handler, or SIG_IGN, stays), only in the main
    # thread (where handlers live), and not in the viewer (its window's loop runs in native code)
    ours = (threading.current_thread() is threading.main_thread() and args.command != "view"
            and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)
    if ours:
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except FacexferError as exc:
        print(f"facexfer: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        import errno

        # what the machine refused (a full disk, a quota, a file-size limit, a read-only or dying drive): one line
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO):
            raise
        where = exc.filename or getattr(args, "output", None) or getattr(args, "fbx", None)
        print(f"facexfer: error: {where}: {exc.strerror}" if where else f"facexfer: error: {exc.strerror}",
              file=sys.stderr)
        return 1
    except _Terminated:
        print("facexfer: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("facexfer: interrupted", file=sys.stderr)
        return 130
    finally:
        if ours:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
