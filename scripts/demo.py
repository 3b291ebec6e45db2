"""The demo on the shipped defaults: a face with a test detail pattern, a Cycles preview render and a .blend.

    python scripts/demo.py --zip dist/sdvae-0.1.0.zip --out out/demo            (bpy module, as `make demo` runs it)
    blender -b --python scripts/demo.py -- --zip dist/sdvae-0.1.0.zip --out out/demo

Writes OUT/preview.png (Cycles, CPU), OUT/demo.blend and OUT/test_pattern.exr (the map in mm).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:  # blender -b --python demo.py -- ARGS
        argv = argv[argv.index("--") + 1 :]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zip", type=Path, help="extension zip to install (default: dist/sdvae-<version>.zip)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "demo", help="output folder")
    ap.add_argument("--pattern", choices=["grid", "bump"], default="grid", help="test pattern in the detail map")
    ap.add_argument("--subdivision", type=int, default=2, help="Subdivision Surface level (render)")
    ap.add_argument("--resolution", type=int, default=640, help="render size in pixels (square)")
    ap.add_argument("--samples", type=int, default=24, help="Cycles samples per pixel")
    return ap.parse_args(argv)


def log(msg, t0=[time.perf_counter()]):  # noqa: B006 - a start time shared by every call
    print(f"[demo {time.perf_counter() - t0[0]:6.1f}s] {msg}", flush=True)


def enable_extension(bpy, zip_path: Path):
    import addon_utils

    if "bl_ext.user_default.sdvae" in {m.__name__ for m in addon_utils.modules() if addon_utils.check(m.__name__)[1]}:
        return
    if not zip_path.exists():
        raise SystemExit(f"extension zip {zip_path} not found: run `make build` first")
    if bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo="user_default", enable_on_install=True
    ) != {"FINISHED"}:
        raise SystemExit(f"could not install {zip_path}")


def look_at(ob, target):
    from mathutils import Vector

    direction = Vector(target) - ob.location
    ob.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def stage(bpy, face, resolution, samples):
    """Camera at three-quarter view, a raking key light (shows relief), fill, rim, a dim world."""
    scene = bpy.context.scene
    target = (0.0, -0.06, 0.02)
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 85
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    ang = math.radians(28)
    cam.location = (target[0] + 0.8 * math.sin(ang), target[1] - 0.8 * math.cos(ang), target[2] + 0.07)
    look_at(cam, target)
    scene.camera = cam
    for name, loc, energy, size in (
        ("Key", (-0.45, -0.35, 0.35), 30.0, 0.25),
        ("Fill", (0.6, -0.5, 0.05), 5.0, 0.6),
        ("Rim", (0.2, 0.5, 0.4), 15.0, 0.3),
    ):
        light = bpy.data.lights.new(name, "AREA")
        light.energy, light.size = energy, size
        ob = bpy.data.objects.new(name, light)
        ob.location = loc
        scene.collection.objects.link(ob)
        look_at(ob, target)
    world = bpy.data.worlds.new("World")
    world.color = (0.02, 0.02, 0.025)
    scene.world = world
    if world.node_tree is not None:
        bg = world.node_tree.nodes.get("Background")
        if bg is not None:
            bg.inputs["Color"].default_value = (0.03, 0.03, 0.035, 1.0)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = True
    scene.render.resolution_x = scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "AgX"


def main(argv=None) -> int:
    args = parse_args(argv)
    if "bpy" not in sys.modules:  # the bpy module: use a throw-away Blender user folder, never the user's own
        os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="sdvae-demo-"))
    sys.path.insert(0, str(ROOT))
    import tomllib

    import bpy

    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    zip_path = args.zip or ROOT / "dist" / f"sdvae-{version}.zip"
    args.out.mkdir(parents=True, exist_ok=True)
    log(f"installing and enabling {zip_path.name}")
    enable_extension(bpy, zip_path)
    bpy.ops.wm.read_homefile(use_empty=True)
    log("building the face (ICT-FaceKit, first run parses the model once)")
    try:
        bpy.ops.sdvae.add_face(subdivision_level=args.subdivision)
    except RuntimeError as e:  # the operator's ERROR report
        raise SystemExit(f"could not add the face: {e}") from None
    face = bpy.context.active_object
    bpy.ops.sdvae.test_pattern(pattern=args.pattern)
    from sdvae_addon.detail import mapio
    from sdvae_addon.detail.patterns import pattern

    mapio.write_exr(args.out / "test_pattern.exr", pattern(args.pattern, face.sdvae.image.size[0]))
    stage(bpy, face, args.resolution, args.samples)
    bpy.context.preferences.filepaths.save_version = 0  # no demo.blend1 backups
    blend = args.out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    log(f"saved {blend}")
    log(f"rendering {args.resolution}x{args.resolution}, {args.samples} samples (Cycles, CPU)")
    t = time.perf_counter()
    bpy.context.scene.render.filepath = str(args.out / "preview.png")
    bpy.ops.render.render(write_still=True)
    log(f"rendered {args.out / 'preview.png'} in {time.perf_counter() - t:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
