"""Units and axes between the core (cm, ICT axes: Y up, +Z out of the face) and Blender (m, Z up, face to -Y)."""

from __future__ import annotations

import numpy as np

CM_PER_M = 100.0
MM_PER_M = 1000.0


def blender_units_per_cm(scale_length: float) -> float:
    """Blender units for 1 cm: scene lengths are metres times `unit_settings.scale_length`."""
    return 1.0 / (CM_PER_M * scale_length)


def displace_strength_per_mm(scale_length: float) -> float:
    """The Displace modifier strength that turns a map value of 1 mm into 1 mm in the scene."""
    return 1.0 / (MM_PER_M * scale_length)


def cm_to_blender(co_cm: np.ndarray, scale_length: float = 1.0) -> np.ndarray:
    """(..., 3) model coordinates in cm (Y up) -> Blender coordinates (Z up, the face looking along -Y)."""
    co = np.asarray(co_cm, dtype=np.float64)
    out = np.stack([co[..., 0], -co[..., 2], co[..., 1]], axis=-1) * blender_units_per_cm(scale_length)
    return out.astype(np.float32)


def blender_to_cm(co_bu: np.ndarray, scale_length: float = 1.0) -> np.ndarray:
    """Inverse of `cm_to_blender`."""
    co = np.asarray(co_bu, dtype=np.float64) / blender_units_per_cm(scale_length)
    return np.stack([co[..., 0], co[..., 2], -co[..., 1]], axis=-1).astype(np.float32)
