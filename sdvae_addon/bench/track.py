"""`bench track`: video tracking on the real clip (frames 90-149 of Tears of Steel, a face throughout), seconds per
frame by stage (medians over the frames) against the paper's 0.62 s per frame after the identity fit, and the
once-a-clip identity and detail (eq. 15 on the keyframes) fits. The
per-frame medians come from one pass (`--repeat` runs the frame stages again on the same landmarks)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from ..errors import MissingDependencyError

CLIP_ENV = "SDVAE_BENCH_VIDEO"
CLIP = Path(__file__).resolve().parents[3] / "shared" / "assets" / "video" / "tears_of_steel_clip01_10s.mp4"
FRAMES = (90, 149)


def run(repeat: int = 1) -> dict:
    import numpy as np

    from ..facemodel.ict import load_ict
    from ..fit.video import FILES, TARGET_S_PER_FRAME, TrackConfig, track_video

    clip = Path(os.environ.get(CLIP_ENV) or CLIP)
    if not clip.is_file():
        raise MissingDependencyError(f"the benchmark clip {clip} is not there: set {CLIP_ENV} to a video with a face")
    model = load_ict()
    out = Path(tempfile.mkdtemp(prefix="sdvae-bench-track-"))
    try:
        cfg = TrackConfig(frames=FRAMES)
        reports = [track_video(clip, out, cfg, model=model)]
        for _ in range(max(1, repeat) - 1):  # the frame fits and outputs again; landmarks and identity are kept
            (out / FILES["fits"]).unlink()
            reports.append(track_video(clip, out, cfg, model=model))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    first = reports[0]
    per = {k: float(np.median([r["seconds_per_frame_median"][k] for r in reports])) if k != "landmarks" else v
           for k, v in first["seconds_per_frame_median"].items()}  # fmt: skip
    after = per["read"] + per["landmarks"] + per["fit"] + per["light"]
    return {
        "video": str(clip), "frames": list(FRAMES), "frames_with_face": first["frames_with_face"],
        **{f"{k}_s_per_frame": round(v, 4) for k, v in per.items()},
        "s_per_frame_after_identity": round(after, 4), "target_s_per_frame": TARGET_S_PER_FRAME,
        "within_target": after <= TARGET_S_PER_FRAME, "identity_fit_s": round(first["time_s"]["identity_fit"], 2),
        "detail_fit_s": round(first["time_s"].get("detail_fit", 0.0), 2),  # once a clip, like the identity fit
        "keyframes": first["keyframes"], "landmark_rmse_px_median": round(first["landmark_rmse_px"]["median"], 3),
        "cpu_count": os.cpu_count(),
    }  # fmt: skip
