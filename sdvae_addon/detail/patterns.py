"""Test patterns for detail maps (mm, row 0 = v 0): check orientation, units and the skin mask at a glance."""

from __future__ import annotations

import numpy as np

from ..errors import ShapeError


def texel_uv(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) u and v of texel centres, Blender's convention ((i + 0.5) / W, row 0 = v 0)."""
    c = (np.arange(size, dtype=np.float64) + 0.5) / size
    u, v = np.meshgrid(c, c)
    return u, v


def gaussian_bump(size: int, center_uv: tuple[float, float], sigma_uv: float, amplitude_mm: float) -> np.ndarray:
    """A Gaussian bump of `amplitude_mm` at `center_uv` with standard deviation `sigma_uv` (UV units)."""
    if size < 2 or sigma_uv <= 0:
        raise ShapeError(f"need size >= 2 and sigma_uv > 0, got size={size}, sigma_uv={sigma_uv}")
    u, v = texel_uv(size)
    r2 = (u - center_uv[0]) ** 2 + (v - center_uv[1]) ** 2
    return (amplitude_mm * np.exp(-0.5 * r2 / sigma_uv**2)).astype(np.float32)


def uv_grid(size: int, cells: int = 16, line_width_uv: float = 0.004, amplitude_mm: float = 0.6) -> np.ndarray:
    """Raised grid lines every 1/cells in u and v, plus a bump marking the (u, v) = (0.75, 0.75) quadrant.

    The quadrant marker makes flips visible: on ICT-FaceKit it sits on the subject's left temple/forehead.
    """
    u, v = texel_uv(size)

    def ridge(t):
        d = np.abs(((t * cells) + 0.5) % 1.0 - 0.5) / cells  # distance to the nearest grid line, UV units
        return np.exp(-0.5 * (d / line_width_uv) ** 2)

    grid = np.maximum(ridge(u), ridge(v)) * amplitude_mm
    marker = gaussian_bump(size, (0.75, 0.75), 0.03, 1.5 * amplitude_mm)
    return np.maximum(grid, marker).astype(np.float32)


def pattern(name: str, size: int = 256) -> np.ndarray:
    """A named test pattern: "grid" (UV grid), "bump" (0.3 mm bump at the face centre), "zero"."""
    if name == "grid":
        return uv_grid(size)
    if name == "bump":
        return gaussian_bump(size, (0.5, 0.5), 0.02, 0.3)
    if name == "zero":
        return np.zeros((size, size), np.float32)
    raise ShapeError(f"unknown test pattern {name!r}: use grid, bump or zero")
