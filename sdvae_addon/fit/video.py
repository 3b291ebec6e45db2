"""`track`: a video to one identity and per-frame pose and expression (issue 19 §7), resumable after a kill.

Stages, each resumable: (1) landmarks: frames read in order with OpenCV, MediaPipe's points and blendshape scores
per frame (one landmarker for the clip, VIDEO mode), appended to landmarks.jsonl; (2) identity: keyframes chosen
(near-frontal, well lit, spread out) and one identity fitted jointly on them, identity.json; (2b) detail: the
detail model's identity code z_id (and age) by the photo fit's shading step (`shading.py`, paper eq. 15) jointly on
the best `detail_keyframes` of them, each with its own pose, expression and light, stored in identity.json; (3)
frames: pose and
expression per frame with the identity fixed, each frame started from the last, appended to fits.jsonl; then
(4) the One-Euro filter over the parameters, frames without a face bridged; (5) one more pass over the frames
for each frame's SH light and overlay.mp4 (`video_overlay.py`); params.json and report.json written
atomically. A record line is written whole with one append; a line cut by a kill is dropped on the next run,
which continues after the last whole record. track.json holds the inputs' hash: a rerun with another video or
other options in the same folder is refused.

Frame numbers are OpenCV's (0-based, in decoding order); times are seconds from the clip's first frame.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from ..errors import InputFileError, LandmarkError, MissingDependencyError, ShapeError
from ..paths import atomic_write_text, sha256_file
from .image_fit import Camera
from .shading import ShadingConfig
from .video_fit import (
    FRAME_ITERATIONS,
    POSE_DIMS,
    FrameFitter,
    bridge,
    choose_keyframes,
    fit_identity,
    frontal_asymmetry,
    light_score,
    one_euro_zero_phase,
    posed_landmarks_px,
    single_thread,
)

log = logging.getLogger(__name__)

FORMAT = "sdvae-track-1"
FILES = {"manifest": "track.json", "landmarks": "landmarks.jsonl", "identity": "identity.json",
         "fits": "fits.jsonl", "params": "params.json", "overlay": "overlay.mp4", "report": "report.json"}  # fmt: skip
TARGET_S_PER_FRAME = 0.62  # the paper's tracking time per frame (RTX 2080 Ti)
FOLLOW_S = 1.0  # a face found within this time of the tracked one must be near it (else: another person)
RATE_TOLERANCE = 0.25  # a frame interval this far (as a fraction) from 1/fps means a variable frame rate
Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    frames: tuple[int, int] | None = None  # first and last frame (inclusive); None: all
    keyframes: int = 5  # frames the identity is fitted on
    focal_mm: float | None = None  # 36 mm-equivalent; None: 50 mm
    age_years: float | None = None  # the performance's age (constant); None: photo.DEFAULT_AGE
    min_face_px: float = 60.0  # a narrower face counts as no face
    video_mode: bool = True  # MediaPipe's VIDEO running mode (tracking); False: each frame detected alone
    iterations: int = FRAME_ITERATIONS
    min_cutoff_hz: float = 1.5  # One-Euro filter (run forwards and backwards)
    beta: float = 0.5
    overlay: bool = True
    light: bool = True  # per-frame SH light (in the pass that writes the overlay)
    mediapipe_model: str | None = None
    detail: bool = True  # the detail model's z_id (and age, unless age_years) from shading on the keyframes
    detail_keyframes: int = 2  # the best keyframes the detail step is fitted on jointly (each ~5 s of CPU)
    shading: ShadingConfig = ShadingConfig()

    def inputs(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("overlay")
        d.pop("light")  # both only change the last pass, which every run redoes
        for k in ("detail", "detail_keyframes", "shading"):  # the detail stage keys its own result (_detail_key)
            d.pop(k)
        d.pop("mediapipe_model")  # where it lies does not matter; its bytes are hashed by the caller
        return d


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    path: str
    fps: float
    width: int
    height: int
    frame_count: int  # frames decoded
    times_s: np.ndarray  # (frame_count,) float64 each frame's timestamp


# --- reading ----------------------------------------------------------------------------------------------------


def _open(path: Path):
    try:
        import cv2
    except ImportError:
        raise MissingDependencyError("OpenCV is needed to read videos: `pip install mediapipe` brings it") from None
    if not path.is_file():
        raise InputFileError(f"{path}: video not found: give the path of an MP4, MOV, MKV or AVI file")
    cap = cv2.VideoCapture(str(path))
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if cap.isOpened() else 0.0
    if not cap.isOpened() or not np.isfinite(fps) or fps <= 0:
        cap.release()
        raise InputFileError(f"{path}: not a readable video (OpenCV cannot open it or finds no frame rate); "
                             "re-encode it as H.264 MP4")  # fmt: skip
    return cv2, cap, fps


def check_constant_rate(times_s: np.ndarray, fps: float, what: str = "the video") -> None:
    """InputFileError when the frames' timestamps are not 1/fps apart (variable frame rate: frames would be
    keyed at the wrong times)."""
    t = np.asarray(times_s, np.float64)
    if len(t) < 2:
        return
    dt = np.diff(t)
    bad = np.flatnonzero(np.abs(dt * fps - 1.0) > RATE_TOLERANCE)
    if len(bad):
        i = int(bad[0])
        raise InputFileError(
            f"{what} has a variable frame rate: frames {i} and {i + 1} are {dt[i] * 1000:.1f} ms apart, expected "
            f"{1000 / fps:.1f} ms ({fps:g} fps); re-encode at a constant rate, e.g. "
            f"`ffmpeg -i IN -vf fps={fps:g} -vsync cfr OUT.mp4`"
        )


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Frame rate, size and every frame's timestamp (decoding the whole clip once, without converting it);
    InputFileError when it cannot be read or its frame rate varies."""
    p = Path(path).expanduser()
    cv2, cap, fps = _open(p)
    times = []
    try:
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        while cap.grab():
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    finally:
        cap.release()
    if not times:
        raise InputFileError(f"{p}: no frame could be decoded; re-encode it as H.264 MP4")
    t = np.asarray(times, np.float64)
    if np.all(t == 0) and len(t) > 1:  # some containers give no timestamps: the nominal rate is all there is
        t = np.arange(len(t)) / fps
    check_constant_rate(t, fps, str(p))
    return VideoInfo(str(p), fps, width, height, len(t), t - t[0])


def iter_frames(path: str | os.PathLike, first: int, last: int) -> Iterator[tuple[int, np.ndarray]]:
    """(frame, (H, W, 3) uint8 RGB) for first..last inclusive, in decoding order."""
    p = Path(path).expanduser()
    cv2, cap, _ = _open(p)
    try:
        i = 0
        while i < first:
            if not cap.grab():
                raise InputFileError(f"{p}: ends at frame {i}, before frame {first}")
            i += 1
        while i <= last:
            ok, bgr = cap.read()
            if not ok:
                raise InputFileError(f"{p}: frame {i} cannot be decoded (the file may be truncated)")
            yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
    finally:
        cap.release()


def parse_frames(text: str) -> tuple[int, int]:
    """`A-B` (inclusive, 0-based) -> (A, B)."""
    try:
        a, b = (int(x) for x in text.split("-", 1))
    except ValueError:
        raise ShapeError(f"frames {text!r}: expected FIRST-LAST, e.g. 90-215") from None
    if a < 0 or b < a:
        raise ShapeError(f"frames {text!r}: need 0 <= FIRST <= LAST")
    return a, b


# --- records: appended whole, read back to the last whole line --------------------------------------------------


def read_records(path: Path) -> list[dict]:
    """The whole JSON lines of a record file; a line cut by a kill (and anything after it) is removed."""
    if not path.is_file():
        return []
    data = path.read_bytes()
    records, good = [], 0
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break
        try:
            records.append(json.loads(line))
        except (json.JSONDecodeError, UnicodeDecodeError):
            break
        good += len(line)
    if good < len(data):
        log.info("%s: dropped %d bytes of a record cut by an interruption", path.name, len(data) - good)
        with open(path, "r+b") as f:
            f.truncate(good)
    return records


def append_record(path: Path, record: dict) -> None:
    """One JSON line written with a single append and flushed to disk."""
    line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


# --- the stages -------------------------------------------------------------------------------------------------


def _inputs_hash(info: VideoInfo, config: TrackConfig, model_path: Path, first: int, last: int) -> str:
    from ..farm.manifest import inputs_hash
    from .landmarks import PHOTO_TABLE_PATH

    return inputs_hash(format=FORMAT, video=sha256_file(info.path), mediapipe=sha256_file(model_path),
                       table=sha256_file(PHOTO_TABLE_PATH), first=first, last=last,
                       config=config.inputs())  # fmt: skip


def same_face(last: dict, centre_px: np.ndarray, width_px: float) -> bool:
    """Whether a face found at `centre_px`, `width_px` wide, is the one tracked so far (`last`: its latest
    record): its centre within one face width of the last one and its width within a factor 1.5."""
    w0 = float(last["face_width_px"])
    near = np.linalg.norm(np.asarray(centre_px) - np.asarray(last["centre_px"])) <= max(w0, width_px)
    return bool(near and 1 / 1.5 <= width_px / w0 <= 1.5)


def _landmark_stage(info, first, last, config, paths, names, progress, stats) -> list[dict]:
    from .image import PhotoLandmarker, expression_from_blendshapes

    records = read_records(paths["landmarks"])
    stats["landmarks_reused"] = len(records)  # from a previous, interrupted run
    if records and records[-1]["frame"] >= last:
        return records
    start = records[-1]["frame"] + 1 if records else first
    stats["landmarks_resumed_at"] = start if records else None
    last_face = next((r for r in reversed(records) if r["found"]), None)  # the face followed through the clip
    with PhotoLandmarker(config.mediapipe_model, min_face_px=config.min_face_px, video=config.video_mode) as finder:
        t_read = time.perf_counter()
        for frame, rgb in iter_frames(info.path, start, last):
            read_s = time.perf_counter() - t_read
            t0 = time.perf_counter()
            rec = {"frame": frame, "time_s": float(info.times_s[frame]), "found": False}
            if last_face is not None and rec["time_s"] - last_face["time_s"] > FOLLOW_S:
                last_face = None  # a face after a long gap may have moved anywhere: the largest is taken again
            try:
                face = finder(rgb, f"frame {frame}", timestamp_ms=int(round(info.times_s[frame] * 1000)),
                              near_px=None if last_face is None else last_face["centre_px"])  # fmt: skip
                centre = (face.points_px.min(0) + face.points_px.max(0)) / 2
                if last_face is not None and not same_face(last_face, centre, face.face_width_px):
                    raise LandmarkError(f"frame {frame}: only another face ({face.face_width_px:.0f} px wide at "
                                        f"{centre.round().tolist()}) than the one tracked")  # fmt: skip
            except LandmarkError as e:
                rec["reason"] = str(e)
            else:
                x0, y0 = np.floor(face.points_px.min(0)).astype(int).clip(0)
                x1, y1 = np.ceil(face.points_px.max(0)).astype(int)
                luma = rgb[y0:y1, x0:x1].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722]) / 255.0
                e0, _ = expression_from_blendshapes(face.blendshapes, names)
                rec.update(found=True, landmarks_px=face.landmarks_px.tolist(), expression0=e0.tolist(),
                           face_width_px=face.face_width_px, asymmetry=frontal_asymmetry(face.landmarks_px),
                           light=light_score(luma), faces_found=face.faces_found,
                           centre_px=centre.tolist())  # fmt: skip
                last_face = rec
            rec["seconds"] = {"read": read_s, "landmarks": time.perf_counter() - t0}
            append_record(paths["landmarks"], rec)
            records.append(rec)
            if progress:
                progress("landmarks", frame - first + 1, last - first + 1)
            t_read = time.perf_counter()
    return records


def _identity_stage(model, camera, records, config, paths, key) -> dict:
    try:
        saved = json.loads(paths["identity"].read_text())
        if saved.get("inputs") == key:
            return saved
    except (FileNotFoundError, json.JSONDecodeError):
        pass
    faced = [r for r in records if r["found"]]
    chosen = choose_keyframes(np.array([r["frame"] for r in faced]), np.array([r["asymmetry"] for r in faced]),
                              np.array([r["light"] for r in faced]), config.keyframes)  # fmt: skip
    by_frame = {r["frame"]: r for r in faced}
    fit = fit_identity(model, [np.array(by_frame[f]["landmarks_px"]) for f in chosen],
                       [np.array(by_frame[f]["expression0"]) for f in chosen], camera, chosen)  # fmt: skip
    from .photo import DEFAULT_AGE

    saved = {
        "inputs": key,
        "identity": fit.identity.tolist(),
        "age_years": DEFAULT_AGE if config.age_years is None else float(config.age_years),
        "keyframes": list(fit.keyframes),
        "keyframe_params": fit.params.tolist(),
        "keyframe_rmse_px": {"joint": list(fit.rmse_px), "each_alone": list(fit.rmse_px_single)},
        "seconds": fit.seconds,
        "camera": camera.as_dict(),
    }
    atomic_write_text(paths["identity"], json.dumps(saved, indent=1))
    return saved


def _detail_key(key: str, config: TrackConfig, checkpoint: str) -> str:
    """The detail stage's inputs: the track, its settings and the detail model (`checkpoint`: its file's SHA-256),
    so a rerun with another checkpoint fits again instead of reusing the other model's code."""
    from ..farm.manifest import inputs_hash

    return inputs_hash(track=key, keyframes=config.detail_keyframes, shading=dataclasses.asdict(config.shading),
                       checkpoint=checkpoint)  # fmt: skip


def _checkpoint_digest(detail_model) -> str:
    from ..paths import sha256_file

    source = Path(str(detail_model.source))
    return sha256_file(source) if source.is_file() else str(source)


def _detail_stage(info, model, camera, records, identity, config, paths, key, stats,
                  detail_model=None) -> dict | None:  # fmt: skip
    """z_id (and age, unless config.age_years) fitted once for the clip by the photo fit's detail step (eq. 15)
    jointly on the best config.detail_keyframes keyframes, each posed by its identity-fit pose and expression and
    lit by its own `fit_lighting`; stored in identity.json (`z_id`, `detail`) atomically, reused by a rerun. None
    when switched off; a dict with `z_id` None and a `warning` when too little of the face is usable."""
    if not config.detail:
        return None
    t0 = time.perf_counter()
    if detail_model is None:
        from ..api import DetailModel

        detail_model = DetailModel.load("default")
    load_s = time.perf_counter() - t0
    dkey = _detail_key(key, config, _checkpoint_digest(detail_model))
    saved = identity.get("detail")
    if saved is not None and saved.get("inputs") == dkey:
        stats["detail_reused"] = True
        return saved
    from scipy.spatial.transform import Rotation

    from ..errors import FitError
    from .image_light import fit_lighting
    from .photo import face_vertices
    from .shading import build_problem, fit_shading_sdvae_frames

    t_stage = time.perf_counter()
    by_frame = {r["frame"]: r for r in records}
    keys = list(identity["keyframes"])
    score = [by_frame[f]["asymmetry"] + by_frame[f]["light"] for f in keys]  # choose_keyframes' score
    best = sorted(np.argsort(score, kind="stable")[: max(1, config.detail_keyframes)].tolist())
    cfg = dataclasses.replace(config.shading, fit_age=config.shading.fit_age and config.age_years is None)
    ident = np.asarray(identity["identity"], np.float32)
    age0 = float(identity["age_years"])
    times: dict[str, float] = {}
    problems, expressions = [], []
    t0 = time.perf_counter()
    for k in best:
        p = np.asarray(identity["keyframe_params"][k], np.float64)
        _, rgb = next(iter_frames(info.path, keys[k], keys[k]))
        v = np.asarray(model.vertices(ident, p[POSE_DIMS:].astype(np.float32)), np.float64)
        verts = v @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:6]  # as photo.posed_vertices
        lighting = fit_lighting(verts, model.topology.triangles(), rgb, camera, face_vertices(model))
        problems.append(build_problem(model, verts, lighting, rgb, camera, cfg))
        expressions.append(p[POSE_DIMS:])
    times["problems"] = time.perf_counter() - t0
    times["load_detail_model"] = load_s
    t0 = time.perf_counter()
    detail: dict = {"inputs": dkey, "keyframes": [keys[k] for k in best], "age_fitted": cfg.fit_age}
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic sums: a resumed track equals an uninterrupted one (2 threads differ)
    try:
        fits = fit_shading_sdvae_frames(problems, detail_model, expressions, age0, cfg)
    except FitError as e:  # the large-scale track stands; Blender draws a code from the prior
        detail.update(z_id=None, age_years=age0, warning=f"no detail fit: {e}")
    else:
        detail.update(z_id=fits[0].code.tolist(), age_years=fits[0].age_years,
                      pairs=[f.stats["pairs"] for f in fits], evaluations=fits[0].stats["evaluations"],
                      energy=fits[0].stats["energy"],
                      pair_mse_zero=[f.stats["pair_mse_zero"] for f in fits],
                      pair_mse_fit=[f.stats["pair_mse_fit"] for f in fits],
                      map_rms_mm=[float(np.sqrt(np.mean(f.map_mm**2))) for f in fits])  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    times["fit"] = time.perf_counter() - t0
    detail["seconds"] = dict(times, total=time.perf_counter() - t_stage)
    identity.update(z_id=detail["z_id"], detail=detail)
    atomic_write_text(paths["identity"], json.dumps(identity, indent=1))
    return detail


def _fit_stage(model, camera, records, identity, config, paths, progress, stats) -> list[dict]:
    fits = read_records(paths["fits"])
    stats["fits_reused"] = len(fits)
    done = {f["frame"] for f in fits}
    todo = [r for r in records if r["frame"] not in done]
    if not todo:
        return fits
    stats["fits_resumed_at"] = todo[0]["frame"] if fits else None
    fitter = FrameFitter(model, np.array(identity["identity"]), camera, config.iterations)
    keys = np.array(identity["keyframes"])
    key_params = np.array(identity["keyframe_params"])
    prev = fits[-1] if fits else None
    with single_thread():
        _fit_frames(fitter, todo, fits, prev, keys, key_params, len(records), paths, progress)
    return fits


def _fit_frames(fitter, todo, fits, prev, keys, key_params, total, paths, progress) -> None:
    for rec in todo:
        out = {"frame": rec["frame"], "found": rec["found"]}
        if rec["found"]:
            if prev is not None and prev["found"] and prev["frame"] == rec["frame"] - 1:
                init = np.array(prev["params"])
            else:  # the first frame, or after a gap: the nearest keyframe's pose and expression
                init = key_params[int(np.argmin(np.abs(keys - rec["frame"])))]
            fit = fitter(np.array(rec["landmarks_px"]), np.array(rec["expression0"]), init)
            out.update(params=fit.params.tolist(), rmse_px=fit.rmse_px, seconds=fit.seconds)
        append_record(paths["fits"], out)
        fits.append(out)
        prev = out
        if progress:
            progress("frames", len(fits), total)


# --- the whole track --------------------------------------------------------------------------------------------


def track_video(video: str | os.PathLike, out_dir: str | os.PathLike, config: TrackConfig = TrackConfig(),
                model=None, progress: Progress | None = None, detail_model=None) -> dict:  # fmt: skip
    """Track a video into `out_dir` (resuming what a previous run there left); returns the report.
    `detail_model`: an api.DetailModel for the detail step (None: the shipped one, loaded when needed)."""
    from ..facemodel.ict import load_ict
    from .mediapipe_model import locate_face_landmarker

    t_start = time.perf_counter()
    info = probe_video(video)
    first, last = config.frames if config.frames is not None else (0, info.frame_count - 1)
    if not 0 <= first <= last:
        raise ShapeError(f"frames {first}-{last}: need 0 <= first <= last")
    if last >= info.frame_count:
        raise ShapeError(f"frames {first}-{last}: {info.path} has frames 0-{info.frame_count - 1}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / v for k, v in FILES.items()}
    key = _inputs_hash(info, config, locate_face_landmarker(config.mediapipe_model), first, last)
    manifest = {"format": FORMAT, "inputs": key, "video": info.path, "frames": [first, last], "fps": info.fps,
                "config": config.inputs()}  # fmt: skip
    if paths["manifest"].is_file():
        old = json.loads(paths["manifest"].read_text())
        if old.get("inputs") != key:
            raise InputFileError(f"{out} holds a track of {old.get('video')} frames {old.get('frames')} with other "
                                 "inputs or options: use a new --out folder, or empty this one")  # fmt: skip
    else:
        atomic_write_text(paths["manifest"], json.dumps(manifest, indent=1))
    model = model or load_ict()
    camera = Camera.for_picture(info.width, info.height, config.focal_mm)
    stats: dict = {}
    t0 = time.perf_counter()
    records = _landmark_stage(info, first, last, config, paths, list(model.expression_names), progress, stats)
    stats["landmarks_stage_s"] = time.perf_counter() - t0
    if not any(r["found"] for r in records):
        raise LandmarkError(f"no face found on frames {first}-{last} of {info.path}")
    identity = _identity_stage(model, camera, records, config, paths, key)
    detail = _detail_stage(info, model, camera, records, identity, config, paths, key, stats, detail_model)
    fits = _fit_stage(model, camera, records, identity, config, paths, progress, stats)
    t0 = time.perf_counter()
    result = smooth_and_bridge(model, camera, records, fits, identity, config)
    stats["smooth_s"] = time.perf_counter() - t0
    if config.light or config.overlay:
        from .video_overlay import frames_pass

        t0 = time.perf_counter()
        sh, light_s = frames_pass(info, first, last, model, identity, result, camera, records,
                                  paths["overlay"] if config.overlay else None, config.light)  # fmt: skip
        result["sh"], stats["light_per_frame"] = sh, _median(light_s)
        stats["light_overlay_stage_s"] = time.perf_counter() - t0
    params = params_dict(result, identity, camera, info, model, detail)
    atomic_write_text(paths["params"], json.dumps(params, indent=1))
    report = make_report(info, first, last, records, fits, identity, result, stats, time.perf_counter() - t_start,
                         detail)  # fmt: skip
    atomic_write_text(paths["report"], json.dumps(report, indent=1))
    return report


def smooth_and_bridge(model, camera, records, fits, identity, config) -> dict:
    """The per-frame parameters: One-Euro filtered over the frames with a face, then bridged over the others."""
    frames = np.array([r["frame"] for r in records])
    times = np.array([r["time_s"] for r in records])
    found = np.array([r["found"] for r in records])
    dims = POSE_DIMS + int(model.num_expressions)
    raw = np.zeros((len(records), dims))
    by_frame = {f["frame"]: f for f in fits}
    for i, r in enumerate(records):
        if r["found"]:
            raw[i] = by_frame[r["frame"]]["params"]
    smoothed = raw.copy()
    if found.any():
        smoothed[found] = one_euro_zero_phase(times[found], raw[found], config.min_cutoff_hz, config.beta)
        smoothed[:, POSE_DIMS:] = np.clip(smoothed[:, POSE_DIMS:], 0.0, 1.0)
    params = bridge(frames, found, smoothed)
    ident = np.array(identity["identity"])
    rmse = np.full(len(records), np.nan)
    for i, r in enumerate(records):
        if r["found"]:
            d = posed_landmarks_px(model, ident, params[i], camera) - np.array(r["landmarks_px"])
            rmse[i] = float(np.sqrt((d**2).sum(1).mean()))
    return {"frames": frames, "times_s": times, "found": found, "raw": raw, "params": params, "rmse_px": rmse}


def _detail_report(detail: dict | None) -> dict:
    """report.json's `detail`: the keyframes, the fitted age, the pair residual (MSE, linear colour) of the
    zero map and of the fitted one on each keyframe, the stage's seconds (when it ran, not when reused)."""
    if detail is None:
        return {"skipped": "--no-detail: no z_id (Blender draws one from the prior)"}
    keep = ("keyframes", "age_years", "age_fitted", "pairs", "pair_mse_zero", "pair_mse_fit", "map_rms_mm",
            "energy", "evaluations", "seconds", "warning")  # fmt: skip
    return {"z_id_fitted": detail["z_id"] is not None, **{k: detail[k] for k in keep if k in detail}}


def params_dict(result, identity, camera, info, model, detail: dict | None = None) -> dict:
    p = result["params"]
    age = identity["age_years"] if detail is None else detail["age_years"]
    return {
        "format": FORMAT,
        "video": info.path,
        "fps": info.fps,
        "camera": camera.as_dict(),
        "identity": identity["identity"],
        "z_id": None if detail is None else detail["z_id"],  # the detail model's identity code (bridge/photo_fit)
        "age_years": age,
        "expression_names": list(model.expression_names),
        "frames": [
            {
                "frame": int(f),
                "time_s": float(t),
                "face_found": bool(ok),
                "axis_angle_rad": p[i, :3].tolist(),
                "translation_cm": p[i, 3:6].tolist(),
                "expression": p[i, POSE_DIMS:].tolist(),
                "age_years": age,
                "landmark_rmse_px": None if not np.isfinite(result["rmse_px"][i]) else float(result["rmse_px"][i]),
                "sh": None if result.get("sh") is None else result["sh"][i].tolist(),
            }
            for i, (f, t, ok) in enumerate(zip(result["frames"], result["times_s"], result["found"], strict=True))
        ],  # fmt: skip
        "convention": "x_cam = R(axis_angle_rad) @ x_model_cm + translation_cm; camera looks along -z, y up; "
        "u = cx + f x / -z, v = cy - f y / -z (pixels, y down); frames without a face are interpolated; sh: "
        "(9, 3) 2nd-order SH light (DECA add_SHlight order, camera-space normals, linear RGB, albedo 1)",
    }


def _median(values) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else None


def make_report(info, first, last, records, fits, identity, result, stats, total_s, detail=None) -> dict:
    found = result["found"]
    rm = result["rmse_px"][found]
    raw_rmse = [f.get("rmse_px") for f in fits if f["found"]]
    per = {
        "read": _median(r["seconds"]["read"] for r in records),
        "landmarks": _median(r["seconds"]["landmarks"] for r in records),
        "fit": _median(f.get("seconds") for f in fits),
        "light": stats.get("light_per_frame"),
    }
    per_frame = sum(v for v in per.values() if v is not None)
    n = last - first + 1
    overlay = stats.get("light_overlay_stage_s")
    return {
        "video": info.path, "frames": [first, last], "fps": info.fps, "size_px": [info.width, info.height],
        "frames_tracked": n, "frames_with_face": int(found.sum()),
        "frames_without_face": [int(f) for f in result["frames"][~found]],
        "keyframes": identity["keyframes"], "keyframe_rmse_px": identity["keyframe_rmse_px"],
        "landmark_rmse_px": {"median": _median(rm), "p90": float(np.percentile(rm, 90)) if len(rm) else None,
                             "max": float(rm.max()) if len(rm) else None, "median_unsmoothed": _median(raw_rmse)},
        "seconds_per_frame_median": dict(per, light_and_overlay_pass=None if overlay is None else overlay / n),
        "seconds_per_frame_after_identity": per_frame,
        "target_s_per_frame": TARGET_S_PER_FRAME, "within_target": per_frame <= TARGET_S_PER_FRAME,
        "detail": _detail_report(detail),
        "time_s": {"identity_fit": identity["seconds"],
                   **({} if detail is None else {"detail_fit": detail["seconds"]["total"]}),
                   **{k: v for k, v in stats.items() if k.endswith("_s")},
                   "this_run_total": total_s},
        "resumed": {k: v for k, v in stats.items() if k.endswith(("resumed_at", "reused"))},
    }  # fmt: skip
