"""README pictures: the LeePerrySmith scan (or, with --photo, a photo) fitted end to end, then edited.

    python scripts/fit_scan_strip.py [--out docs/images/fit_scan_strip.png] [--px 256] [--samples 12]
                                     [--cache meshes.npz]
    python scripts/fit_scan_strip.py --photo PHOTO [--out docs/images/fit_photo_strip.png]

Columns: the scan | the large-scale fit (no details) | with the fitted SDVAE details | the same face 30 years
older | smiling (large-scale smile and the detail model's smile), all in the fitted face's own frame, Cycles CPU.
The older and smiling maps are residual edits of the fitted map (fitted + G(z, target) - G(z, fitted state)).
`--cache` keeps the fitted meshes so a re-render skips the fit (about 1-3 min here). With `--photo` the first column
is the photo (cropped to the face) and the rest is `fit_photo`'s face with its shading-fitted map, edited the same
way (the map moved by `DetailModel.edit` from the fit's expression and age).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SCAN = ROOT.parent / "shared" / "assets" / "scans" / "LeePerrySmith" / "LeePerrySmith.glb"
MEDIAPIPE = ROOT.parent / "shared" / "assets" / "mediapipe" / "face_landmarker.task"
COLUMNS = ("scan", "large-scale fit", "fitted details", "+30 years", "smiling")
OLDER_YEARS = 30.0


def log(msg: str) -> None:
    print(f"[fit_scan_strip] {msg}", file=sys.stderr, flush=True)


def fit_meshes(levels: int) -> dict:
    """Fit the scan and compose the five meshes in the face model's frame (cm)."""
    import os

    if "SDVAE_MEDIAPIPE_MODEL" not in os.environ and MEDIAPIPE.exists():
        os.environ["SDVAE_MEDIAPIPE_MODEL"] = str(MEDIAPIPE)
    from sdvae_addon.api import DetailModel
    from sdvae_addon.corpus.expressions import FACESCAPE_EXPRESSIONS, expression_code
    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit.detail_fit import DetailConfig
    from sdvae_addon.fit.landmarks import detect_scan_landmarks
    from sdvae_addon.fit.scan import FitConfig, fit_scan, load_scan
    from sdvae_addon.fit.shape import ShapeConfig

    model, detail = load_ict(), DetailModel.load("default")
    scan = load_scan(SCAN)
    t0 = time.perf_counter()
    found = detect_scan_landmarks(scan)
    pts = np.where(found.found[:, None], found.points, np.nan)
    cfg = FitConfig(
        rounds=2, output_levels=1, shape=ShapeConfig(outer_iterations=12, inner_iterations=3, polish_iterations=2),
        detail=DetailConfig(iterations=3, start_ages_years=(40.0,)),
    )  # fmt: skip
    fit = fit_scan(scan, landmarks=pts, units="face", face_model=model, detail_model=detail, config=cfg)
    d = fit.report["scan_to_surface_mm"]
    log(f"{found.found.sum()} landmarks found; fit in {time.perf_counter() - t0:.0f} s, age {fit.age_years:.0f}; "
        f"scan-to-surface median {d['before_details']['median']:.3f} -> {d['after_details']['median']:.3f} mm "
        f"(extracted map {d['with_extracted_map']['median']:.3f})")  # fmt: skip

    smile_spec = dict(FACESCAPE_EXPRESSIONS)["smile"]
    smile = np.maximum(fit.expression, expression_code(smile_spec, model.expression_names)).astype(np.float32)
    smile_code = np.maximum(
        fit.detail_expression, expression_code(smile_spec, model.expression_names)[: len(fit.detail_expression)]
    )
    src_e, src_a = fit.detail_expression[None].astype(np.float32), np.float32(fit.age_years)
    older = detail.edit(fit.fitted_map_mm, fit.z_id, src_e, src_a, src_e, min(fit.age_years + OLDER_YEARS, 80.0))
    smiling = detail.edit(fit.fitted_map_mm, fit.z_id, src_e, src_a, smile_code[None].astype(np.float32), src_a)
    for name, m in (("fitted", fit.fitted_map_mm), ("older", older), ("smiling", smiling)):
        log(f"map {name}: RMS {float(np.sqrt(np.mean(np.square(m)))):.4f} mm")
    log(f"older - fitted RMS {float(np.sqrt(np.mean(np.square(older - fit.fitted_map_mm)))):.4f} mm")

    out = _composed(model, fit.identity.astype(np.float32), fit.expression, smile, fit.fitted_map_mm, older, smiling,
                    levels)  # fmt: skip
    out["scan_vertices"] = fit.similarity.inverse_apply(scan.vertices).astype(np.float32)
    out["scan_faces"] = np.asarray(scan.faces, np.int32)
    out["centre"] = np.nanmean(fit.similarity.inverse_apply(pts), axis=0).astype(np.float32)
    out["age"] = np.float32(fit.age_years)
    return out


def fit_photo_meshes(photo: Path, levels: int) -> dict:
    """Fit a photo (fit_photo, details included) and compose the meshes in the face model's frame (cm)."""
    import os

    if "SDVAE_MEDIAPIPE_MODEL" not in os.environ and MEDIAPIPE.exists():
        os.environ["SDVAE_MEDIAPIPE_MODEL"] = str(MEDIAPIPE)
    from PIL import Image

    from sdvae_addon.api import DetailModel
    from sdvae_addon.corpus.expressions import FACESCAPE_EXPRESSIONS, expression_code
    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit.photo import PhotoFitConfig, face_square, fit_photo

    model, detail = load_ict(), DetailModel.load("default")
    fit = fit_photo(photo, PhotoFitConfig(), model=model, detail_model=detail)
    lf, sd = fit.landmark_fit, fit.detail
    rms = fit.report["detail"]["map_rms_mm"]
    log(f"{photo.name}: landmarks {lf.rmse_px:.2f} px, age {fit.age_years:.0f}, map {rms:.3f} mm")
    smile_code = expression_code(dict(FACESCAPE_EXPRESSIONS)["smile"], model.expression_names)
    smile = np.maximum(lf.expression, smile_code).astype(np.float32)
    src_e, src_a = lf.expression[None].astype(np.float32), np.float32(fit.age_years)
    older = detail.edit(sd.map_mm, sd.code, src_e, src_a, src_e, min(fit.age_years + OLDER_YEARS, 80.0))
    smiling = detail.edit(sd.map_mm, sd.code, src_e, src_a, smile[None], src_a)
    out = _composed(model, lf.identity.astype(np.float32), lf.expression, smile, sd.map_mm, older, smiling, levels)
    out["photo_rgb"] = np.asarray(Image.fromarray(fit.rgb).crop(face_square(fit.face.landmarks_px)))
    out["centre"] = np.asarray(model.vertices(lf.identity.astype(np.float32), lf.expression.astype(np.float32)),
                               np.float32)[model.landmark_vertices].mean(0)  # fmt: skip
    out["age"] = np.float32(fit.age_years)
    return out


def _composed(model, ident, expression, smile, fitted_map, older, smiling, levels: int) -> dict:
    """The four face meshes of the strip (cm): no details, the fitted map, older, smiling; and their polygons."""
    from sdvae_addon.detail.compose import compose_detail
    from sdvae_addon.fit.scan import _subdivision

    sub = _subdivision(model, levels)
    out = {}
    for key, expr, map_mm in (
        ("base", expression, np.zeros_like(fitted_map)),
        ("fitted", expression, fitted_map),
        ("older", expression, older),
        ("smiling", smile, smiling),
    ):
        c = compose_detail(np.asarray(model.vertices(ident, expr.astype(np.float32))), model.topology, map_mm,
                           model.skin_mask(), subdivision=sub)  # fmt: skip
        out[key] = np.asarray(c.vertices_cm, np.float32)
        topo = c.topology
    out["corner_verts"], out["poly_offsets"] = topo.corner_verts, topo.poly_offsets
    return out


def to_blender(x_cm) -> np.ndarray:
    """The face model's frame (cm, Y up, +Z forward) -> Blender's (m, Z up, -Y forward)."""
    x = np.asarray(x_cm, np.float32) * 0.01
    return np.stack([x[..., 0], -x[..., 2], x[..., 1]], axis=-1)


def add_mesh(bpy, name, vertices_cm, corner_verts, poly_offsets):
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(vertices_cm))
    me.vertices.foreach_set("co", to_blender(vertices_cm).ravel())
    me.loops.add(len(corner_verts))
    me.loops.foreach_set("vertex_index", np.asarray(corner_verts, np.int32))
    n = len(poly_offsets) - 1
    me.polygons.add(n)
    me.polygons.foreach_set("loop_start", np.asarray(poly_offsets[:-1], np.int32))
    me.polygons.foreach_set("loop_total", np.diff(poly_offsets).astype(np.int32))
    me.polygons.foreach_set("use_smooth", np.ones(n, bool))
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def render_strip(meshes: dict, out: Path, px: int, samples: int) -> None:
    from sdvae_addon.paths import scratch_blender_user, scratch_dir

    scratch_blender_user("sdvae-strip-blender-")
    import bpy
    from mathutils import Vector
    from PIL import Image, ImageDraw

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    centre = Vector(to_blender(meshes["centre"]).tolist())
    mat = bpy.data.materials.new("skin")
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (0.45, 0.38, 0.34, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.45

    def look_at(ob, target):
        ob.rotation_euler = (target - ob.location).to_track_quat("-Z", "Y").to_euler()

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.lens = 85
    yaw = math.radians(25.0)
    dist = 0.68
    cam.location = centre + Vector((dist * math.sin(yaw), -dist * math.cos(yaw), 0.03))
    look_at(cam, centre)
    scene.collection.objects.link(cam)
    scene.camera = cam
    for name, off, energy, size in (
        ("Key", (-0.35, -0.3, 0.3), 9.0, 0.2),  # raking from the upper left: shows relief
        ("Fill", (0.5, -0.5, 0.0), 2.5, 0.6),
        ("Rim", (0.3, 0.4, 0.4), 5.0, 0.3),
    ):
        light = bpy.data.lights.new(name, "AREA")
        light.energy, light.size = energy, size
        ob = bpy.data.objects.new(name, light)
        ob.location = centre + Vector(off)
        look_at(ob, centre)
        scene.collection.objects.link(ob)
    world = bpy.data.worlds.new("World")
    scene.world = world
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.04, 0.04, 0.045, 1.0)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = True
    scene.render.resolution_x = scene.render.resolution_y = px
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "AgX"

    tiles = []
    tmp = scratch_dir("sdvae-strip-")
    objects = []
    if "scan_vertices" in meshes:
        sv, sf = meshes["scan_vertices"], meshes["scan_faces"]
        objects.append(add_mesh(bpy, "scan", sv, sf.ravel(), np.arange(0, sf.size + 1, 3)))
    else:  # a photo: its crop is the first column
        tiles.append(Image.fromarray(np.asarray(meshes["photo_rgb"], np.uint8)).resize((px, px), Image.LANCZOS))
    for key in ("base", "fitted", "older", "smiling"):
        objects.append(add_mesh(bpy, key, meshes[key], meshes["corner_verts"], meshes["poly_offsets"]))
    for ob in objects:
        ob.data.materials.append(mat)
    for k, ob in enumerate(objects):
        for other in objects:
            other.hide_render = other is not ob
        scene.render.filepath = str(tmp / f"col{k}.png")
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        log(f"rendered {ob.name} in {time.perf_counter() - t:.1f} s")
        tiles.append(Image.open(scene.render.filepath).convert("RGB"))
    top, gap = 18, 2
    strip = Image.new("RGB", (len(tiles) * (px + gap) - gap, px + top), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    age = float(meshes["age"])
    labels = list(COLUMNS) if "scan_vertices" in meshes else ["photo", *COLUMNS[1:]]
    labels[2] = f"fitted details ({age:.0f} y)"
    labels[3] = f"{min(age + OLDER_YEARS, 80):.0f} y"
    for k, (tile, label) in enumerate(zip(tiles, labels, strict=True)):
        strip.paste(tile, (k * (px + gap), top))
        draw.text((k * (px + gap) + 4, 3), label, fill=(0, 0, 0))
    out.parent.mkdir(parents=True, exist_ok=True)
    strip.save(out, optimize=True)
    log(f"{out} ({out.stat().st_size // 1024} KB)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="default: docs/images/fit_scan_strip.png (--photo: fit_photo_strip.png)")
    ap.add_argument("--px", type=int, default=256)
    ap.add_argument("--samples", type=int, default=12)
    ap.add_argument("--levels", type=int, default=2, help="Subdivision of the fitted face")
    ap.add_argument("--cache", type=Path, help="an .npz of the fitted meshes: written if missing, else read")
    ap.add_argument("--photo", type=Path, help="fit this photo instead of the scan")
    if argv is None and "--" in sys.argv:  # blender -b --python scripts/fit_scan_strip.py -- ARGS
        argv = sys.argv[sys.argv.index("--") + 1 :]
    args = ap.parse_args(argv)
    if args.cache and args.cache.exists():
        meshes = dict(np.load(args.cache))
    else:
        meshes = fit_photo_meshes(args.photo, args.levels) if args.photo else fit_meshes(args.levels)
        if args.cache:
            np.savez(args.cache, **meshes)
    out = args.out or ROOT / "docs" / "images" / ("fit_photo_strip.png" if args.photo else "fit_scan_strip.png")
    render_strip(meshes, out, args.px, args.samples)
    return 0


if __name__ == "__main__":
    sys.exit(main())
