"""Reading and writing detail maps through Blender's own image code, so a stock Blender (no OpenEXR or OpenCV
Python packages) loads and bakes maps in the same files and conventions as the core's `detail.mapio`:

- EXR: float32 (ZIP), R = G = B = mm (the core's `mapio.read_map` and Blender both read it back exactly);
- 16-bit PNG: FaceScape's `mm = (px - 32768) / 32768 * scale_mm`, the scale in a `<file>.png.json` sidecar;
- normal maps: 16-bit (or 8-bit) RGB PNG, tangent space.
Row 0 of every array is v = 0 (the image bottom), which is also Blender's pixel order.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np

from ..sdvae_addon.detail.mapio import FACESCAPE_SCALE_MM, sidecar_path
from ..sdvae_addon.errors import InputFileError, ShapeError
from ..sdvae_addon.paths import atomic_path, atomic_write_text

PNG16_ZERO = 32768


def _temp_image(name: str, rgb: np.ndarray) -> bpy.types.Image:
    h, w = rgb.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = rgb
    img.pixels.foreach_set(rgba.ravel())
    return img


def _save(img, path: Path, fmt: str, depth: str, mode: str, codec: str | None = None) -> Path:
    """Save through the scene's output settings, atomically. `save_render` writes a Non-Color float image's values
    as they are (no view transform), 16-bit PNG included (checked: within half a 16-bit step)."""
    scene = bpy.data.scenes.new("__sdvae_save") if not bpy.data.scenes else bpy.context.scene
    settings = scene.render.image_settings
    saved = {k: getattr(settings, k) for k in ("file_format", "color_depth", "color_mode")}
    try:
        settings.file_format = fmt
        settings.color_depth = depth
        settings.color_mode = mode
        if codec is not None:
            saved["exr_codec"] = settings.exr_codec
            settings.exr_codec = codec
        with atomic_path(path, suffix=path.suffix) as tmp:
            img.save_render(str(tmp), scene=scene)
    finally:
        settings.file_format = saved.pop("file_format")  # first: depth and mode are checked against the format
        for k, v in saved.items():
            try:
                setattr(settings, k, v)
            except TypeError:
                pass
    return path


def _checked(map_mm) -> np.ndarray:
    m = np.asarray(map_mm, np.float32)
    if m.ndim != 2:
        raise ShapeError(f"a detail map is an (H, W) array, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ShapeError("the detail map contains NaN or infinity; nothing was written")
    return m


def _out(path) -> Path:
    p = Path(bpy.path.abspath(str(path)))
    if p.is_dir():
        raise InputFileError(f"{p} is a folder: give a file name")
    if not p.parent.is_dir():  # one new folder at most (as Bake Frame Range), never a tree from a mistyped path
        if not p.parent.parent.is_dir():
            raise InputFileError(f"cannot write {p.name}: the folder {p.parent.parent} does not exist; create it first")
        p.parent.mkdir()
    return p


def _with_image(name, rgb, fn):
    img = _temp_image(name, rgb)
    try:
        return fn(img)
    finally:
        bpy.data.images.remove(img)


def save_exr(path, map_mm) -> Path:
    """Float32 EXR (ZIP) of a map in mm."""
    m = _checked(map_mm)
    p = _out(path)
    return _with_image("__sdvae_exr", m[..., None], lambda img: _save(img, p, "OPEN_EXR", "32", "BW", "ZIP"))


def save_png16(path, map_mm, scale_mm: float = FACESCAPE_SCALE_MM) -> tuple[Path, int]:
    """FaceScape 16-bit PNG + sidecar; returns (path, number of clipped texels)."""
    m = _checked(map_mm)
    p = _out(path)
    px = np.round(m / scale_mm * PNG16_ZERO + PNG16_ZERO)
    clipped = int(((px < 0) | (px > 65535)).sum())
    v = np.clip(px, 0, 65535) / 65535.0
    _with_image("__sdvae_png", v[..., None].astype(np.float32), lambda img: _save(img, p, "PNG", "16", "BW"))
    meta = {"scale_mm": float(scale_mm), "zero": PNG16_ZERO, "convention": "FaceScape"}
    atomic_write_text(sidecar_path(p), json.dumps(meta, indent=2) + "\n")
    return p, clipped


def save_normal_png(path, normal01: np.ndarray, bits: int = 16) -> Path:
    n = np.asarray(normal01, np.float32)
    if n.ndim != 3 or n.shape[2] != 3:
        raise ShapeError(f"a normal map is (H, W, 3), got {n.shape}")
    p = _out(path)
    return _with_image("__sdvae_nrm", n, lambda img: _save(img, p, "PNG", str(bits), "RGB"))


def load_map(path, size: int | None = None) -> np.ndarray:
    """(H, W) float32 mm from an EXR or a FaceScape 16-bit PNG (sidecar scale, else 0.914 mm)."""
    p = Path(bpy.path.abspath(str(path)))
    if not p.is_file():
        where = "is a folder" if p.is_dir() else "does not exist"
        raise InputFileError(f"displacement map {p} {where}; choose an .exr (mm) or 16-bit .png map file")
    suffix = p.suffix.lower()
    if suffix not in (".exr", ".png"):
        raise InputFileError(f"{p.name}: detail maps are read from .exr (mm) or 16-bit .png (FaceScape) files")
    try:
        img = bpy.data.images.load(str(p), check_existing=False)
    except RuntimeError as e:
        raise InputFileError(f"{p} cannot be read as an image ({e})") from None
    try:
        img.colorspace_settings.name = "Non-Color"
        w, h = img.size
        if w == 0 or h == 0:
            raise InputFileError(f"{p} holds no pixels (corrupt or unsupported)")
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
        px = px.reshape(h, w, img.channels)
        if suffix == ".exr":
            # R = G = B: their mean in float64 is each value exactly (a float32 mean is off by an ulp)
            out = px[..., :3].astype(np.float64).mean(-1) if img.channels >= 3 else px[..., 0]
        else:
            if img.depth not in (16, 48, 64) and not img.is_float:
                raise InputFileError(
                    f"{p.name} is an 8-bit PNG, which carries no metric scale: save maps as EXR or 16-bit PNG"
                )
            scale = FACESCAPE_SCALE_MM
            side = sidecar_path(p)
            if side.exists():
                try:
                    scale = float(json.loads(side.read_text())["scale_mm"])
                except (ValueError, KeyError, TypeError) as e:
                    raise InputFileError(f"{side}: unreadable sidecar ({e}); fix or delete it") from None
            v = px[..., 0].astype(np.float64) * 65535.0
            out = ((np.round(v) - PNG16_ZERO) / PNG16_ZERO * scale).astype(np.float32)
    finally:
        bpy.data.images.remove(img)
    out = np.ascontiguousarray(out, np.float32)
    if not np.isfinite(out).all():
        raise InputFileError(f"{p} contains NaN or infinite values")
    return out


def frame_path(directory, prefix: str, frame: int, suffix: str) -> Path:
    return Path(bpy.path.abspath(str(directory))) / f"{prefix}{frame:04d}{suffix}"
