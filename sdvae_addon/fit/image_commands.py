"""`python -m sdvae_addon fit-image`: a photo to a posed, lit, detailed face model (imported only when it runs)."""

from __future__ import annotations

import json
import sys


def cmd_fit_image(args) -> int:
    from .photo import PhotoFitConfig, fit_photo, write_photo_fit

    cfg = PhotoFitConfig(focal_mm=args.focal_mm, age_years=args.age, iterations=args.iterations,
                         mediapipe_model=args.mediapipe_model)  # fmt: skip
    fit = fit_photo(args.image, cfg)
    paths = write_photo_fit(fit, args.out)
    for w in fit.warnings:
        print(f"warning: {w}", file=sys.stderr)
    r = fit.report
    lm = r["landmark_rmse_px"]
    print(f"face {r['face_width_px']:.0f} px wide; landmark RMSE {lm['before']:.2f} -> {lm['after']:.2f} px; "
          f"light RMSE {r['lighting']['rmse_linear']:.3f} (linear)", file=sys.stderr)  # fmt: skip
    if "detail" in r:
        d = r["detail"]
        print(f"detail (eq. 15, {d['pairs']} pairs): pair residual MSE {d['pair_mse_zero']:.3g} (zero map) -> "
              f"{d['pair_mse_fit']:.3g}, age {d['age_years']:.0f}, map RMS {d['map_rms_mm']:.3f} mm",
              file=sys.stderr)  # fmt: skip
    print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in r["time_s"].items()), file=sys.stderr)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _age(text: str) -> float:
    from ..cli import _age as parse_age

    return parse_age(text)


def add_parsers(sub, whole) -> None:
    """Register fit-image on the CLI's subparsers (`whole` is cli._whole)."""
    p = sub.add_parser(
        "fit-image",
        help="fit the face model to a photo: pose, identity, expression, SH light, details from shading (paper §4.2)",
        description="Find the largest face with MediaPipe, fit a perspective camera's pose and the face model's "
        "100 identity and 53 expression coefficients to its 68 landmarks (expression started from MediaPipe's "
        "blendshape scores), then 2nd-order SH light with a smooth albedo. Writes OUT/params.json, report.json, "
        "fitted.obj (camera space, cm), then the detail model's identity code (and age, unless --age) from "
        "shading (paper eq. 15): detailed.obj, detail_map.exr (mm) and overlay.png (the fit over the photo, the "
        "shading residual).",
    )
    p.add_argument("image", help="the photo (JPEG, PNG, TIFF, WebP; grey, 16-bit, CMYK, RGBA and EXIF rotation ok)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--focal-mm", type=float, metavar="F", help="focal length, 36 mm-sensor equivalent (default 50)")
    p.add_argument("--age", type=_age, metavar="YEARS", help="age of the detail map (default: fitted, from 40)")
    p.add_argument("--iterations", type=whole(1), default=60, metavar="N", help="LBFGS iterations per round")
    p.add_argument("--mediapipe-model", metavar="FILE", help="face_landmarker.task (default: the installed one)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_fit_image)
