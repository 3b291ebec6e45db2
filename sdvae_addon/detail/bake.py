"""Baking detail maps to files: float EXR, FaceScape 16-bit PNG and a tangent-space normal PNG, per frame.

File conventions (the same top/bottom rule as `mapio`):
- In memory row 0 is v = 0, the image bottom (Blender's `img.pixels`). Every file stores the **top row first**
  (v = 1), so images look upright in viewers, game engines and Blender alike: `mapio.write_exr`/`write_png16`
  flip the rows, and so does `write_normal_png`.
- OpenCV orders colour channels B, G, R, and its array row 0 is the file's top row. `write_normal_png` therefore
  writes `normal01[::-1, :, ::-1]`; reading back with `cv2.imread(p, cv2.IMREAD_UNCHANGED)[::-1, :, ::-1]`
  gives the RGB array with row 0 = v = 0 again.
- Frame sequences are named `<prefix>_0001.exr`: the frame number zero-padded to 4 digits, as Blender's `####`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import InputFileError, MissingDependencyError, SdvaeError, ShapeError
from ..paths import atomic_write_bytes
from .mapio import FACESCAPE_SCALE_MM, sidecar_path, validate_map, write_exr, write_png16
from .normalmap import CONVENTIONS, tangent_normal_map, texel_size_mm

log = logging.getLogger(__name__)

FRAME_DIGITS = 4  # Blender's default '####' padding


def write_normal_png(path: str | os.PathLike, normal01, bits: int = 16) -> Path:
    """Write an (H, W, 3) RGB image in [0, 1] (row 0 = v = 0) as an 8- or 16-bit RGB PNG, atomically.

    The rows are flipped so the file's first row is v = 1 (upright in image viewers) and RGB is reordered to
    OpenCV's BGR; code = round(value * (2**bits - 1)).
    Raises:
        ShapeError: not (H, W, 3), non-finite, outside [0, 1], or bits not 8 or 16.
        InputFileError: not a .png name, the target is a folder, or the file cannot be written.
        MissingDependencyError: OpenCV is not installed.
    """
    if bits not in (8, 16):
        raise ShapeError(f"write_normal_png bits must be 8 or 16, got {bits!r}")
    path = _target(path, ".png", "write_normal_png")
    arr = np.asarray(normal01)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0 or arr.dtype.kind not in "iuf":
        raise ShapeError(
            f"normal image for {path.name} must be a real (H, W, 3) RGB array, got {arr.shape} {arr.dtype}"
        )
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ShapeError(f"normal image for {path.name} holds NaN or infinity; expected values in [0, 1]")
    if arr.min() < -1e-6 or arr.max() > 1 + 1e-6:
        raise ShapeError(
            f"normal image for {path.name} spans {arr.min():.4g}..{arr.max():.4g}; expected [0, 1] "
            "(encode a unit normal n as n * 0.5 + 0.5, as tangent_normal_map does)"
        )
    top = (1 << bits) - 1
    codes = np.rint(np.clip(arr, 0.0, 1.0) * top).astype(np.uint16 if bits == 16 else np.uint8)
    bgr_top_first = np.ascontiguousarray(codes[::-1, :, ::-1])  # file row 0 = v = 1; OpenCV wants B, G, R
    cv2 = _cv2()
    ok, buf = cv2.imencode(".png", bgr_top_first)
    if not ok:
        raise InputFileError(f"OpenCV could not encode {path.name} as a {bits}-bit PNG")
    try:
        atomic_write_bytes(path, buf.tobytes())
    except OSError as e:
        raise InputFileError(f"cannot write {path}: {e}; check that the folder is writable and has space") from e
    return path


def bake_map(
    map_mm,
    stem: str | os.PathLike,
    *,
    exr: bool = True,
    png16: bool = True,
    normal: str | None = "OPENGL",
    texel_mm=None,
    png_scale_mm: float = FACESCAPE_SCALE_MM,
    normal_bits: int = 16,
) -> dict[str, Path]:
    """Write one detail map as `stem.exr`, `stem.png` (+ `stem.png.json`) and `stem_normal.png`.

    Args:
        map_mm: (H, W) displacement in mm, row 0 = v = 0; validated before anything is written.
        stem: the path without extension; its folder is created when missing.
        exr, png16: write the float32 EXR (channel Y) / the FaceScape 16-bit PNG with its scale sidecar.
        normal: "OPENGL" or "DIRECTX" to write the tangent-space normal PNG, None to skip it.
        texel_mm: (H, W, 2) or (2,) mm per texel for the normal map; None computes it from the ICT-FaceKit
            neutral face at the map's size (square maps only; loads the face model).
        png_scale_mm: the 16-bit PNG's +- range in mm (values beyond it are clipped, with a logged warning).
        normal_bits: 8 or 16.
    Returns:
        The written paths under the keys "exr", "png", "png_sidecar", "normal" (only those written).
    Raises:
        ShapeError: a bad map (wrong shape, NaN/infinity), texel_mm or convention.
        InputFileError: the folder is a file, a target is a folder, or a file cannot be written.
        SdvaeError: nothing to write (every output switched off).
    """
    if not (exr or png16 or normal is not None):
        raise SdvaeError("bake_map has nothing to write: exr, png16 and normal are all off; enable one")
    if normal is not None and normal not in CONVENTIONS:
        raise ShapeError(f"normal must be one of {CONVENTIONS} or None, got {normal!r}")
    if normal_bits not in (8, 16):
        raise ShapeError(f"normal_bits must be 8 or 16, got {normal_bits!r}")
    if png16 and not (isinstance(png_scale_mm, (int, float)) and 0 < png_scale_mm < float("inf")):
        raise ShapeError(f"png_scale_mm must be a positive, finite number of millimetres, got {png_scale_mm!r}")
    stem = Path(stem)
    if not stem.name:
        raise InputFileError(f"bake_map needs a file stem (a path without extension), got {str(stem)!r}")
    arr = validate_map(map_mm, what=f"map for {stem.name}")
    normal01 = None
    if normal is not None:
        if texel_mm is None:
            texel_mm = _default_texel_mm(arr.shape)
        normal01 = tangent_normal_map(arr, texel_mm, normal)
    _ensure_folder(stem.parent)
    out: dict[str, Path] = {}
    if exr:
        out["exr"] = write_exr(_target(stem.with_name(stem.name + ".exr"), ".exr", "bake_map"), arr)
    if png16:
        png = _target(stem.with_name(stem.name + ".png"), ".png", "bake_map")
        write_png16(png, arr, scale_mm=png_scale_mm)
        out["png"] = png
        out["png_sidecar"] = sidecar_path(png)
    if normal01 is not None:
        out["normal"] = write_normal_png(stem.with_name(stem.name + "_normal.png"), normal01, bits=normal_bits)
    return out


def frame_stem(directory: str | os.PathLike, prefix: str, frame: int) -> Path:
    """`directory/prefix_0001`: the file stem of a frame, zero-padded to 4 digits (more digits past 9999)."""
    return Path(directory) / f"{prefix}_{frame:0{FRAME_DIGITS}d}"


def bake_sequence(
    frames: Iterable[tuple[int, np.ndarray]], directory: str | os.PathLike, prefix: str, **kw
) -> list[Path]:
    """Bake (frame number, (H, W) mm map) pairs as `directory/prefix_0001.exr` etc. with `bake_map`.

    The folder is created when missing. Frames are written as they come (an error mid-way leaves the earlier
    frames on disk). With a normal map and no `texel_mm`, the texel sizes are computed once per map size.
    Args:
        frames: (frame, map_mm) pairs; frame numbers are non-negative ints, each used once.
        prefix: the file-name prefix (no folder separators).
        **kw: `bake_map`'s keyword arguments (exr, png16, normal, texel_mm, png_scale_mm, normal_bits).
    Returns:
        Every written path, frame by frame, in `bake_map`'s order (exr, png, png_sidecar, normal).
    Raises:
        InputFileError: the directory exists and is not a folder; a bad prefix.
        ShapeError: a bad or repeated frame number, or a bad map.
    """
    if (
        not isinstance(prefix, str)
        or not prefix
        or any(s in prefix for s in ("/", "\\", os.sep))
        or prefix in (".", "..")
    ):
        raise InputFileError(f"bake_sequence prefix must be a plain file-name prefix, got {prefix!r}")
    directory = Path(directory)
    _ensure_folder(directory)
    texel_by_shape: dict[tuple[int, int], np.ndarray] = {}
    seen: set[int] = set()
    written: list[Path] = []
    for item in frames:
        try:
            frame, map_mm = item
        except (TypeError, ValueError):
            raise ShapeError(f"bake_sequence frames must be (frame, map_mm) pairs, got {type(item).__name__}") from None
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or frame < 0:
            raise ShapeError(f"frame numbers must be non-negative integers, got {frame!r}")
        frame = int(frame)
        if frame in seen:
            raise ShapeError(f"frame {frame} appears twice in the sequence; each frame number is written once")
        seen.add(frame)
        frame_kw = dict(kw)
        if frame_kw.get("normal", "OPENGL") is not None and frame_kw.get("texel_mm") is None:
            shape = np.shape(map_mm)
            if len(shape) == 2 and shape not in texel_by_shape:
                texel_by_shape[shape] = _default_texel_mm(shape)
            frame_kw["texel_mm"] = texel_by_shape.get(shape)
        written.extend(bake_map(map_mm, frame_stem(directory, prefix, frame), **frame_kw).values())
    return written


def _default_texel_mm(shape: tuple[int, ...]) -> np.ndarray:
    """Texel sizes of the ICT-FaceKit neutral face for a square map of this shape."""
    if len(shape) != 2 or shape[0] != shape[1]:
        raise ShapeError(
            f"the map is {'x'.join(map(str, shape))}; texel sizes from the face model need a square map: "
            "pass texel_mm ((H, W, 2) mm per texel) for other sizes"
        )
    from ..facemodel.ict import load_ict

    return texel_size_mm(load_ict(None), int(shape[0]))


def _ensure_folder(folder: Path) -> None:
    if folder.exists() and not folder.is_dir():
        raise InputFileError(f"cannot write into {folder}: it exists and is not a folder; choose another folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputFileError(f"cannot create the folder {folder}: {e}; check the path and permissions") from e


def _target(path: str | os.PathLike, suffix: str, who: str) -> Path:
    path = Path(path)
    if path.suffix.lower() != suffix:
        raise InputFileError(f"{who} writes {suffix} files, got {path}; use a name ending in {suffix}")
    if path.is_dir():
        raise InputFileError(f"cannot write {path}: a folder of that name exists; remove it or choose another name")
    return path


def _cv2():
    try:
        import cv2
    except ImportError:
        raise MissingDependencyError(
            "writing normal-map PNGs needs OpenCV: pip install opencv-python (or opencv-contrib-python)"
        ) from None
    return cv2
