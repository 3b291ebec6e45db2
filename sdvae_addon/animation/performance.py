"""Facial performances: expression-coefficient tracks read from Live Link Face CSV, plain CSV and JSON files.

A `Performance` holds one track per expression of the target face model, sampled at the source's times; the
Blender layer turns it into shape-key keyframes with `Performance.keyframes(scene_fps)`. Source columns are
matched to the model's expression names by `arkit_to_model_name`, which accepts Apple ARKit's PascalCase names as
Live Link Face writes them (EyeBlinkLeft), their camelCase form (eyeBlinkLeft) and the model's own spelling
(eyeBlink_L). Columns that match nothing (TongueOut, head and eye rotations) are kept in `Performance.ignored`.
Values are read as they are (NaN and infinity are rejected); `Performance.clamped` limits them to a face model's
range and counts what it changed.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
import numbers
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputFileError, ShapeError

log = logging.getLogger(__name__)

STANDARD_FPS = (24, 25, 30, 48, 50, 60)  # the capture rates an inferred rate is rounded up to
DEFAULT_FPS = 30.0  # the rate of frame numbers in plain files that do not state one
_DAY_S = 86400.0
# The header Live Link Face (iOS) writes: timecode, count, ARKit's 52 blendshapes, head and eye rotations.
LIVE_LINK_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,"
    "EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,"
    "EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,"
    "MouthRight,MouthLeft,MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,"
    "MouthDimpleRight,MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,"
    "MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,"
    "CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,"
    "LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll"
)
_TIMECODE = re.compile(r"^(\d{1,2}):(\d{2}):(\d{2})[:;](\d{1,3})(\.\d*)?$")
_TIMECODE_FORMAT = "HH:MM:SS:FF.fff (e.g. 10:24:33:12.345: FF is the frame at the capture rate, .fff a sub-frame)"
_LIVE_LINK_META = ("timecode", "blendshapecount")  # Live Link columns that are neither mapped nor "ignored"
_FRAME_KEYS = ("frame",)
_TIME_KEYS = ("time", "seconds", "time_s")
_SIDES = (("left", "l"), ("right", "r"), ("_l", "l"), ("_r", "r"))


@dataclass(frozen=True)
class Performance:
    """Expression coefficients over time, for the expressions of a target model that the source has data for.

    times_s: (N,) float64 seconds from the first sample, non-decreasing.
    names: the target model's expression names that have data, in the model's order.
    values: (N, len(names)) float32 coefficients (unitless, not clamped).
    fps: the source's sample rate in Hz (for Live Link Face: the capture rate of the timecode's frames).
    source: the file the performance was read from.
    ignored: source columns that map to no expression of the model (TongueOut, HeadYaw, LeftEyeYaw, ...).
    """

    times_s: np.ndarray
    names: tuple[str, ...]
    values: np.ndarray
    fps: float
    source: str
    ignored: tuple[str, ...] = ()

    def __post_init__(self):
        times = np.array(self.times_s, dtype=np.float64)
        values = np.array(self.values, dtype=np.float32)
        if times.ndim != 1 or values.shape != (times.shape[0], len(self.names)):
            raise ShapeError(
                f"Performance needs times_s (N,) and values (N, {len(self.names)}) for {len(self.names)} names; "
                f"got {times.shape} and {values.shape}"
            )
        times.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "values", values)

    def keyframes(self, scene_fps: float, start_frame: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Scene frame numbers (N,) float64 = start_frame + times_s * scene_fps, and the (N, E) float32 values."""
        if not (math.isfinite(scene_fps) and scene_fps > 0):
            raise ValueError(f"scene_fps must be a positive number of frames per second, got {scene_fps!r}")
        return start_frame + self.times_s * float(scene_fps), self.values

    def frame_range(self, scene_fps: float, start_frame: int = 1) -> tuple[int, int]:
        """The scene frames the take covers: start_frame to the frame its last sample falls in (a 4 s take at
        24 fps from frame 1 covers 1-96, even when its last sample lies between frames 96 and 97)."""
        frames, _ = self.keyframes(scene_fps, start_frame)
        return int(start_frame), int(math.floor(frames[-1] + 1e-6))

    def clamped(self, lo, hi) -> tuple[Performance, int]:
        """The performance with each expression's values clamped to [lo, hi] ((E,) per name, or scalars: the face
        model's range), and how many values that changed."""
        n = len(self.names)
        lo = np.broadcast_to(np.asarray(lo, np.float32), (n,))
        hi = np.broadcast_to(np.asarray(hi, np.float32), (n,))
        values = np.clip(self.values, lo, hi)
        return dataclasses.replace(self, values=values), int(np.count_nonzero(values != self.values))


def arkit_to_model_name(arkit: str, names: Sequence[str]) -> list[str]:
    """The model expressions that the source column `arkit` drives; [] when none (the column is then ignored).

    Matching is case-insensitive: the exact name first (eyeBlink_L, jawOpen, MouthLeft -> mouthLeft), then a
    side suffix Left/Right/_L/_R turned into the model's (EyeBlinkLeft, eyeBlinkLeft -> eyeBlink_L). A name
    without a side that the model splits maps to each side it has: ARKit's CheekPuff -> cheekPuff_L, cheekPuff_R
    and BrowInnerUp -> browInnerUp_L, browInnerUp_R.
    """
    key = arkit.strip().lower()
    if not key:
        return []
    index = {n.lower(): n for n in names}
    if key in index:
        return [index[key]]
    for suffix, side in _SIDES:
        if key.endswith(suffix) and len(key) > len(suffix):
            base = key[: -len(suffix)].rstrip("_")
            for candidate in (f"{base}_{side}", base + ("left" if side == "l" else "right")):
                if candidate in index:
                    return [index[candidate]]
            return []
    return [index[k] for k in (f"{key}_l", f"{key}_r") if k in index]


def read_performance(path: str | Path, names: Sequence[str], fps: float | None = None) -> Performance:
    """Read any supported file: Live Link Face CSV (header starts with Timecode), plain CSV or JSON.

    `.json` (or text starting with "{") is read by `read_coefficients` as JSON; a CSV whose first column is
    Timecode by `read_live_link_csv`; any other CSV by `read_coefficients`. `fps` is passed on to the reader.
    """
    path = Path(path)
    text = _read_text(path)
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        return _coefficients_json(text, path, names, fps)
    rows = _csv_rows(text)
    if rows and rows[0][1][0].strip().lower() == "timecode":
        return _live_link(rows, path, names, fps)
    return _coefficients_csv(rows, path, names, fps)


def read_live_link_csv(path: str | Path, names: Sequence[str], fps: float | None = None) -> Performance:
    """Read a CSV recorded by Epic's Live Link Face app (ARKit mode) into a `Performance` for `names`.

    Header: `Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,...`.
    A timecode `HH:MM:SS:FF.fff` is the time of day plus FF frames at the capture rate and a sub-frame fraction
    .fff, so a row's time is h*3600 + m*60 + s + (FF + 0.fff) / fps seconds. Rows are sorted by time; a timecode
    that goes back by more than 12 hours is taken to have crossed midnight (24 h are added).

    fps: the capture rate (Live Link Face records at 60 or 30 Hz, its "Capture frame rate" setting). When None
    it is inferred from the timecodes: FF counts 0 .. rate-1, so the rate is at least the largest FF + 1, and
    it is rounded up to the next standard rate of 24, 25, 30, 48, 50, 60 (a larger count is used as it is). A
    recording shorter than a second may never reach the highest frame number and then infers too low a rate:
    pass fps for short clips.
    """
    path = Path(path)
    return _live_link(_csv_rows(_read_text(path)), path, names, fps)


def read_coefficients(path: str | Path, names: Sequence[str], fps: float | None = None) -> Performance:
    """Read a plain coefficient file, chosen by suffix: `.csv` or `.json`.

    CSV: a header row whose first column is `frame` or `time` (also `seconds`, `time_s`) and whose other columns
    are expression names in any spelling `arkit_to_model_name` accepts, e.g.
        frame,eyeBlink_L,EyeBlinkRight,jawOpen
        1,0.0,0.0,0.25
    Frame numbers are at `fps` (30 when None), so times_s = (frame - first frame) / fps. Times are in seconds
    (times_s = time - first time); with fps None the rate is taken from the median sample spacing.

    JSON, either of two forms ("fps" optional, 30 when absent; an fps argument overrides it):
        {"fps": 30, "names": ["eyeBlink_L", ...], "frames": [1, 2, ...], "values": [[0.5, ...], ...]}
        {"fps": 30, "frames": [{"frame": 1, "eyeBlink_L": 0.5, ...}, {"frame": 2, ...}, ...]}
    In the first, values holds one row per frame number in "frames" and one column per entry of "names"; in the
    second every frame object carries its frame number and the same expression keys.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json"):
        raise InputFileError(f"{path}: unsupported coefficient file type {suffix!r}; expected a .csv or .json file")
    text = _read_text(path)
    if suffix == ".json":
        return _coefficients_json(text, path, names, fps)
    return _coefficients_csv(_csv_rows(text), path, names, fps)


# ---------------------------------------------------------------------------------------------------------------
# Readers


def _live_link(rows: list[tuple[int, list[str]]], path: Path, names: Sequence[str], fps: float | None) -> Performance:
    _check_fps_arg(fps)
    if not rows:
        raise InputFileError(f"{path} is empty; expected a Live Link Face CSV with a Timecode,... header row")
    header = [h.strip() for h in rows[0][1]]
    lower = [h.lower() for h in header]
    if "timecode" not in lower:
        raise InputFileError(
            f"{path} has no Timecode column (header starts {','.join(header[:4])}); expected a Live Link Face CSV "
            "(Timecode,BlendShapeCount,EyeBlinkLeft,...); a frame/time file is read by read_coefficients"
        )
    tc_col = lower.index("timecode")
    data_cols = [i for i, h in enumerate(lower) if h not in _LIVE_LINK_META]
    out_names, src_cols, ignored = _map_columns(header, data_cols, names, path)
    body = rows[1:]
    if not body:
        raise InputFileError(f"{path} has a header but no data rows")

    parts = np.empty((len(body), 5), dtype=np.float64)  # h, m, s, FF, sub-frame fraction
    for k, (line, row) in enumerate(body):
        row = _fit_row(row, len(header), line, path)
        parts[k] = _parse_timecode(row[tc_col], line, path)
    values = _parse_values(body, src_cols, header, path)

    frames = parts[:, 3]
    if fps is None:
        fps = _infer_live_link_fps(frames, parts[:, :3], path)
    elif frames.max() >= fps:
        k = int(np.argmax(frames))
        raise InputFileError(
            f"{path} row {body[k][0]}: timecode frame {int(frames[k])} is not below the given rate {fps:g} fps; "
            "pass the capture rate the file was recorded at (e.g. 60) or fps=None to infer it"
        )
    clock_s = parts[:, 0] * 3600.0 + parts[:, 1] * 60.0 + parts[:, 2] + (parts[:, 3] + parts[:, 4]) / fps
    return _performance(_unwrap_midnight(clock_s), values, out_names, float(fps), path, ignored)


def _coefficients_csv(
    rows: list[tuple[int, list[str]]], path: Path, names: Sequence[str], fps: float | None
) -> Performance:
    _check_fps_arg(fps)
    if not rows:
        raise InputFileError(f"{path} is empty; expected a header row such as frame,eyeBlink_L,jawOpen")
    header = [h.strip() for h in rows[0][1]]
    first = header[0].lower()
    if first == "timecode":
        raise InputFileError(f"{path} is a Live Link Face CSV (first column Timecode): read it with read_performance")
    if first not in _FRAME_KEYS + _TIME_KEYS:
        raise InputFileError(
            f"{path}: the first column is {header[0]!r}; expected 'frame' (frame numbers) or 'time' (seconds), "
            "followed by one column per expression, e.g. frame,eyeBlink_L,jawOpen"
        )
    out_names, src_cols, ignored = _map_columns(header, range(1, len(header)), names, path)
    body = rows[1:]
    if not body:
        raise InputFileError(f"{path} has a header but no data rows")
    body = [(line, _fit_row(row, len(header), line, path)) for line, row in body]
    keys = _parse_values(body, [0], header, path)[:, 0]
    values = _parse_values(body, src_cols, header, path)
    if first in _FRAME_KEYS:
        rate = DEFAULT_FPS if fps is None else float(fps)
        return _performance(keys / rate, values, out_names, rate, path, ignored)
    rate = _rate_from_spacing(keys) if fps is None else float(fps)
    return _performance(keys, values, out_names, rate, path, ignored)


def _coefficients_json(text: str, path: Path, names: Sequence[str], fps: float | None) -> Performance:
    _check_fps_arg(fps)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputFileError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from e
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise InputFileError(
            f'{path}: expected a JSON object with a non-empty "frames" list, '
            '{"fps": 30, "names": [...], "frames": [1, 2, ...], "values": [[...], ...]} '
            'or {"fps": 30, "frames": [{"frame": 1, "eyeBlink_L": 0.5, ...}, ...]}'
        )
    rate = fps if fps is not None else data.get("fps", DEFAULT_FPS)
    if not (_is_number(rate) and math.isfinite(rate) and rate > 0):
        raise InputFileError(f'{path}: "fps" must be a positive number of frames per second, got {rate!r}')
    frames = data["frames"]
    if "names" in data or "values" in data:
        columns, table = _json_table(data, path)
    else:
        columns, table = _json_records(frames, path)
    out_names, src_cols, ignored = _map_columns(columns, range(1, len(columns)), names, path)
    table = np.asarray(table, dtype=np.float64)
    if not np.isfinite(table).all():
        k, c = np.argwhere(~np.isfinite(table))[0]
        raise InputFileError(f"{path}: frame entry {k + 1}, {columns[c]!r} is {table[k, c]}; expected a finite number")
    return _performance(table[:, 0] / rate, table[:, src_cols], out_names, float(rate), path, ignored)


def _json_table(data: dict, path: Path) -> tuple[list[str], list[list[float]]]:
    """Form 1: parallel "names", "frames" (numbers) and "values" (one row per frame); columns[0] is "frame"."""
    cols, frames, values = data.get("names"), data["frames"], data.get("values")
    if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
        raise InputFileError(f'{path}: "names" must be a list of expression names (strings)')
    if not isinstance(values, list) or len(values) != len(frames):
        got = len(values) if isinstance(values, list) else type(values).__name__
        raise InputFileError(f'{path}: "values" must hold one row per frame ({len(frames)} frames), got {got}')
    table = []
    for k, (frame, row) in enumerate(zip(frames, values, strict=True)):
        if not _is_number(frame):
            raise InputFileError(f"{path}: frames[{k}] is {frame!r}; expected a frame number")
        if not isinstance(row, list) or len(row) != len(cols):
            raise InputFileError(f"{path}: values[{k}] must be a list of {len(cols)} numbers, one per name")
        for c, v in enumerate(row):
            if not _is_number(v):
                raise InputFileError(f"{path}: values[{k}][{c}] ({cols[c]!r}) is {v!r}; expected a number")
        table.append([frame, *row])
    return ["frame", *cols], table


def _json_records(frames: list, path: Path) -> tuple[list[str], list[list[float]]]:
    """Form 2: one object per frame with its "frame" number and expression keys; columns[0] is "frame"."""
    cols: list[str] = []
    for k, entry in enumerate(frames):
        if not isinstance(entry, dict) or "frame" not in entry:
            raise InputFileError(f'{path}: frames[{k}] must be an object with a "frame" number and expression keys')
        cols.extend(c for c in entry if c != "frame" and c not in cols)
    table = []
    for k, entry in enumerate(frames):
        missing = [c for c in cols if c not in entry]
        if missing:
            raise InputFileError(f"{path}: frames[{k}] lacks {', '.join(missing)}; give every frame the same keys")
        row = [entry["frame"], *(entry[c] for c in cols)]
        for c, v in zip(["frame", *cols], row, strict=True):
            if not _is_number(v):
                raise InputFileError(f"{path}: frames[{k}] {c!r} is {v!r}; expected a number")
        table.append(row)
    return ["frame", *cols], table


# ---------------------------------------------------------------------------------------------------------------
# Helpers


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")  # utf-8-sig drops the BOM that Excel and some apps write
    except FileNotFoundError as e:
        raise InputFileError(f"performance file not found: {path}; check the path") from e
    except IsADirectoryError as e:
        raise InputFileError(f"{path} is a folder; expected a .csv or .json performance file") from e
    except UnicodeDecodeError as e:
        raise InputFileError(f"{path} is not UTF-8 text (byte {e.start}); export it as UTF-8 CSV or JSON") from e
    except OSError as e:
        raise InputFileError(f"cannot read {path}: {e.strerror}") from e


def _csv_rows(text: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the non-blank rows; CRLF and LF both work (the csv module reads either)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    return [(reader.line_num, row) for row in reader if any(f.strip() for f in row)]


def _fit_row(row: list[str], width: int, line: int, path: Path) -> list[str]:
    """The row cut to the header's width; a trailing empty field (a final comma) is tolerated."""
    if len(row) > width and not any(f.strip() for f in row[width:]):
        row = row[:width]
    if len(row) != width:
        raise InputFileError(f"{path} row {line} has {len(row)} fields but the header has {width}")
    return row


def _map_columns(
    header: Sequence[str], cols: Sequence[int], names: Sequence[str], path: Path
) -> tuple[tuple[str, ...], list[int], tuple[str, ...]]:
    """Target names with data (model order), the source column of each, and the unmapped source columns."""
    source_of: dict[str, int] = {}
    ignored = []
    for i in cols:
        targets = arkit_to_model_name(header[i], names)
        if not targets:
            ignored.append(header[i])
        for t in targets:
            if t in source_of:
                raise InputFileError(
                    f"{path}: columns {header[source_of[t]]!r} and {header[i]!r} both give expression {t!r}; "
                    "keep one of them"
                )
            source_of[t] = i
    if not source_of:
        shown = ", ".join(header[i] for i in list(cols)[:6]) or "none"
        raise InputFileError(
            f"{path}: no column maps to an expression of the face model (columns: {shown}); expected ARKit names "
            "such as EyeBlinkLeft or the model's names such as eyeBlink_L"
        )
    out = tuple(n for n in names if n in source_of)
    return out, [source_of[n] for n in out], tuple(ignored)


def _parse_values(
    body: list[tuple[int, list[str]]], cols: Sequence[int], header: Sequence[str], path: Path
) -> np.ndarray:
    """(N, len(cols)) float64 of the given columns; the first bad or non-finite cell is reported by row and column."""
    cells = [[row[c] for c in cols] for _, row in body]
    try:
        out = np.array(cells, dtype=np.float64).reshape(len(body), len(cols))
    except ValueError:
        for (line, _), vals in zip(body, cells, strict=True):
            for c, v in zip(cols, vals, strict=True):
                try:
                    float(v)
                except ValueError:
                    raise InputFileError(
                        f"{path} row {line}, column {header[c]!r}: {v!r} is not a number; expected a decimal number"
                    ) from None
        raise
    bad = ~np.isfinite(out)
    if bad.any():
        k, c = np.argwhere(bad)[0]
        raise InputFileError(f"{path} row {body[k][0]}, column {header[cols[c]]!r}: {out[k, c]} is not a finite number")
    return out


def _parse_timecode(text: str, line: int, path: Path) -> tuple[float, float, float, float, float]:
    m = _TIMECODE.match(text.strip())
    if m is None or int(m[1]) > 23 or int(m[2]) > 59 or int(m[3]) > 59:
        raise InputFileError(f"{path} row {line}: timecode {text!r} is malformed; expected {_TIMECODE_FORMAT}")
    fraction = float("0" + m[5]) if m[5] else 0.0
    return float(m[1]), float(m[2]), float(m[3]), float(m[4]), fraction


def _infer_live_link_fps(frames: np.ndarray, hms: np.ndarray, path: Path) -> float:
    count = int(frames.max()) + 1
    rate = next((r for r in STANDARD_FPS if r >= count), count)
    if (hms == hms[0]).all():
        log.warning("%s spans less than a second; the inferred rate %d fps may be too low: pass fps", path, rate)
    return float(rate)


def _unwrap_midnight(clock_s: np.ndarray) -> np.ndarray:
    """Clock times in file order with 24 h added after every backwards jump of more than 12 h."""
    jumps = np.diff(clock_s) < -_DAY_S / 2
    return clock_s + _DAY_S * np.concatenate([[0], np.cumsum(jumps)])


def _rate_from_spacing(times_s: np.ndarray) -> float:
    steps = np.diff(np.sort(times_s))
    steps = steps[steps > 0]
    return float(round(1.0 / np.median(steps), 3)) if steps.size else DEFAULT_FPS


def _performance(
    times_s: np.ndarray,
    values: np.ndarray,
    names: tuple[str, ...],
    fps: float,
    path: Path,
    ignored: tuple[str, ...],
) -> Performance:
    order = np.argsort(times_s, kind="stable")
    times_s = times_s[order]
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf: refused just below, by name
        values32 = values[order].astype(np.float32)
    if not np.isfinite(values32).all():
        k, c = np.argwhere(~np.isfinite(values32))[0]
        raise InputFileError(f"{path}: a value of {names[c]!r} ({values[order][k, c]}) does not fit in float32")
    return Performance(times_s - times_s[0], names, values32, fps, str(path), ignored)


def _check_fps_arg(fps: float | None) -> None:
    if fps is not None and not (_is_number(fps) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be None or a positive number of frames per second, got {fps!r}")


def _is_number(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)
