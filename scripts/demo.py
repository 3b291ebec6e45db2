"""The demo on the shipped defaults: a face with details from the `default` checkpoint, age animated 20 -> 70 and
an expression performance (a Live Link Face CSV imported onto a control rig), rendered and baked.

    python scripts/demo.py --zip dist/sdvae-0.1.0.zip --out out/demo            (bpy module, as `make demo` runs it)
    blender -b --python scripts/demo.py -- --zip dist/sdvae-0.1.0.zip --out out/demo

Writes into OUT: demo.blend (live details, control rig, keyframes), performance.csv (the generated Live Link take),
contact_sheet.png (Cycles CPU renders of 8 frames), maps/detail_0001.exr ... (the map of every frame, mm),
demo_wrinkle_maps.blend (the same animation on a wrinkle-map set: renders without the add-on) and
wrinkle_error.json (that set's error against exact decoding over the animation).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:  # blender -b --python demo.py -- ARGS
        argv = argv[argv.index("--") + 1 :]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zip", type=Path, help="extension zip to install (default: dist/sdvae-<version>.zip)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "demo", help="output folder")
    ap.add_argument("--seed", type=int, default=7, help="identity drawn from the checkpoint's prior")
    ap.add_argument("--frames", type=int, default=96, help="animation length (frames at 24 fps)")
    ap.add_argument("--subdivision", type=int, default=2, help="Subdivision Surface level")
    ap.add_argument("--resolution", type=int, default=360, help="render size of each contact-sheet frame")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--sheet-frames", type=int, default=8, help="frames on the contact sheet")
    return ap.parse_args(argv)


def log(msg, t0=[time.perf_counter()]):  # noqa: B006 - a start time shared by every call
    print(f"[demo {time.perf_counter() - t0[0]:6.1f}s] {msg}", flush=True)


def frame_progress(bpy, what: str, total: int, every: int = 12):
    """A frame_change_post handler that logs every `every`-th frame of a long step (the bake), with the time left;
    remove it with bpy.app.handlers.frame_change_post.remove(handler)."""
    state = {"n": 0, "t0": time.perf_counter()}

    def handler(scene, *_args):
        state["n"] += 1
        n = state["n"]
        if n % every == 0 or n == total:
            spent = time.perf_counter() - state["t0"]
            log(f"{what}: frame {scene.frame_current} ({n}/{total}), about {spent / n * (total - n):.0f} s left")

    bpy.app.handlers.frame_change_post.append(handler)
    return handler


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
    dist = 0.5  # close enough that a 360-pixel tile shows the wrinkles
    cam.location = (target[0] + dist * math.sin(ang), target[1] - dist * math.cos(ang), target[2] + 0.05)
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


def write_performance(path: Path, frames: int, fps: float = 24.0) -> None:
    """A Live Link Face take (60 fps timecodes) of a short performance: smile, brows up, squint, frown, jaw."""
    import numpy as np

    from sdvae_addon.animation.performance import LIVE_LINK_HEADER

    cols = LIVE_LINK_HEADER.split(",")
    n = int(frames / fps * 60)
    t = np.linspace(0.0, 1.0, n)

    def bump(c, w):
        return np.exp(-0.5 * ((t - c) / w) ** 2)

    curves = {
        "MouthSmileLeft": bump(0.2, 0.07),
        "MouthSmileRight": bump(0.2, 0.07),
        "CheekSquintLeft": 0.6 * bump(0.2, 0.07),
        "CheekSquintRight": 0.6 * bump(0.2, 0.07),
        "BrowInnerUp": bump(0.45, 0.06),
        "BrowOuterUpLeft": bump(0.45, 0.06),
        "BrowOuterUpRight": bump(0.45, 0.06),
        "EyeSquintLeft": 0.8 * bump(0.65, 0.05),
        "EyeSquintRight": 0.8 * bump(0.65, 0.05),
        "BrowDownLeft": bump(0.65, 0.05),
        "BrowDownRight": bump(0.65, 0.05),
        "NoseSneerLeft": 0.7 * bump(0.65, 0.05),
        "NoseSneerRight": 0.7 * bump(0.65, 0.05),
        "MouthFrownLeft": bump(0.85, 0.05),
        "MouthFrownRight": bump(0.85, 0.05),
        "JawOpen": 0.5 * bump(0.85, 0.05),
        "EyeBlinkLeft": bump(0.33, 0.01),
        "EyeBlinkRight": bump(0.33, 0.01),
    }
    lines = [LIVE_LINK_HEADER]
    for i in range(n):
        sec, frame = divmod(i, 60)
        tc = f"12:00:{sec:02d}:{frame:02d}.000"
        vals = [f"{curves[c][i]:.4f}" if c in curves else "0" for c in cols[2:]]
        lines.append(",".join([tc, "61", *vals]))
    path.write_text("\n".join(lines) + "\n")


def contact_sheet(bpy, out: Path, frames: list[int], face) -> Path:
    """Render `frames` with Cycles and tile them with captions (frame, age, strongest expression)."""
    import numpy as np
    from PIL import Image, ImageDraw

    scene = bpy.context.scene
    tiles = []
    for i, f in enumerate(frames):
        scene.frame_set(f)
        scene.render.filepath = str(out / "frames" / f"frame_{f:04d}.png")
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        left = (len(frames) - i - 1) * (time.perf_counter() - t)
        log(f"rendered frame {f} ({i + 1}/{len(frames)}) in {time.perf_counter() - t:.1f} s, about {left:.0f} s left")
        dg = bpy.context.evaluated_depsgraph_get()
        age = face.evaluated_get(dg).sdvae.age_years
        keys = face.data.shape_keys.key_blocks
        top = max(keys[1:], key=lambda kb: kb.value)
        img = Image.open(scene.render.filepath).convert("RGB")
        draw = ImageDraw.Draw(img)
        label = f"frame {f}  age {age:.0f}" + (f"  {top.name} {top.value:.2f}" if top.value > 0.05 else "")
        draw.rectangle([0, img.height - 22, img.width, img.height], fill=(0, 0, 0))
        draw.text((6, img.height - 18), label, fill=(235, 235, 235))
        tiles.append(np.asarray(img))
    cols = 4
    rows = (len(tiles) + cols - 1) // cols
    h, w = tiles[0].shape[:2]
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = tile
    path = out / "contact_sheet.png"
    Image.fromarray(sheet).save(path)
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.path.insert(0, str(ROOT))
    if "bpy" not in sys.modules:  # the bpy module: a throw-away Blender user folder (removed at exit), never the user's
        from sdvae_addon.paths import scratch_blender_user

        scratch_blender_user("sdvae-demo-")
    import json
    import tomllib

    import bpy

    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    zip_path = args.zip or ROOT / "dist" / f"sdvae-{version}.zip"
    args.out.mkdir(parents=True, exist_ok=True)
    log(f"installing and enabling {zip_path.name}")
    enable_extension(bpy, zip_path)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    log("building the face (ICT-FaceKit, first run parses the model once)")
    try:
        bpy.ops.sdvae.add_face(subdivision_level=args.subdivision)
        face = bpy.context.active_object
        bpy.ops.sdvae.generate(source="PRIOR", seed=args.seed)
        bpy.ops.sdvae.add_control_rig()
    except RuntimeError as e:  # the operators' ERROR reports
        raise SystemExit(f"could not build the face: {e}") from None
    log(f"details from the default checkpoint ({len(face.sdvae.identity_code)}-d identity, seed {args.seed})")
    ctrl = face.sdvae.controller
    from bl_ext.user_default.sdvae.bridge import live, rig

    rig.set_keyframes(ctrl, '["age"]', [1, args.frames], [20.0, 70.0])
    take = args.out / "performance.csv"
    write_performance(take, args.frames)
    bpy.ops.sdvae.import_expression(filepath=str(take), start_frame=1, source_fps=60.0, set_frame_range=False)
    scene.frame_start, scene.frame_end = 1, args.frames
    log(f"animated: age 20 -> 70 and {take.name} on {ctrl.name}, frames 1-{args.frames}")
    stage(bpy, face, args.resolution, args.samples)
    scene.frame_set(1)
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backups
    blend = args.out / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    log(f"saved {blend}")
    t = time.perf_counter()
    maps = args.out / "maps"
    progress = frame_progress(bpy, "baking", args.frames)
    try:
        bpy.ops.sdvae.bake_sequence(directory=str(maps), prefix="detail_", png16=False, normal="NONE")
    finally:
        bpy.app.handlers.frame_change_post.remove(progress)
    log(f"baked {args.frames} EXR maps into {maps} in {time.perf_counter() - t:.1f} s")
    step = max(1, (args.frames - 1) // (args.sheet_frames - 1))
    frames = [min(args.frames, 1 + i * step) for i in range(args.sheet_frames)]
    t = time.perf_counter()
    sheet = contact_sheet(bpy, args.out, frames, face)
    log(
        f"rendered {len(frames)} frames ({args.resolution}², {args.samples} spp, Cycles CPU) -> {sheet} "
        f"in {time.perf_counter() - t:.1f} s"
    )
    scene.frame_set(1)
    from bl_ext.user_default.sdvae.operators import bake

    rt, z, _, age = live.state(face)
    bpy.ops.sdvae.bake_wrinkle_maps(age_key=70.0, measure=False)
    from sdvae_addon.detail import wrinkle_set

    ws = wrinkle_set.build(lambda c, a: rt.generate(z, c, a), rt.expression_names, age, 70.0)
    err = bake.measure_blend_error(bpy.context, face, ws, rt, z)
    err.update(
        groups=len(ws.deltas),
        age_neutral=age,
        age_key=70.0,
        map_rms_mm=float(np.sqrt(np.mean(ws.neutral[np.abs(ws.neutral) > 0] ** 2))),
    )
    (args.out / "wrinkle_error.json").write_text(json.dumps(err, indent=2) + "\n")
    bpy.ops.wm.save_as_mainfile(filepath=str(args.out / "demo_wrinkle_maps.blend"))
    log(
        f"wrinkle-map set: RMSE {err['rmse_mm']:.4f} mm against exact decoding over the animation "
        f"(max {err['max_abs_mm']:.3f} mm; maps' RMS {err['map_rms_mm']:.3f} mm) -> demo_wrinkle_maps.blend"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
