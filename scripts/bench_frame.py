"""`bench frame`: 48 frames of an animated SDVAE face (Subsurf level 1, age 20 -> 70 and an expression performance)
stepped with live details and then with live details off on the same scene; and the latency of an age or
shape-key slider change to the updated mesh.

    python scripts/bench_frame.py [--zip dist/sdvae-0.1.0.zip] [--repeat 3] [--json]
    (or: python -m sdvae_addon bench frame --json, which runs this script)

Each live pass starts with an empty map cache, so every frame decodes; frame times are medians over passes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FRAMES = 48


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        argv = argv[argv.index("--") + 1 :]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zip", type=Path, help="extension zip (default: build one without bundled wheels)")
    ap.add_argument("--repeat", type=int, default=3, help="passes per mode (median reported)")
    ap.add_argument("--level", type=int, default=1, help="Subdivision Surface level")
    ap.add_argument("--json", action="store_true")
    return ap.parse_args(argv)


def build_scene(bpy, level: int):
    from bl_ext.user_default.sdvae.bridge import rig

    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.sdvae.add_face(subdivision_level=level) == {"FINISHED"}
    ob = bpy.context.active_object
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=0) == {"FINISHED"}
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, FRAMES
    import numpy as np

    frames = np.arange(1, FRAMES + 1, dtype=np.float32)
    rig.set_keyframes(ob, "sdvae.age_years", [1, FRAMES], [20.0, 70.0])
    t = (frames - 1) / (FRAMES - 1)
    perf = {
        "mouthSmile_L": 0.5 - 0.5 * np.cos(2 * np.pi * t),
        "mouthSmile_R": 0.5 - 0.5 * np.cos(2 * np.pi * t),
        "browInnerUp_L": np.clip(np.sin(3 * np.pi * t), 0, 1),
        "browInnerUp_R": np.clip(np.sin(3 * np.pi * t), 0, 1),
        "jawOpen": 0.4 * np.clip(np.sin(5 * np.pi * t), 0, 1),
        "eyeSquint_L": t,
    }
    for name, v in perf.items():
        rig.set_keyframes(ob.data.shape_keys, f'key_blocks["{name}"].value', frames, v.astype(np.float32))
    return ob


def step_frames(bpy, scene) -> float:
    t = time.perf_counter()
    for f in range(1, FRAMES + 1):
        scene.frame_set(f)
    return (time.perf_counter() - t) * 1e3 / FRAMES


def slider_latency(bpy, ob, live, repeat: int) -> dict:
    import numpy as np

    def mesh_ready():
        dg = bpy.context.evaluated_depsgraph_get()
        me = ob.evaluated_get(dg).to_mesh()
        n = len(me.vertices)
        ob.evaluated_get(dg).to_mesh_clear()
        return n

    scene = bpy.context.scene
    ob.animation_data_clear()
    ob.data.shape_keys.animation_data_clear()
    scene.frame_set(1)
    mesh_ready()
    age_ms, key_ms = [], []
    for i in range(max(5, repeat * 3)):
        t = time.perf_counter()
        ob.sdvae.age_years = 30.0 + 1.7 * i  # the update callback decodes and writes the map
        mesh_ready()
        age_ms.append((time.perf_counter() - t) * 1e3)
        kb = ob.data.shape_keys.key_blocks["mouthSmile_L"]
        t = time.perf_counter()
        kb.value = float(np.float32(0.05 + 0.09 * i))
        ob.data.shape_keys.update_tag()
        bpy.context.evaluated_depsgraph_get()  # depsgraph_update_post: decode, write, tag
        mesh_ready()
        key_ms.append((time.perf_counter() - t) * 1e3)
    return {"age_slider_ms": statistics.median(age_ms), "shape_key_slider_ms": statistics.median(key_ms)}


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from sdvae_addon.paths import scratch_blender_user, scratch_dir

    scratch_blender_user("sdvae-bench-")  # removed at exit, also after an error
    sys.path.insert(0, str(ROOT / "tools"))
    import build_extension

    zip_path = args.zip or build_extension.build(scratch_dir("sdvae-bench-dist-"), wheels=False)
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default", enable_on_install=True)
    from bl_ext.user_default.sdvae.bridge import live

    ob = build_scene(bpy, args.level)
    scene = bpy.context.scene
    rt = live.runtime(ob.sdvae.checkpoint)
    on, off = [], []
    step_frames(bpy, scene)  # warm-up (first evaluations, ORT session)
    for _ in range(max(1, args.repeat)):
        scene.sdvae_live_details = False
        off.append(step_frames(bpy, scene))
        scene.sdvae_live_details = True
        rt.clear_cache()
        live._LAST.clear()
        before = rt.decodes
        on.append(step_frames(bpy, scene))
        decodes = rt.decodes - before
    before = rt.decodes
    cached = step_frames(bpy, scene)  # the same frames again: the cache answers, nothing decodes
    cached_decodes = rt.decodes - before
    result = {
        "frames": FRAMES,
        "subdivision_level": args.level,
        "vertices": len(ob.data.vertices),
        "backend": rt.backend,
        "live_ms_per_frame": statistics.median(on),
        "off_ms_per_frame": statistics.median(off),
        "ratio": statistics.median(on) / statistics.median(off),
        "target_ratio": 1.25,
        "decodes_per_pass": decodes,
        "cached_pass_ms_per_frame": cached,
        "cached_pass_decodes": cached_decodes,
    }
    result.update(slider_latency(bpy, ob, live, args.repeat))
    result["slider_target_ms"] = 100
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:28s} {v:.2f}" if isinstance(v, float) else f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
