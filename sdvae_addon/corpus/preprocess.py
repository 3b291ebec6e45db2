"""The paper's preprocessing (§3.1), for any source: Gaussian high-pass, and optical-flow alignment of each
expression map to the same identity's neutral map (OpenCV DIS flow on a guide image: the texture where the dataset
has one, as FaceScape does, else the displacement map itself). Maps are (H, W) float32 mm, row 0 = v 0.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..errors import ShapeError

HIGHPASS_SIGMA_PX = 8.0  # the paper's high-pass; FaceScape statistics in the assets README are after it


def _blur(a: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(a, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)


def highpass(map_mm: np.ndarray, mask: np.ndarray | None = None, sigma_px: float = HIGHPASS_SIGMA_PX) -> np.ndarray:
    """map − its Gaussian low-pass; with a mask the low-pass is normalised (only masked texels contribute)."""
    m = np.ascontiguousarray(map_mm, np.float32)
    if m.ndim != 2:
        raise ShapeError(f"a map must be (H, W), got shape {m.shape}")
    if mask is None:
        return m - _blur(m, sigma_px)
    w = np.ascontiguousarray(mask, np.float32)
    low = _blur(m * w, sigma_px) / np.maximum(_blur(w, sigma_px), 1e-6)
    return (m - low) * (w > 0)


def to_guide_u8(images: list[np.ndarray], mask: np.ndarray | None = None) -> list[np.ndarray]:
    """8-bit versions of guide images on one shared scale (robust 1st–99th percentiles), for DIS flow."""
    stack = np.stack([np.asarray(i, np.float32) for i in images])
    sel = stack[:, mask > 0.5] if mask is not None else stack
    lo, hi = np.percentile(sel, [1, 99])
    scale = 255.0 / max(float(hi - lo), 1e-9)
    return [np.clip((i - lo) * scale, 0, 255).astype(np.uint8) for i in stack]


@dataclasses.dataclass(frozen=True)
class Alignment:
    aligned: list[np.ndarray]  # the maps warped onto the reference (neutral)
    flows: list[np.ndarray]  # (H, W, 2) texels: reference(x) ~ map(x + flow(x))


def _dis(preset: str):
    """A DIS optical flow object (OpenCV's DISOpticalFlow) for a preset name."""
    import cv2

    presets = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }
    if preset not in presets:
        raise ShapeError(f"unknown DIS preset {preset!r}: use {', '.join(presets)}")
    return cv2.DISOpticalFlow_create(presets[preset])


def dis_flow(reference_u8: np.ndarray, moving_u8: np.ndarray, preset: str = "medium") -> np.ndarray:
    """(H, W, 2) DIS optical flow such that reference(x) ≈ moving(x + flow(x))."""
    return _dis(preset).calc(reference_u8, moving_u8, None)


def flow_magnitude(flow: np.ndarray) -> np.ndarray:
    """(H, W) length of a (H, W, 2) flow: `np.linalg.norm(flow, axis=-1)` to the bit, 15x faster."""
    return np.sqrt(flow[..., 0] ** 2 + flow[..., 1] ** 2)


@functools.lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return xx, yy


def warp(image: np.ndarray, flow: np.ndarray, cubic: bool = True) -> np.ndarray:
    """image (H, W) or (H, W, C) sampled at x + flow(x), reflected borders. Bicubic keeps fine detail better than
    bilinear; smooth fields (flows) can use bilinear. Channels are warped together (the same result as one at a
    time, in one pass)."""
    import cv2

    xx, yy = _grid(*image.shape[:2])
    return cv2.remap(
        np.ascontiguousarray(image, np.float32),
        xx + flow[..., 0],
        yy + flow[..., 1],
        cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def warp_flow(field: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """A (H, W, 2) field sampled at x + flow(x) (bilinear)."""
    return warp(field, flow, cubic=False)


def alignment_flows(
    guides: list[np.ndarray], reference_guide: np.ndarray, mask: np.ndarray | None = None, preset: str = "medium"
) -> list[np.ndarray]:
    """The flows of `align_to_reference` alone (reference(x) ~ guide(x + flow(x))), without warping any map."""
    for g in guides:
        if g.shape != reference_guide.shape:
            raise ShapeError(f"guides must all be {reference_guide.shape}, got {g.shape}")
    u8 = to_guide_u8([reference_guide, *guides], mask)
    dis = _dis(preset)  # one object for all: the same flows, without re-allocating its buffers each time
    return [dis.calc(u8[0], g, None) for g in u8[1:]]


def align_to_reference(
    maps: list[np.ndarray],
    guides: list[np.ndarray],
    reference_guide: np.ndarray,
    mask: np.ndarray | None = None,
    preset: str = "medium",
) -> Alignment:
    """Warp each map onto the reference using the flow between its guide and the reference guide.

    Args:
        maps: detail maps (H, W) mm of one identity's expressions.
        guides: one guide image per map, registered with it (a texture, or the map itself).
        reference_guide: the neutral expression's guide.
    """
    if len(maps) != len(guides):
        raise ShapeError(f"need one guide per map, got {len(maps)} maps and {len(guides)} guides")
    for m, g in zip(maps, guides, strict=True):
        if m.shape != reference_guide.shape or g.shape != reference_guide.shape:
            raise ShapeError(f"maps and guides must all be {reference_guide.shape}, got {m.shape} and {g.shape}")
    flows = alignment_flows(guides, reference_guide, mask, preset)
    return Alignment([warp(m, f) for m, f in zip(maps, flows, strict=True)], flows)
