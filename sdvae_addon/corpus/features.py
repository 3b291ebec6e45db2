"""The face's own anatomy as a displacement scan records it, placed from the face model's landmarks in UV.

Every real FaceScape map shows, at every expression: rings around the eyes (the orbital rim and tear trough) and
the eyelids' rims, the upper-eyelid crease, the nostrils' rims and the alar grooves, both borders of the lips (the
white roll above the upper lip, the lower lip's edge), the philtrum's two ridges and groove, the nasolabial ridge
(the cheek's fat pad beside the fold) and hair streaks at the hairline. Their shapes differ per person (offsets,
widths, depths drawn from the identity's random stream); the generator shifts them with each expression's skin
motion (`strain.py`), so their outlines move between captures as real ones do.
"""

from __future__ import annotations

import numpy as np

from .anatomy import UVAnatomy
from .wrinkles import Furrow, bezier, draw_furrows, oriented_noise, taper


def _valley(points, depth_mm, width_px) -> Furrow:
    """A line of constant depth (mm, > 0 a valley) and width along points."""
    pts = np.asarray(points, np.float32)
    n = len(pts)
    return Furrow(pts, np.asarray(depth_mm, np.float32) * np.ones(n, np.float32), np.full(n, width_px, np.float32))


def _ridge(points, height_mm, width_px) -> Furrow:
    """A raised line: a valley of negative depth."""
    return _valley(points, -np.asarray(height_mm, np.float32), width_px)


def _ellipse(centre, ru, rv, n=24, start=0.0, stop=2 * np.pi) -> np.ndarray:
    t = np.linspace(start, stop, n)
    return np.stack([centre[0] + ru * np.cos(t), centre[1] + rv * np.sin(t)], 1).astype(np.float32)


def _curve(rng, pts, jitter=0.0015) -> np.ndarray:
    """A smooth curve through landmark points, each nudged a little (people differ)."""
    pts = np.asarray(pts, np.float64) + rng.normal(0, jitter, (len(pts), 2))
    out = [pts[0]]
    for a, b, c in zip(pts[:-2], pts[1:-1], pts[2:], strict=True):
        out.extend(bezier((a + b) / 2, b, (b + c) / 2, 5)[1:])
    out.append(pts[-1])
    return np.asarray(out, np.float32)


def anatomy_layer(rng: np.random.Generator, a: UVAnatomy) -> np.ndarray:
    """(H, W) mm at unit scale: one identity's anatomy (before the generator's output scale and high-pass)."""
    L = a.landmarks_uv.astype(np.float64)
    size = a.size
    lognorm = lambda s=0.25: float(rng.lognormal(0.0, s))  # noqa: E731
    f: list[Furrow] = []
    for eye, outer, inner in ((slice(36, 42), 36, 39), (slice(42, 48), 45, 42)):
        c = L[eye].mean(0)
        ru = 0.5 * abs(L[outer, 0] - L[inner, 0])
        rv = max(float(np.ptp(L[eye, 1])), 0.008)
        # Eyelid rims: a thin ridge just outside the lid contour, all round.
        contour = np.concatenate([L[eye], L[eye][:1]])
        grown = c + (contour - c) * rng.uniform(1.12, 1.25)
        f.append(_ridge(_curve(rng, grown, 0.0008), 0.05 * lognorm(), rng.uniform(0.7, 1.0)))
        # The orbital ring: a shallow valley around the eye, deepest in the tear trough below it.
        k = rng.uniform(1.7, 2.1)
        lower = _ellipse(c + [0, -0.004], ru * k, rv * k * 1.6, 20, np.pi * 1.05, np.pi * 1.95)
        f.append(Furrow(lower, 0.10 * taper(20, 0.6) * lognorm(), np.full(20, rng.uniform(1.0, 1.5), np.float32)))
        upper = _ellipse(c, ru * k * 1.05, rv * k * 2.2, 20, np.pi * 0.1, np.pi * 0.9)
        f.append(Furrow(upper, 0.06 * taper(20, 0.8) * lognorm(), np.full(20, rng.uniform(0.9, 1.3), np.float32)))
        # The upper-eyelid crease.
        lid = L[[eye.start + 1, eye.start + 2]].mean(0) + [0, rng.uniform(0.008, 0.014)]
        lat = np.sign(L[outer, 0] - L[inner, 0])
        f.append(
            Furrow(
                bezier(L[inner] + [0, 0.004], lid, L[outer] + [lat * 0.004, 0.005], 12),
                0.14 * taper(12, 0.5) * lognorm(0.3),
                np.full(12, rng.uniform(0.7, 1.0), np.float32),
            )
        )
    # Nostril rims and the alar grooves.
    for wing, mid, lat in ((31, 32, -1), (35, 34, 1)):
        c = 0.5 * (L[wing] + L[mid]) + [0, -0.003]
        start, stop = (np.pi * 0.55, np.pi * 1.6) if lat < 0 else (-np.pi * 0.6, np.pi * 0.45)
        rim = _ellipse(c, 0.011 * lognorm(0.15), 0.006, 16, start, stop)
        f.append(_ridge(rim, 0.06 * lognorm(), 0.9))
        w = L[wing]
        f.append(
            Furrow(
                bezier(w + [0, 0.02], w + [lat * 0.013, 0.006], w + [lat * 0.004, -0.007], 10),
                0.16 * taper(10, 0.4) * lognorm(0.3),
                np.full(10, rng.uniform(0.9, 1.3), np.float32),
            )
        )
    # Lips: the upper border (white roll: a ridge with the vermilion's edge below it), the lower border.
    upper = _curve(rng, L[48:55])
    f.append(_ridge(upper + [0, 0.004], 0.045 * lognorm(), rng.uniform(0.7, 1.0)))
    f.append(_valley(upper + [0, 0.001], 0.05 * lognorm(), rng.uniform(0.6, 0.8)))
    lower = _curve(rng, L[[54, 55, 56, 57, 58, 59, 48]])
    f.append(_valley(lower + [0, -0.002], 0.045 * lognorm(), rng.uniform(0.7, 1.0)))
    # The philtrum: two ridges from the upper lip's peaks to the nose base, a groove between.
    for peak, base in ((50, 32), (52, 34)):
        top = 0.5 * (L[base] + L[33]) + [0, -0.002]
        f.append(_ridge(bezier(L[peak] + [0, 0.005], 0.5 * (L[peak] + top), top, 8), 0.05 * lognorm(), 1.0))
    f.append(_valley(bezier(L[51] + [0, 0.006], 0.5 * (L[51] + L[33]), L[33] + [0, -0.005], 8), 0.04, 1.3))
    # The nasolabial ridge: the cheek's fat pad bulging beside the fold (lateral of the wing → corner line).
    for wing, corner, lat in ((31, 48, -1), (35, 54, 1)):
        s = L[wing] + [lat * 0.02, 0.01]
        e = L[corner] + [lat * 0.03, -0.02]
        ctrl = 0.5 * (s + e) + [lat * 0.022, 0]
        f.append(Furrow(bezier(s, ctrl, e, 14), -0.07 * taper(14, 0.7) * lognorm(), np.full(14, 2.0, np.float32)))
    out = draw_furrows(size, f, shoulder=0.25)
    # Hair at the hairline: vertical streaks in a band below the forehead's top.
    u, v = a.uv_grid()
    band = np.clip(1.0 - np.abs(v - (a.hairline_v - 0.02)) / 0.035, 0, 1) * (np.abs(u - 0.5) < 0.3)
    streaks = oriented_noise(rng, np.full((size, size), np.pi / 2 + rng.normal(0, 0.2), np.float32), 3.0, 0.6)
    out += (band * streaks * 0.04 * lognorm()).astype(np.float32)
    return out.astype(np.float32)
