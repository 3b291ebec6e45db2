"""`python -m sdvae_addon fit-image` (a photo to a posed, lit, detailed face model) and `track` (a video to one
identity and per-frame pose and expression); their modules are imported only when they run."""

from __future__ import annotations

import argparse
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


class EtaPrinter:
    """Progress on stderr: `stage done/total (percent), seconds a frame, ETA`, on a terminal in place at most twice
    a second, into a log a line every 5 s."""

    def __init__(self, stream=None):
        import time

        self._time = time.perf_counter
        self.stream = stream or sys.stderr
        self.stage, self.t0, self.n0, self.last = None, 0.0, 0, 0.0

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = self._time()
        if stage != self.stage:
            self.stage, self.t0, self.n0, self.last = stage, now, done, -1e9  # the rate counts later frames
        tty = getattr(self.stream, "isatty", lambda: False)()
        if now - self.last < (0.5 if tty else 5.0) and done < total:
            return
        self.last = now
        rate = (now - self.t0) / max(done - self.n0, 1)
        end = "\n" if done >= total or not tty else ""  # a log file gets one line per report
        print(f"{chr(13) if tty else ''}{stage} {done}/{total} ({100 * done / max(total, 1):.0f} %) "
              f"{rate:.2f} s/frame, ETA {rate * (total - done):.0f} s   ", end=end, file=self.stream,
              flush=True)  # fmt: skip


def _ranges(frames: list[int]) -> str:
    """[115, 164, 165, 166] -> '115, 164-166'."""
    out, start = [], None
    for i, f in enumerate(frames):
        start = f if start is None else start
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            out.append(str(f) if f == start else f"{start}-{f}")
            start = None
    return ", ".join(out)


def cmd_track(args) -> int:
    from .video import TrackConfig, parse_frames, track_video

    cfg = TrackConfig(frames=parse_frames(args.frames) if args.frames else None, keyframes=args.keyframes,
                      focal_mm=args.focal_mm, age_years=args.age, video_mode=args.video_mode,
                      overlay=args.overlay, light=args.light, mediapipe_model=args.mediapipe_model,
                      detail=args.detail, detail_keyframes=args.detail_keyframes)  # fmt: skip
    r = track_video(args.video, args.out, cfg, progress=EtaPrinter())
    lm = r["landmark_rmse_px"]
    missing = r["frames_without_face"]
    print(f"{r['frames_with_face']}/{r['frames_tracked']} frames with a face; landmark RMSE median "
          f"{lm['median']:.2f} px (p90 {lm['p90']:.2f}); {r['seconds_per_frame_after_identity']:.3f} s a frame "
          f"after the identity fit (target {r['target_s_per_frame']} s)", file=sys.stderr)  # fmt: skip
    d = r["detail"]
    if "warning" in d:
        print(f"warning: {d['warning']}", file=sys.stderr)
    elif "pair_mse_zero" in d:
        pairs = ", ".join(f"{z:.3g} -> {f:.3g}" for z, f in zip(d["pair_mse_zero"], d["pair_mse_fit"], strict=True))
        print(f"detail (eq. 15) on keyframes {d['keyframes']}: pair residual MSE (zero map -> fitted) {pairs}, "
              f"age {d['age_years']:.0f}", file=sys.stderr)  # fmt: skip
    if missing:
        print(f"warning: no face on {len(missing)} frames ({_ranges(missing)}): interpolated between faces, held "
              "before the first and after the last", file=sys.stderr)  # fmt: skip
    print(json.dumps(r, indent=1) if args.json else f"wrote {args.out}")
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
    p.add_argument(
        "--focal-mm",
        type=float,
        metavar="F",
        help="focal length, 36 mm-sensor equivalent (default: the EXIF's, else 50)",
    )
    p.add_argument("--age", type=_age, metavar="YEARS", help="age of the detail map (default: fitted, from 40)")
    p.add_argument("--iterations", type=whole(1), default=60, metavar="N", help="LBFGS iterations per round")
    p.add_argument("--mediapipe-model", metavar="FILE", help="face_landmarker.task (default: the installed one)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_fit_image)

    p = sub.add_parser(
        "track",
        help="track a video: one identity, per-frame pose and expression (paper §4.2), resumable",
        description="Read the frames in order, find MediaPipe's landmarks and blendshape scores on each, fit one "
        "identity jointly on a few near-frontal, well-lit keyframes (and the detail model's identity code and age "
        "from shading on the best of them), then each frame's pose and expression "
        "(started from the previous frame), One-Euro filtered; frames without a face are interpolated. Writes "
        "OUT/params.json (per frame), identity.json, overlay.mp4 and report.json (timings per stage). A rerun "
        "with the same arguments continues where a killed run stopped.",
    )
    p.add_argument("video", help="the video (anything OpenCV reads at a constant frame rate)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (also the resume state)")
    p.add_argument("--frames", metavar="A-B", help="first and last frame, inclusive, 0-based (default: all)")
    p.add_argument("--keyframes", type=whole(1), default=5, metavar="N", help="frames the identity is fitted on")
    p.add_argument("--focal-mm", type=float, metavar="F", help="focal length, 36 mm-sensor equivalent (default 50)")
    p.add_argument("--age", type=_age, metavar="YEARS", help="the performer's age for the details (default 40)")
    p.add_argument(
        "--video-mode",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="MediaPipe's VIDEO mode (tracking between frames); --no-video-mode detects every frame",
    )
    p.add_argument("--overlay", action=argparse.BooleanOptionalAction, default=True, help="write overlay.mp4")
    p.add_argument("--light", action=argparse.BooleanOptionalAction, default=True,
                   help="each frame's 2nd-order SH light (params.json `sh`)")  # fmt: skip
    p.add_argument("--detail", action=argparse.BooleanOptionalAction, default=True,
                   help="the detail model's identity code (params.json `z_id`) and age (unless --age) from shading "
                   "on the best keyframes; --no-detail leaves z_id null")  # fmt: skip
    p.add_argument("--detail-keyframes", type=whole(1), default=2, metavar="N",
                   help="keyframes the detail step is fitted on jointly (each ~5 s)")  # fmt: skip
    p.add_argument("--mediapipe-model", metavar="FILE", help="face_landmarker.task (default: the installed one)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_track)
