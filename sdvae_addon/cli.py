"""`python -m sdvae_addon SUBCOMMAND`: info, fetch. A project error prints one line and exits 2."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import platform
import sys

from . import version
from .errors import SdvaeError

log = logging.getLogger("sdvae_addon")


def _pkg_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def cmd_info(args) -> int:
    from .facemodel import ict

    info: dict = {
        "sdvae": version(),
        "python": platform.python_version(),
        "packages": {p: _pkg_version(p) for p in ("numpy", "torch", "bpy", "openexr", "onnxruntime", "trimesh",
                                                   "safetensors", "scipy", "pillow")},
        "cache_dir": str(ict.user_cache_dir()),
    }
    try:
        located = ict.locate_ict(args.ict_facekit)
        model = ict.load_ict(located.path)
        info["ict_facekit"] = {
            "found": True, "path": str(located.path), "how": located.how,
            "vertices": model.num_vertices, "polygons": model.topology.num_polygons,
            "identity_modes": model.num_identities, "expressions": list(model.expression_names),
            "num_expressions": model.num_expressions, "landmarks": int(len(model.landmark_vertices)),
            "skin_vertices": int(len(model.skin_vertices)),
        }
    except SdvaeError as e:
        info["ict_facekit"] = {"found": False, "error": str(e)}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"sdvae {info['sdvae']} (Python {info['python']})")
    for k, v in info["packages"].items():
        print(f"  {k:12s} {v or 'not installed'}")
    f = info["ict_facekit"]
    if f["found"]:
        print(f"ICT-FaceKit: {f['path']} ({f['how']}): {f['vertices']} vertices, {f['identity_modes']} identity "
              f"modes, {f['num_expressions']} expressions")
    else:
        print(f"ICT-FaceKit: not found: {f['error']}")
    return 0


def cmd_fetch(args) -> int:
    from .facemodel.fetch import fetch_ict_facekit

    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="B", unit_scale=True, desc="ICT-FaceKit", disable=not sys.stderr.isatty())
        bar.update(done - bar.n)

    try:
        path = fetch_ict_facekit(from_file=args.from_file, progress=progress, force=args.force)
    finally:
        if bar is not None:
            bar.close()
    print(path)
    return 0


def cmd_bench(args) -> int:
    import importlib

    mod = importlib.import_module(f".bench.{args.name}", __package__)
    result = mod.run(repeat=args.repeat)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sdvae_addon",
                                 description="SDVAE facial detail for Blender: command-line tools of the core.")
    ap.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="versions, where each asset was found, and the face model's counts")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("fetch", help="download and verify an asset into the user cache",
                       description="Download the ICT-FaceKit repository archive at the pinned commit, verify every "
                                   "FaceXModel file against embedded SHA-256 sums and install it into the user cache. "
                                   "Offline, pass --from-file with that archive or an archive of FaceXModel/.")
    p.add_argument("asset", choices=["ict-facekit"])
    p.add_argument("--from-file", metavar="ARCHIVE", help="use a local archive instead of downloading")
    p.add_argument("--force", action="store_true", help="reinstall even if a verified copy is installed")
    p.set_defaults(func=cmd_fetch)

    p = sub.add_parser("bench", help="measure and print figures (medians)",
                       description="facemodel: first (cold-cache) and cached load of ICT-FaceKit, vertices() and "
                                   "detail composition, numpy and torch; medians over --repeat runs.")
    p.add_argument("name", choices=["facemodel"])
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--repeat", type=int, default=5, help="runs per timing (median reported)")
    p.set_defaults(func=cmd_bench)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO, format="%(levelname)s %(message)s")
    try:
        return int(args.func(args) or 0)
    except SdvaeError as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
