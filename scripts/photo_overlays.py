"""The README's strip of photo fits: `fit-image` on the shared photos, each overlay cropped to the face.

    .venv/bin/python scripts/photo_overlays.py [--photos DIR] [--out docs/images/fit_image_overlays.jpg]
        [--detail-out docs/images/fit_image_detail.jpg]
    .venv/bin/python scripts/photo_overlays.py --track DIR [--out docs/images/track_overlay.jpg]

With `--track DIR` (a folder `track` wrote): frames 95, 120, 140 and 158 of its overlay.mp4, each cropped to
260 × 220 px around that frame's landmarks.

Each panel: the fitted face shaded by its SH light (grey albedo) over the photo, MediaPipe's landmarks through the
photo table in green, the fitted model's in red (`photo.render_overlay`), cropped to a square around the
landmarks and scaled to 300 px. Photos whose face is too small (the astronaut's) are left out. The detail picture:
the Obama portrait fitted with its details: the overlay, the eq. 15 residual per vertex (`photo.residual_picture`)
and the fitted map (UV space, ±0.1 mm, forehead up).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PHOTOS = ("obama_official_portrait.jpg", "biden_official_portrait.jpg", "gray_frontal_mccartney_1964.jpg",
          "gray_threequarter_lennon_1964.jpg", "group_obama_biden.jpg")  # fmt: skip
PANEL_PX = 300
TRACK_FRAMES = (95, 120, 140, 158)
TRACK_OUT = ROOT / "docs" / "images" / "track_overlay.jpg"


def track_strip(folder: Path, out: Path) -> int:
    import json

    import cv2
    from PIL import Image

    from sdvae_addon.paths import atomic_path

    first = json.loads((folder / "report.json").read_text())["frames"][0]
    records = {r["frame"]: r for r in map(json.loads, (folder / "landmarks.jsonl").read_text().splitlines())}
    video = cv2.VideoCapture(str(folder / "overlay.mp4"))
    panels = []
    for f in TRACK_FRAMES:
        video.set(cv2.CAP_PROP_POS_FRAMES, f - first)
        ok, bgr = video.read()
        if not ok or not records.get(f, {}).get("found"):
            raise SystemExit(f"frame {f} is not in {folder} or has no face")
        lm = np.asarray(records[f]["landmarks_px"])
        h, w = bgr.shape[:2]
        cx, cy = np.clip(lm.mean(0), [130, 120], [w - 130, h - 100])  # the box stays inside the frame
        box = [int(round(v)) for v in (cx - 130, cy - 120, cx + 130, cy + 100)]
        panels.append(Image.fromarray(bgr[..., ::-1]).crop(box))
    strip = Image.new("RGB", (260 * len(panels), 220))
    for i, p in enumerate(panels):
        strip.paste(p, (260 * i, 0))
    with atomic_path(out) as tmp:
        strip.save(tmp, format="JPEG", quality=88)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from PIL import Image

    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit.photo import PhotoFitConfig, face_square, fit_photo, render_overlay, residual_picture
    from sdvae_addon.paths import atomic_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", default=str(ROOT.parent / "shared" / "assets" / "photos"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "fit_image_overlays.jpg"))
    ap.add_argument("--detail-out", default=str(ROOT / "docs" / "images" / "fit_image_detail.jpg"))
    ap.add_argument("--track", metavar="DIR", help="compose the track strip from this track folder instead")
    args = ap.parse_args(argv)
    if args.track:
        return track_strip(Path(args.track), Path(args.out if args.out != ap.get_default("out") else TRACK_OUT))
    model = load_ict()
    panels = []
    for name in PHOTOS:
        fit = fit_photo(Path(args.photos) / name, PhotoFitConfig(detail=False), model=model)
        picture = render_overlay(fit, model.topology.triangles())
        box = face_square(fit.face.landmarks_px)
        panels.append(Image.fromarray(picture).crop(box).resize((PANEL_PX, PANEL_PX), Image.LANCZOS))
        print(f"{name}: landmark RMSE {fit.landmark_fit.rmse_px:.2f} px", file=sys.stderr)
    strip = Image.new("RGB", (PANEL_PX * len(panels), PANEL_PX))
    for i, p in enumerate(panels):
        strip.paste(p, (PANEL_PX * i, 0))
    with atomic_path(args.out) as tmp:
        strip.save(tmp, format="JPEG", quality=88)
    print(f"wrote {args.out}", file=sys.stderr)

    fit = fit_photo(Path(args.photos) / PHOTOS[0], PhotoFitConfig(), model=model)
    box = _face_box(fit.face.landmarks_px)
    side = 440
    parts = [Image.fromarray(render_overlay(fit, model.topology.triangles())).crop(box),
             Image.fromarray(residual_picture(fit)).crop(box)]  # fmt: skip
    parts = [p.resize((380, side), Image.LANCZOS) for p in parts]
    m = np.clip(fit.detail.map_mm[::-1] / 0.1 * 127.5 + 127.5, 0, 255).astype(np.uint8)  # row 0 = v 0: flip
    parts.append(Image.fromarray(m).convert("RGB").resize((side, side), Image.LANCZOS))
    out = Image.new("RGB", (sum(p.width for p in parts) + 2 * (len(parts) - 1), side), "white")
    x = 0
    for p in parts:
        out.paste(p, (x, 0))
        x += p.width + 2
    with atomic_path(args.detail_out) as tmp:
        out.save(tmp, format="JPEG", quality=88)
    d = fit.report["detail"]
    print(f"wrote {args.detail_out}: map {d['map_rms_mm']:.3f} mm RMS, age {d['age_years']:.0f}, pair residual "
          f"{d['pair_mse_zero']:.3e} -> {d['pair_mse_fit']:.3e}", file=sys.stderr)  # fmt: skip
    return 0


def _face_box(lm: np.ndarray) -> list[int]:
    """A box 380:440 around the landmarks, reaching up to the forehead."""
    cx, top, bottom = (lm[:, 0].min() + lm[:, 0].max()) / 2, lm[:, 1].min(), lm[:, 1].max()
    h = 1.55 * (bottom - top)
    w = h * 380 / 440
    y0 = bottom + 0.12 * (bottom - top) - h
    return [int(round(v)) for v in (cx - w / 2, y0, cx + w / 2, y0 + h)]


if __name__ == "__main__":
    raise SystemExit(main())
