"""Drawing primitives for detail maps: furrows along curves, pores, moles, band-limited noise (mm, row 0 = v 0)."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage


@dataclasses.dataclass(frozen=True)
class Furrow:
    """A wrinkle: a valley along a polyline in UV, depth and width varying along it."""

    points_uv: np.ndarray  # (M, 2) the curve
    depth_mm: np.ndarray  # (M,) depth at each point (positive = a valley)
    width_px: np.ndarray  # (M,) Gaussian sigma of the cross-section, texels


def bezier(p0, p1, p2, n: int = 16) -> np.ndarray:
    """(n, 2) points of the quadratic Bezier curve p0 -> p2 pulled towards p1."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 2 * np.asarray(p0) + 2 * (1 - t) * t * np.asarray(p1) + t**2 * np.asarray(p2)).astype(np.float32)


def taper(n: int, power: float = 0.6) -> np.ndarray:
    """(n,) a profile that is 0 at both ends and 1 in the middle (wrinkles fade out at their tips)."""
    t = np.linspace(0.0, 1.0, n)
    return (np.sin(np.pi * t) ** power).astype(np.float32)


def draw_furrows(size: int, furrows: list[Furrow], shoulder: float = 0.45) -> np.ndarray:
    """(H, W) float32 mm: the sum of furrow cross-sections (a Gaussian valley with slight raised shoulders).

    Each furrow is evaluated only inside its bounding box; distance and the along-curve parameter come from the
    nearest segment, so depth and width interpolate smoothly along the curve.
    """
    out = np.zeros((size, size), np.float32)
    for f in furrows:
        pts = np.asarray(f.points_uv, np.float64) * size - 0.5  # pixel coordinates (x = column, y = row)
        if len(pts) < 2:
            continue
        reach = 3.5 * float(np.max(f.width_px)) + 2
        x0, y0 = np.floor(pts.min(0) - reach).astype(int)
        x1, y1 = np.ceil(pts.max(0) + reach).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size - 1), min(y1, size - 1)
        if x1 < x0 or y1 < y0:
            continue
        # (N, 1) pixels against (S,) segments, x and y apart: the same arithmetic as on (N, S, 2) stacks, in a third
        # of the time
        px = np.tile(np.arange(x0, x1 + 1, dtype=np.float64), y1 - y0 + 1)[:, None]
        py = np.repeat(np.arange(y0, y1 + 1, dtype=np.float64), x1 - x0 + 1)[:, None]
        a, b = pts[:-1], pts[1:]  # (S, 2)
        ab = b - a
        ax, ay, abx, aby = a[:, 0], a[:, 1], ab[:, 0], ab[:, 1]
        denom = np.maximum(abx**2 + aby**2, 1e-12)
        t = np.clip(((px - ax) * abx + (py - ay) * aby) / denom, 0.0, 1.0)  # (N, S)
        d2 = (px - (ax + t * abx)) ** 2 + (py - (ay + t * aby)) ** 2
        seg = d2.argmin(1)
        rows = np.arange(len(px))
        dist2 = d2[rows, seg]
        tt = t[rows, seg]
        depth = f.depth_mm[seg] * (1 - tt) + f.depth_mm[seg + 1] * tt
        width = f.width_px[seg] * (1 - tt) + f.width_px[seg + 1] * tt
        profile = -np.exp(-0.5 * dist2 / width**2) + shoulder * np.exp(-0.5 * dist2 / (2.2 * width) ** 2)
        out[y0 : y1 + 1, x0 : x1 + 1] += (depth * profile).reshape(y1 - y0 + 1, x1 - x0 + 1).astype(np.float32)
    return out


def band_noise(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """(H, W) unit-variance Gaussian noise low-passed at `sigma_px`."""
    import cv2

    n = rng.standard_normal((size, size)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigmaX=sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_REFLECT)
    return n / max(float(n.std()), 1e-12)


def pores(rng: np.random.Generator, density: np.ndarray, depth_mm: float) -> np.ndarray:
    """(H, W) sparse pits: each texel holds a pore with probability `density`, depth ~ gamma around depth_mm."""
    hit = rng.random(density.shape) < density
    pits = np.where(hit, rng.gamma(2.0, depth_mm / 2.0, density.shape), 0.0).astype(np.float32)
    return -ndimage.gaussian_filter(pits, 0.55)


def bumps(size: int, centers_uv: np.ndarray, radii_px: np.ndarray, heights_mm: np.ndarray) -> np.ndarray:
    """(H, W) smooth raised bumps (moles): a flat-topped Gaussian at each centre."""
    out = np.zeros((size, size), np.float32)
    c = np.arange(size, dtype=np.float32)
    for (u, v), r, h in zip(centers_uv, radii_px, heights_mm, strict=True):
        x, y = u * size - 0.5, v * size - 0.5
        d2 = (c[None, :] - x) ** 2 + (c[:, None] - y) ** 2
        out += h * np.exp(-((d2 / r**2) ** 1.5))
    return out


def smooth_warp(rng: np.random.Generator, size: int, amplitude_px: float, waves: int = 3) -> np.ndarray:
    """(H, W, 2) a smooth displacement field (texels) of about `amplitude_px`: a small UV misregistration.

    The field's waves are at most 1.5 cycles per map, so it is evaluated on a 32² grid and interpolated."""
    import cv2

    n = min(size, 32)
    yy, xx = (np.mgrid[0:n, 0:n].astype(np.float32) + 0.5) / n
    flow = np.zeros((n, n, 2), np.float32)
    for k in range(2):
        for _ in range(waves):
            fx, fy = rng.uniform(0.3, 1.5, 2)
            ph = rng.uniform(0, 2 * np.pi)
            flow[..., k] += np.cos(2 * np.pi * (fx * xx + fy * yy) + ph).astype(np.float32)
        flow[..., k] += rng.uniform(-1, 1)  # and a global shift
    if n != size:
        flow = cv2.resize(flow, (size, size), interpolation=cv2.INTER_CUBIC)
    from .preprocess import flow_magnitude

    return flow * (amplitude_px / max(float(flow_magnitude(flow).mean()), 1e-6))


def oriented_noise(
    rng: np.random.Generator, theta: np.ndarray, length_px: float, width_px: float, orientations: int = 8
) -> np.ndarray:
    """(H, W) unit-variance noise made of short line segments running along the local angle `theta` (radians,
    in the map's (column, row) frame): the fine lines of skin's microrelief, following the face's Langer lines."""
    import cv2

    size = theta.shape[0]
    noise = rng.standard_normal(theta.shape).astype(np.float32)
    r = int(np.ceil(3 * length_px))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float32)
    out = np.zeros(theta.shape, np.float32)
    total = np.zeros(theta.shape, np.float32)
    for k in range(orientations):
        a = np.pi * k / orientations
        along = xx * np.cos(a) + yy * np.sin(a)
        across = -xx * np.sin(a) + yy * np.cos(a)
        kern = np.exp(-0.5 * (along / length_px) ** 2 - 0.5 * (across / width_px) ** 2)
        kern -= kern.mean()  # no DC: lines, not blotches
        resp = cv2.filter2D(noise, -1, kern / np.sqrt((kern**2).sum()), borderType=cv2.BORDER_REFLECT)
        w = np.clip(np.cos(2 * (theta - a)), 0, None) ** 4
        out += w * resp
        total += w
    out /= np.maximum(total, 1e-6)
    del size
    return out / max(float(out.std()), 1e-12)
