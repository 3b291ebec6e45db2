"""What one capture adds to a person's detail: re-recorded fine texture, scanner noise, misregistration.

A FaceScape map at 256² is area-averaged from a 4096² reconstruction of one capture. Two captures of the same
person never record the fine texture identically (pores alias differently under a sub-texel shift of the fitted
mesh, and the multi-view stereo's noise is new each time, growing towards the periphery where fewer cameras see
the skin), and the base mesh's registration differs between expressions by a few texels, smoothly over most of the
face and abruptly near the eyes and lips. Every function here is seeded by (seed, identity, capture), so a corpus
stays reproducible.
"""

from __future__ import annotations

import numpy as np

from .anatomy import UVAnatomy
from .preprocess import flow_magnitude
from .wrinkles import band_noise, smooth_warp

CAPTURE_TAG = 0xCA97
MISALIGN_TAG = 0xA11C


def capture_rng(seed: int, index: int, capture: int, tag: int = CAPTURE_TAG) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(capture), tag]))


def periphery_weight(a: UVAnatomy) -> np.ndarray:
    """(H, W) 1 at the face's centre (below the nose), growing to about 2.2 at the face's border, where fewer
    cameras see the skin and scans are noisier."""
    u, v = a.uv_grid()
    c = 0.5 * (a.landmarks_uv[33] + a.landmarks_uv[51])  # below the nose: the best-seen part of a face
    r = np.sqrt((u - c[0]) ** 2 + ((v - c[1]) * 0.9) ** 2) / 0.35
    return (1.0 + 1.2 * np.clip(r, 0, 1.4) ** 2).astype(np.float32)


def resample_shift(rng: np.random.Generator, size: int, amplitude_px: float = 0.35) -> np.ndarray:
    """(H, W, 2) a small smooth sub-texel field: how a capture's fitted mesh samples the skin differently."""
    return smooth_warp(rng, size, amplitude_px, waves=4)


def scanner_noise(rng: np.random.Generator, size: int, periphery: np.ndarray) -> np.ndarray:
    """(H, W) unit-scale fine noise of one capture (stereo noise at 0.5-0.9 texels), stronger at the periphery."""
    n = 0.8 * band_noise(rng, size, 0.5) + 0.4 * band_noise(rng, size, 0.9)
    return (n * periphery).astype(np.float32)


def misregistration(rng: np.random.Generator, a: UVAnatomy, mean_px: float) -> np.ndarray:
    """(H, W, 2) texels: a capture's UV misregistration, smooth over the face plus local, non-smooth shifts around
    the eyes and the lips (where real base-mesh fits slip), scaled to a mean magnitude `mean_px` over the face."""
    if mean_px <= 0:
        return np.zeros((a.size, a.size, 2), np.float32)
    import cv2

    flow = smooth_warp(rng, a.size, 1.0)
    n = min(a.size, 64)  # the local shifts are a few texels wide at 256²: a 64² grid holds them
    c = (np.arange(n, dtype=np.float32) + 0.5) / n
    u, v = np.meshgrid(c, c)
    L = a.landmarks_uv
    local = np.zeros((n, n, 2), np.float32)
    for centre, r in ((L[36:42].mean(0), 0.035), (L[42:48].mean(0), 0.035), (L[48:60].mean(0), 0.05)):
        for _ in range(int(rng.integers(2, 5))):
            c0 = centre + rng.normal(0, r * 0.5, 2)
            rad = r * rng.uniform(0.25, 0.6)
            bump = np.exp(-((u - c0[0]) ** 2 + (v - c0[1]) ** 2) / (2 * rad**2))
            local += bump[..., None] * rng.normal(0, 3.0, 2).astype(np.float32)
    if n != a.size:
        local = cv2.resize(local, (a.size, a.size), interpolation=cv2.INTER_LINEAR)
    flow = flow * 0.5 + local
    mask = a.core_mask > 0.5
    scale = mean_px / max(float(flow_magnitude(flow)[mask].mean()), 1e-6)
    return (flow * scale).astype(np.float32)
