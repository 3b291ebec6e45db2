"""Landmark files for `fit-scan --landmarks`: the 68 Multi-PIE points in the scan's own space and unit.

Accepted: `.txt`/`.csv` (68 rows of x y z, spaces or commas, `nan` for an unknown point), `.npy` (68, 3), and
`.json`: a list of 68 [x, y, z] (null for unknown), {"points": [...]}, or named points {"name": [x, y, z]} with
the names of `LANDMARK_NAMES` (or "0".."67"); names not given are unknown.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputFileError

NUM_LANDMARKS = 68
_GROUPS = (("jaw", 17), ("right_brow", 5), ("left_brow", 5), ("nose_bridge", 4), ("nose_base", 5),
           ("right_eye", 6), ("left_eye", 6), ("outer_lip", 12), ("inner_lip", 8))  # fmt: skip
# Multi-PIE order ("right" is the subject's right, the image's left), numbered from 1 within a group.
LANDMARK_NAMES: tuple[str, ...] = tuple(f"{g}_{k + 1}" for g, n in _GROUPS for k in range(n))
FORMATS = (".txt", ".csv", ".npy", ".json")


def read_landmarks(path) -> np.ndarray:
    """(68, 3) float64 landmarks from a file; NaN rows are unknown points. InputFileError for anything else."""
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"landmarks file not found at {p}: give a {'/'.join(FORMATS)} file with 68 points")
    ext = p.suffix.lower()
    try:
        if ext == ".npy":
            pts = np.load(p, allow_pickle=False)
        elif ext in (".txt", ".csv"):
            text = p.read_text(encoding="utf-8").replace(",", " ")
            rows = [r.split() for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#")]
            pts = np.array([[float(x) for x in r] for r in rows], dtype=np.float64)
        elif ext == ".json":
            pts = _from_json(json.loads(p.read_text(encoding="utf-8")), p)
        else:
            raise InputFileError(f"{p.name}: landmarks must be one of {', '.join(FORMATS)}, got {ext!r}")
    except (ValueError, OSError) as e:
        raise InputFileError(f"cannot read landmarks {p}: {e}; expected 68 rows of x y z") from e
    return check_landmarks(pts, str(p))


def _from_json(data, p: Path) -> np.ndarray:
    if isinstance(data, dict) and "points" in data:
        data = data["points"]
    if isinstance(data, list):
        return np.array([[np.nan] * 3 if r is None else r for r in data], dtype=np.float64)
    if isinstance(data, dict):
        pts = np.full((NUM_LANDMARKS, 3), np.nan)
        index = {n: k for k, n in enumerate(LANDMARK_NAMES)} | {str(k): k for k in range(NUM_LANDMARKS)}
        unknown = sorted(set(data) - set(index))
        if unknown:
            raise InputFileError(
                f"{p.name}: unknown landmark names {unknown[:5]}; use Multi-PIE names such as "
                f"{LANDMARK_NAMES[0]}, {LANDMARK_NAMES[30]}, {LANDMARK_NAMES[36]} or indices 0-67"
            )
        for name, value in data.items():
            if value is not None:
                pts[index[name]] = value
        return pts
    raise InputFileError(f"{p.name}: expected a list of 68 points, {{'points': [...]}} or named points")


def check_landmarks(points, what: str = "landmarks") -> np.ndarray:
    """Validate a (68, 3) array (NaN rows allowed, other non-finite values not)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape != (NUM_LANDMARKS, 3):
        raise InputFileError(f"{what}: expected {NUM_LANDMARKS} points of x, y, z (68, 3), got shape {pts.shape}")
    partial = np.isnan(pts).any(axis=1) & ~np.isnan(pts).all(axis=1)
    if partial.any() or np.isinf(pts).any():
        raise InputFileError(f"{what}: points {np.flatnonzero(partial | np.isinf(pts).any(1)).tolist()} are partly "
                             "unknown or infinite; give all three coordinates or none (NaN/null)")  # fmt: skip
    return pts


def write_landmarks(path, points) -> Path:
    """Write (68, 3) landmarks as JSON named points (NaN as null), atomically."""
    from ..paths import atomic_write_text

    pts = check_landmarks(points)
    data = {n: (None if np.isnan(p).any() else [float(x) for x in p]) for n, p in zip(LANDMARK_NAMES, pts, strict=True)}
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")
    return Path(path)
