"""Displacement-map files: float32 EXR and FaceScape-style 16-bit PNG, read and written in millimetres.

Conventions:
- In memory a map is a (H, W) float32 array in millimetres whose **row 0 is v = 0, the image bottom**, as in
  Blender (`img.pixels` row 0 is the bottom). Files store the top row first (v = 1), so every read and write
  flips the rows. FaceScape's `row = H - v*H, col = u*W` is the file convention.
- 16-bit PNG (FaceScape): `px = round(mm / scale_mm * 32768 + 32768)`, clipped to [0, 65535];
  `mm = (px - 32768) / 32768 * scale_mm`. The scale travels in a `<file>.png.json` sidecar.
- 8-bit images carry no metric scale: reading one needs an explicit `scale_mm`, and then
  `mm = (px - 128) / 128 * scale_mm` (128 = 0, the 8-bit analogue of FaceScape's 32768 = 0).

What Blender does with these files (checked with bpy 5.0.1, `bpy.data.images.load`):
- A single-channel "Y" (or "R") float EXR loads as a float image with R = G = B = the stored value and A = 1,
  bit-exact, in either colourspace ("Linear Rec.709" default or "Non-Color"); a lone channel with any other
  name (e.g. "Z") loads as black. So `write_exr` writes "Y" by default; `channels="RGBA"` is for other tools.
- A 16-bit greyscale PNG loads as a float image with value `px / 65535` (to 3e-8), but its default colourspace
  is "sRGB", which bends the values: set `img.colorspace_settings.name = "Non-Color"`. Then
  `(value - mid_level) * strength_mm` from `png16_blender_displace(scale_mm)` gives millimetres (checked on
  `img.pixels`; the Displace modifier computes exactly this from mean(R, G, B), per BLENDER_NOTES §3).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from ..errors import InputFileError, ShapeError

log = logging.getLogger(__name__)

FACESCAPE_SCALE_MM = 0.914  # FaceScape's displacement range: px 0..65535 spans -0.914 .. +0.91397 mm
PNG16_ZERO = 32768  # the 16-bit code of 0 mm
PNG16_STEP = 32768  # codes per scale_mm
PNG8_ZERO = 128  # the 8-bit code of 0 mm (only used when the caller gives a scale)
PNG8_STEP = 128

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXR_SUFFIXES = (".exr",)
_PNG_SUFFIXES = (".png",)
_JPEG_SUFFIXES = (".jpg", ".jpeg")
_SUPPORTED = _EXR_SUFFIXES + _PNG_SUFFIXES + _JPEG_SUFFIXES
# Pillow errors for unreadable images: UnidentifiedImageError/truncation are OSError, broken chunks SyntaxError.
_PIL_ERRORS = (OSError, SyntaxError, ValueError, EOFError, zlib.error)


class Png16Displace(NamedTuple):
    """Displace-modifier settings that turn a loaded 16-bit PNG (value px/65535) back into millimetres."""

    mid_level: float  # 32768 / 65535
    strength_mm: float  # scale_mm * 65535 / 32768; multiply by the scene's metres-per-mm for `mod.strength`


def png16_blender_displace(scale_mm: float = FACESCAPE_SCALE_MM) -> Png16Displace:
    """Mid level and strength for which Blender's `(value - mid_level) * strength` equals the map in mm."""
    scale_mm = _check_scale(scale_mm)
    return Png16Displace(PNG16_ZERO / 65535.0, scale_mm * 65535.0 / PNG16_STEP)


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a 16-bit PNG: `<path>.json` (map.png -> map.png.json)."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def validate_map(map_mm, size: int | tuple[int, int] | None = None, what: str = "displacement map") -> np.ndarray:
    """Check a map and return it as a C-contiguous (H, W) float32 array in mm.

    Args:
        map_mm: (H, W) real numbers in mm.
        size: expected (H, W), or an int for a square map; None accepts any non-empty size.
        what: how error messages name the map (a file name, "input map").
    Raises:
        ShapeError: not 2-D, empty, wrong size, not real numbers, or NaN/infinity (the count is given).
    """
    arr = np.asarray(map_mm)
    if arr.dtype.kind not in "iuf":
        raise ShapeError(f"{what} must hold real numbers (mm), got dtype {arr.dtype}; pass a float32 array")
    if arr.ndim != 2:
        raise ShapeError(
            f"{what} must be a 2-D (H, W) array in mm, got shape {arr.shape}; pass one channel (e.g. map[..., 0])"
        )
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ShapeError(f"{what} is empty (shape {arr.shape}); expected at least 1x1 pixels")
    if size is not None:
        want = (int(size), int(size)) if isinstance(size, (int, np.integer)) else tuple(int(s) for s in size)
        if arr.shape != want:
            raise ShapeError(
                f"{what} has size {arr.shape[0]}x{arr.shape[1]} (HxW), expected {want[0]}x{want[1]}; "
                "resample it or use a map made for this resolution"
            )
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf, reported below
        arr = np.ascontiguousarray(arr, dtype=np.float32)
    bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
    if bad:
        n_nan = int(np.count_nonzero(np.isnan(arr)))
        raise ShapeError(
            f"{what} has {bad} non-finite pixel(s) ({n_nan} NaN, {bad - n_nan} infinite) of {arr.size}; "
            "expected finite millimetres: fix or mask them (e.g. np.nan_to_num) before use"
        )
    return arr


def write_exr(path: str | os.PathLike, map_mm, channels: Literal["Y", "RGBA"] = "Y") -> Path:
    """Write a (H, W) mm map (row 0 = v = 0) as a ZIP-compressed float32 EXR, atomically.

    channels="Y" writes one channel, which Blender loads as grey (R = G = B = Y, exact). "RGBA" writes the value
    in R, G and B with A = 1, for tools that ignore a lone Y channel. `read_map` reads either back bit-exactly.
    """
    import OpenEXR

    path = _output_path(path, _EXR_SUFFIXES, "write_exr")
    arr = validate_map(map_mm, what=f"map for {path.name}")
    top_first = np.ascontiguousarray(arr[::-1])  # the file stores v = 1 first
    if channels == "Y":
        pixels = {"Y": top_first}
    elif channels == "RGBA":
        pixels = {"RGBA": np.ascontiguousarray(np.dstack([top_first] * 3 + [np.ones_like(top_first)]))}
    else:
        raise ShapeError(f"write_exr channels must be 'Y' or 'RGBA', got {channels!r}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with _atomic(path) as tmp:
        OpenEXR.File(header, pixels).write(str(tmp))
    return path


def write_png16(path: str | os.PathLike, map_mm, scale_mm: float = FACESCAPE_SCALE_MM, sidecar: bool = True) -> int:
    """Write a (H, W) mm map (row 0 = v = 0) as a FaceScape 16-bit greyscale PNG, atomically.

    Values beyond [-scale_mm, +scale_mm * 32767/32768] are clipped. With `sidecar`, `<path>.json` records the
    scale ({"scale_mm", "zero": 32768, "convention": "FaceScape"}); without it a stale sidecar is removed, so
    `read_map` never pairs the new pixels with an old scale.
    Returns:
        The number of clipped pixels (also logged as a warning).
    """
    from PIL import Image

    path = _output_path(path, _PNG_SUFFIXES, "write_png16")
    scale_mm = _check_scale(scale_mm)
    arr = validate_map(map_mm, what=f"map for {path.name}")
    codes = np.rint(arr.astype(np.float64) / scale_mm * PNG16_STEP + PNG16_ZERO)
    clipped = int(np.count_nonzero((codes < 0) | (codes > 65535)))
    if clipped:
        log.warning(
            "%s: %d of %d pixels lie outside +-%.4g mm and were clipped (range %.4g..%.4g mm); "
            "raise scale_mm or write an EXR to keep them",
            path,
            clipped,
            arr.size,
            scale_mm,
            float(arr.min()),
            float(arr.max()),
        )
    px = np.ascontiguousarray(np.clip(codes, 0, 65535).astype(np.uint16)[::-1])  # the file stores v = 1 first
    image = Image.fromarray(px)  # uint16 -> mode "I;16", a 16-bit greyscale PNG
    side = sidecar_path(path)
    with _atomic(path) as tmp:
        image.save(tmp, format="PNG")
    if sidecar:
        meta = {"scale_mm": scale_mm, "zero": PNG16_ZERO, "convention": "FaceScape"}
        with _atomic(side) as tmp:
            tmp.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    elif side.exists():
        log.info("removing the stale sidecar %s (write_png16 was called with sidecar=False)", side)
        side.unlink()
    return clipped


def read_map(
    path: str | os.PathLike, scale_mm: float | None = None, *, size: int | tuple[int, int] | None = None
) -> np.ndarray:
    """Read a displacement map file as a (H, W) float32 array in mm with row 0 = v = 0 (the image bottom).

    - EXR: the channel "Y"; else the mean of "R", "G", "B" (what Blender's Displace modifier uses); else "R";
      else the only channel that is not "A". Half floats are widened. NaN/infinity raise ShapeError.
    - 16-bit greyscale PNG: FaceScape's formula with the sidecar's scale when `<path>.json` exists, else
      `scale_mm`, else 0.914 mm. 16-bit colour PNGs are refused (Pillow reads them as 8-bit).
    - 8-bit PNG/JPEG: refused unless `scale_mm` is given, then `mm = (px - 128) / 128 * scale_mm`, using the
      mean of R, G, B for colour images (alpha is ignored).
    Args:
        size: the expected (H, W) (or an int for square maps); None accepts any size.
    Raises:
        InputFileError: missing, unreadable, corrupt or unsupported file, 8-bit without a scale, bad sidecar.
        ShapeError: wrong size, non-finite values.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUPPORTED:
        raise InputFileError(
            f"unsupported displacement-map file type {path.suffix or '(no extension)'!r} for {path}; "
            "expected .exr (float, mm), a 16-bit greyscale .png (FaceScape) or, with a scale, an 8-bit .png/.jpg"
        )
    if not path.is_file():
        where = "is a folder" if path.is_dir() else "does not exist"
        raise InputFileError(f"displacement map {path} {where}; check the path")
    if scale_mm is not None:
        scale_mm = _check_scale(scale_mm)
    if suffix in _EXR_SUFFIXES:
        top_first = _read_exr(path)
    else:
        top_first = _read_raster(path, scale_mm)
    return validate_map(top_first[::-1], size=size, what=f"displacement map {path}")


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        exr = OpenEXR.File(str(path), separate_channels=True)
        parts = exr.parts
        chans = {name: ch.pixels for name, ch in parts[0].channels.items()}
    except (RuntimeError, OSError, ValueError) as e:
        raise InputFileError(
            f"cannot read EXR {path}: {e}; the file is not an OpenEXR image or is truncated/corrupt: re-export it"
        ) from None
    if len(parts) > 1:
        log.warning("%s has %d parts; reading only the first (%r)", path, len(parts), parts[0].name())
    names = sorted(chans)
    if "Y" in chans:
        picked = ["Y"]
    elif all(c in chans for c in "RGB"):
        picked = ["R", "G", "B"]
    elif "R" in chans:
        picked = ["R"]
    elif len([n for n in names if n != "A"]) == 1:
        picked = [n for n in names if n != "A"]
    else:
        raise InputFileError(
            f"EXR {path} has channels {names}; expected 'Y', 'R'/'G'/'B' or a single channel holding mm: "
            "re-export the displacement as one channel"
        )
    planes = []
    for name in picked:
        p = chans[name]
        if p.dtype.kind != "f":
            raise InputFileError(
                f"EXR {path} channel {name!r} is {p.dtype} (integer); expected half or float millimetres"
            )
        planes.append(p)
    if len({p.shape for p in planes}) != 1:
        raise InputFileError(f"EXR {path} channels {picked} have different (subsampled) sizes; expected full-size")
    if len(planes) == 1:
        return planes[0].astype(np.float32)
    return (sum(p.astype(np.float64) for p in planes) / len(planes)).astype(np.float32)


def _read_raster(path: Path, scale_mm: float | None) -> np.ndarray:
    from PIL import Image

    ihdr = _png_ihdr(path) if path.suffix.lower() in _PNG_SUFFIXES else None
    if ihdr is not None and ihdr[0] == 16 and ihdr[1] != 0:
        raise InputFileError(
            f"{path} is a 16-bit colour PNG (colour type {ihdr[1]}), which Pillow reads only as 8-bit; save the "
            "displacement as 16-bit greyscale (Blender: Color BW, Color Depth 16) or as EXR"
        )
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                bits = 16
                px = np.asarray(im).astype(np.float64)
            elif mode in ("L", "LA", "RGB", "RGBA"):
                bits = 8
                px = np.asarray(im).astype(np.float64)
                if px.ndim == 3:  # colour: the mean of R, G, B, as Blender's Displace modifier does; no alpha
                    px = px[..., :3].mean(axis=2) if px.shape[2] >= 3 else px[..., 0]
            else:
                raise InputFileError(
                    f"{path} has image mode {mode!r} (palette, 1-bit or otherwise unsupported); "
                    "save the displacement as 16-bit greyscale PNG or EXR"
                )
    except _PIL_ERRORS + (Image.DecompressionBombError,) as e:
        raise InputFileError(
            f"cannot read image {path}: {e}; the file is corrupt or not an image: re-export it"
        ) from None
    if bits == 16:
        if px.min() < 0 or px.max() > 65535:
            raise InputFileError(f"{path} holds values outside 0..65535; expected a 16-bit greyscale PNG")
        scale = _sidecar_scale(path, scale_mm)
        return ((px - PNG16_ZERO) / PNG16_STEP * scale).astype(np.float32)
    if scale_mm is None:
        raise InputFileError(
            f"{path} is an 8-bit image, and 8-bit images have no metric scale (nothing says how many mm a grey "
            "level is); pass scale_mm (then mm = (px - 128) / 128 * scale_mm) or use a 16-bit PNG / EXR"
        )
    return ((px - PNG8_ZERO) / PNG8_STEP * scale_mm).astype(np.float32)


def _png_ihdr(path: Path) -> tuple[int, int] | None:
    """(bit depth, colour type) from a PNG header, or None when the file is not a PNG (Pillow then says why)."""
    with open(path, "rb") as f:
        head = f.read(29)
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return head[24], head[25]


def _sidecar_scale(path: Path, scale_mm: float | None) -> float:
    side = sidecar_path(path)
    if not side.exists():
        return FACESCAPE_SCALE_MM if scale_mm is None else scale_mm
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputFileError(f"cannot read the sidecar {side}: {e}; fix or delete it (then scale_mm is used)") from None
    scale = meta.get("scale_mm") if isinstance(meta, dict) else None
    ok = (
        isinstance(scale, (int, float))
        and not isinstance(scale, bool)
        and math.isfinite(scale)
        and scale > 0
        and meta.get("zero", PNG16_ZERO) == PNG16_ZERO
        and meta.get("convention", "FaceScape") == "FaceScape"
    )
    if not ok:
        raise InputFileError(
            f"sidecar {side} holds {meta!r}; expected {{'scale_mm': <positive mm>, 'zero': 32768, "
            "'convention': 'FaceScape'}: fix or delete it"
        )
    scale = float(scale)
    if scale_mm is not None and not math.isclose(scale_mm, scale, rel_tol=1e-9):
        log.warning("%s: the sidecar's scale %.6g mm overrides scale_mm=%.6g", path, scale, scale_mm)
    return scale


def _check_scale(scale_mm) -> float:
    try:
        value = float(scale_mm)
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ShapeError(f"scale_mm must be a positive, finite number of millimetres, got {scale_mm!r}")
    return value


def _output_path(path: str | os.PathLike, suffixes: tuple[str, ...], who: str) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise InputFileError(f"{who} writes {'/'.join(suffixes)} files, got {path}; use a name ending in {suffixes[0]}")
    if not path.parent.is_dir():
        raise InputFileError(f"cannot write {path}: the folder {path.parent} does not exist; create it first")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what a plain open() would give; mkstemp's 0600 would hide maps from others


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success move it over `path` (os.replace), else delete it."""
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        try:
            yield tmp
            os.chmod(tmp, _FILE_MODE)
            os.replace(tmp, path)
        except (OSError, RuntimeError) as e:
            raise InputFileError(f"cannot write {path}: {e}; check that the folder is writable and has space") from e
    finally:
        if tmp.exists():
            tmp.unlink()
