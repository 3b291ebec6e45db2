"""README pictures of the synthetic corpus: a contact sheet, an age sweep, and one map rendered on the face.

    python scripts/corpus_pictures.py --out docs/images [--zip dist/sdvae-<version>.zip] [--no-render]

Maps are shown as grey (−0.15 mm black, +0.15 mm white), the forehead up, cropped to the face. The contact sheet
shows each expression as the corpus records it (one capture each: re-recorded fine texture and scanner noise); the
age sweep shows the expected maps (no capture noise), so the change with age is what differs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CROP_UV = (0.12, 0.2, 0.88, 0.97)  # u0, v0, u1, v1: the face, brows to chin
GAP = 4  # white texels between tiles


def to_image(map_mm: np.ndarray, px: int, scale_mm: float = 0.15) -> Image.Image:
    h, w = map_mm.shape
    u0, v0, u1, v1 = CROP_UV
    crop = map_mm[int(v0 * h) : int(v1 * h), int(u0 * w) : int(u1 * w)][::-1]  # forehead up
    grey = np.clip(127.5 + crop / scale_mm * 127.5, 0, 255).astype(np.uint8)
    img = Image.fromarray(grey)
    return img.resize((px, int(px * img.height / img.width)), Image.LANCZOS)


def contact_sheet(gen, table, names, identities, seed, px=96) -> Image.Image:
    tiles = [[to_image(gen.render(ident, code, capture=e), px) for e, code in enumerate(table)] for ident in identities]
    th, gap = tiles[0][0].height, GAP
    left, top = 56, 30
    sheet = Image.new("L", (left + (px + gap) * len(table), top + (th + gap) * len(identities)), 255)
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(names):
        draw.text((left + c * (px + gap) + 2, 2 + 13 * (c % 2)), name.replace("_", " ")[:15], fill=0)
    for r, (ident, row) in enumerate(zip(identities, tiles, strict=True)):
        draw.text((4, top + r * (th + gap) + th // 2 - 12), f"id {ident.index}\n{ident.age:.0f} y", fill=0)
        for c, tile in enumerate(row):
            sheet.paste(tile, (left + c * (px + gap), top + r * (th + gap)))
    return sheet


def age_sweep(gen, ident, table, names, ages, px=150) -> Image.Image:
    rows = [
        ("neutral", table[0]),
        ("smile", table[names.index("smile")]),
        ("brow raiser", table[names.index("brow_raiser")]),
    ]
    tiles = [[to_image(gen.render(ident, code, age), px) for age in ages] for _, code in rows]
    th, gap = tiles[0][0].height, GAP
    left, top = 80, 18
    img = Image.new("L", (left + (px + gap) * len(ages), top + (th + gap) * len(rows)), 255)
    draw = ImageDraw.Draw(img)
    for c, age in enumerate(ages):
        label = f"{age:.0f} y" + (" (extrapolated)" if age > 68 or age < 16 else "")
        draw.text((left + c * (px + gap) + 4, 3), label, fill=0)
    for r, ((label, _), row) in enumerate(zip(rows, tiles, strict=True)):
        draw.text((4, top + r * (th + gap) + th // 2 - 6), label, fill=0)
        for c, tile in enumerate(row):
            img.paste(tile, (left + c * (px + gap), top + r * (th + gap)))
    return img


def render_on_face(map_mm: np.ndarray, zip_path: Path, out: Path, resolution=560, samples=32) -> None:
    from sdvae_addon.paths import scratch_blender_user

    scratch_blender_user("sdvae-pictures-")  # removed at exit
    import bpy

    sys.path.insert(0, str(ROOT / "scripts"))
    import demo

    demo.enable_extension(bpy, zip_path)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.sdvae.add_face(subdivision_level=2, map_size=map_mm.shape[0])
    face = bpy.context.active_object
    import importlib

    importlib.import_module("bl_ext.user_default.sdvae.bridge.face_object").write_map(face.sdvae.image, map_mm)
    demo.stage(bpy, face, resolution, samples)
    cam = bpy.context.scene.camera
    cam.data.lens = 110  # closer: the face, not the head
    bpy.context.scene.render.filepath = str(out)
    bpy.ops.render.render(write_still=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--zip", type=Path, help="extension zip for the Blender render (default: dist/)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args(argv)
    from sdvae_addon.corpus.expressions import EXPRESSION_NAMES, expression_table
    from sdvae_addon.corpus.generator import DetailGenerator
    from sdvae_addon.facemodel.ict import load_ict

    model = load_ict()
    gen = DetailGenerator(model)
    table = expression_table(model.expression_names)
    identities = [gen.identity(args.seed, i) for i in range(6)]
    args.out.mkdir(parents=True, exist_ok=True)
    contact_sheet(gen, table, EXPRESSION_NAMES, identities, args.seed).save(
        args.out / "corpus_contact_sheet.png", optimize=True
    )
    old = max(identities, key=lambda i: i.age)
    age_sweep(gen, old, table, EXPRESSION_NAMES, [16, 30, 45, 60, 68, 80]).save(
        args.out / "corpus_age_sweep.png", optimize=True
    )
    if args.render:
        import tomllib

        version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
        zip_path = args.zip or ROOT / "dist" / f"sdvae-{version}.zip"
        code = table[EXPRESSION_NAMES.index("brow_raiser")] + table[EXPRESSION_NAMES.index("smile")]
        render_on_face(gen.render(old, code, 68.0), zip_path, args.out / "corpus_on_face.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
