"""The ``facexfer`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import FacexferError


def _ict_build(args) -> int:
    from . import ict

    if args.source is not None:
        folder = ict.locate(args.source)
    else:
        folder = ict.locate(download=True, progress=True) if not args.download else ict.fetch(progress=True)
    model = ict.load_generic(folder, region=args.region, progress=True)
    model.save(args.output)
    print(f"wrote {args.output}: {model!r} from {folder}")
    return 0


def _ict_fetch(args) -> int:
    from . import ict

    folder = ict.fetch(args.output, identities=not args.no_identities, base_url=args.base_url, progress=True)
    print(f"ICT Face Model ready in {folder}")
    return 0


def _bench(args) -> int:
    from .bench import run_cli

    return run_cli(args)


def _demo(args) -> int:
    from . import ict

    out = args.output
    folder = ict.locate(args.ict_dir, progress=True)
    model = ict.load_generic(folder, progress=True)
    model.save(out / "generic.npz")
    print(f"wrote {out / 'generic.npz'}: {model!r}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facexfer", description="Give any 3D face mesh the expressions "
                                     "of a generic face model, automatically.")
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

    bench = sub.add_parser("bench", help="the benchmark: accuracy and speed on individuals with known answers")
    from .bench import build_parser as bench_parser
    bench_parser(bench)
    bench.set_defaults(func=_bench)

    demo = sub.add_parser("demo", help="the main job on the ICT model (local copy, else downloaded)")
    demo.add_argument("-o", "--output", type=Path, default=Path("out/demo"), help="output folder (out/demo)")
    demo.add_argument("--ict-dir", type=Path, default=None, help="a local FaceXModel folder")
    demo.set_defaults(func=_demo)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except FacexferError as exc:
        print(f"facexfer: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("facexfer: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
