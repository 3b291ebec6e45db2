"""Ray casting for orthographic views, in numpy: the first surface a ray along -z meets (bpy-free)."""

from __future__ import annotations

import numpy as np

_CHUNK = 64  # query points tested against the candidate triangles at once


def first_hits_along_minus_z(vertices: np.ndarray, faces: np.ndarray, xy: np.ndarray, eps: float = 1e-9,
                             return_cos: bool = False):  # fmt: skip
    """Depth z of the first triangle hit by the ray from (x, y, +inf) along -z, NaN on a miss.

    In view space an orthographic ray is a point in x, y, so a hit is a point-in-triangle test on the projected
    triangle and the depth its barycentric interpolation; the first hit is the largest z. Both faces of a triangle
    count (the camera sees what is in front of it, whichever way the scan's normals point).

    Args:
        vertices: (N, 3) view-space coordinates.
        faces: (F, 3) int triangles.
        xy: (K, 2) ray positions, same units.
    Returns:
        (K,) float64 depth, NaN where the ray meets nothing; with `return_cos` also (K,) |cos| of the angle between
        the ray and the hit triangle's normal (1: head-on, 0: grazing; NaN on a miss).
    """
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces)]  # (F, 3, 3)
    lo, hi = tri[:, :, :2].min(1), tri[:, :, :2].max(1)
    xy = np.asarray(xy, dtype=np.float64)
    out = np.full(len(xy), np.nan)
    cos = np.full(len(xy), np.nan)
    ok = np.isfinite(xy).all(1)
    # Sort triangles by their left edge so that each query only scans those that start left of it.
    order = np.argsort(lo[:, 0], kind="stable")
    lo, hi, tri = lo[order], hi[order], tri[order]
    for k in np.flatnonzero(ok):
        x, y = xy[k]
        end = np.searchsorted(lo[:, 0], x, side="right")
        cand = np.flatnonzero((hi[:end, 0] >= x) & (lo[:end, 1] <= y) & (hi[:end, 1] >= y))
        if len(cand) == 0:
            continue
        t = tri[cand]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        good = np.abs(det) > eps * (np.abs(t[:, :, :2]).max() ** 2 + 1e-300)
        det = np.where(good, det, 1.0)
        w1 = ((x - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (y - a[:, 1])) / det
        w2 = ((b[:, 0] - a[:, 0]) * (y - a[:, 1]) - (x - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
        w0 = 1.0 - w1 - w2
        inside = good & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if inside.any():
            z = np.where(inside, w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2], -np.inf)
            j = int(np.argmax(z))
            out[k] = z[j]
            n = np.cross(b[j] - a[j], c[j] - a[j])
            cos[k] = abs(n[2]) / max(float(np.linalg.norm(n)), 1e-300)
    return (out, cos) if return_cos else out
