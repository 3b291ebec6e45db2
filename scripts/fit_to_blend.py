"""Fit to Photo or Track Video from the command line, into a .blend: the add-on's operators, headless.

    blender -b [FILE.blend] --python scripts/fit_to_blend.py -- photo PHOTO --save OUT.blend [--age 40] [--focal-mm F]
    blender -b [FILE.blend] --python scripts/fit_to_blend.py -- track VIDEO --save OUT.blend [--frames 90-215]
                                                             [--track-dir DIR] [--start-frame 1]
    python scripts/fit_to_blend.py photo|track ... [--zip dist/sdvae-0.1.0.zip]       (the bpy module)

PHOTO may also be the params.json `fit-image` wrote, VIDEO the params.json `track` wrote (imported, not fitted).
The face and camera are added to the open file (or an empty scene) and the result saved to --save. Exit 0 done,
2 bad input (the operator's error on stderr; nothing saved).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:  # blender -b --python fit_to_blend.py -- ARGS
        argv = argv[argv.index("--") + 1 :]
    ap = argparse.ArgumentParser(prog="fit_to_blend.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("what", choices=["photo", "track"])
    ap.add_argument("source", type=Path, help="the photo or video (or a params.json to import)")
    ap.add_argument("--save", type=Path, required=True, metavar="OUT.blend")
    ap.add_argument("--age", type=float, default=40.0, help="photo: the person's age in years")
    ap.add_argument("--focal-mm", type=float, default=0.0, help="photo: 36 mm-equivalent focal length (0: 50 mm)")
    ap.add_argument("--frames", default="", metavar="A-B", help="track: video frames, 0-based, inclusive")
    ap.add_argument("--track-dir", default="", metavar="DIR", help="track: output and resume folder")
    ap.add_argument("--start-frame", type=int, default=1, help="track: scene frame of the first tracked frame")
    ap.add_argument("--zip", type=Path, help="the extension zip to install when it is not installed")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "scripts"))
    from sdvae_addon.paths import scratch_blender_user

    if "bpy" not in sys.modules:  # the bpy module: a throw-away Blender user folder for the installed zip
        scratch_blender_user("sdvae-fit-to-blend-")
    import bpy
    from farm_export import enable_extension

    from sdvae_addon.errors import SdvaeError

    try:
        enable_extension(args.zip)
    except SdvaeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    src = str(args.source.resolve())
    try:
        if args.what == "photo":
            bpy.ops.sdvae.fit_image(filepath=src, age_years=args.age, focal_mm=args.focal_mm)
        else:
            bpy.ops.sdvae.track_video(filepath=src, frames=args.frames, out_dir=args.track_dir,
                                      start_frame=args.start_frame)  # fmt: skip
    except RuntimeError as e:  # the operator's ERROR report
        print(f"error: {e}", file=sys.stderr)
        return 2
    bpy.ops.wm.save_as_mainfile(filepath=str(args.save.resolve()))
    print(f"saved {args.save}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
