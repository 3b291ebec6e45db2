"""Tangent-space normal maps from displacement maps, and the skin length of one texel from the face's UV layout.

Conventions:
- Maps are (H, W) float32 in mm with row 0 = v = 0 (the image bottom), texel (j, i) centred at
  u = (i + 0.5) / W, v = (j + 0.5) / H, as in `corpus.anatomy`. So +u is +column and +v is +row.
- `texel_size_mm` is (H, W, 2): [..., 0] the skin length of one texel step along u (one column), [..., 1]
  along v (one row), in mm, from the UV Jacobian of the skin polygons that lie in the unit tile.
- A tangent-space normal has tangent = +u, bitangent = +v and z along the surface normal; it is stored as
  n * 0.5 + 0.5 in [0, 1]. "OPENGL" (Blender, glTF) keeps green = +v; "DIRECTX" (Unreal, 3ds Max) flips green.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..errors import ShapeError
from ..facemodel.base import FaceModel
from .mapio import validate_map

NormalConvention = Literal["OPENGL", "DIRECTX"]
CONVENTIONS = ("OPENGL", "DIRECTX")
_MAX_CANDIDATES = 4_000_000  # texel-triangle pairs tested at once (bounds memory at large sizes)


def texel_size_mm(model: FaceModel, size: int, identity=None, expression=None) -> np.ndarray:
    """The skin length in mm of one texel step along u and along v, at every texel of a size x size map.

    For each triangle (fan triangulation) of the skin polygons (every corner a skin vertex) whose UVs lie in
    the unit tile, the Jacobian J = [dP/du, dP/dv] (P in mm = 10 x the model's cm) gives |dP/du| / size and
    |dP/dv| / size. Each texel centre takes its triangle's value (the mean where triangles share an edge);
    texels no skin triangle covers take the value of the **nearest covered texel** (Euclidean, in texels).
    Triangles with a degenerate UV or 3-D shape are skipped.
    Args:
        model: the face model (its topology and `vertices`).
        size: the map's side in texels (H = W = size).
        identity, expression: coefficients for `model.vertices` (None: the neutral face).
    Returns:
        (H, W, 2) float32 mm per texel, finite and positive everywhere.
    Raises:
        ShapeError: bad size, batched coefficients, or no skin triangle in the unit tile.
    """
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ShapeError(f"texel_size_mm size must be a positive number of texels, got {size!r}")
    size = int(size)
    verts_mm = np.asarray(model.vertices(identity, expression), dtype=np.float64) * 10.0
    if verts_mm.shape != (model.num_vertices, 3):
        raise ShapeError(
            f"texel_size_mm needs one face, got vertices of shape {verts_mm.shape}; "
            f"pass unbatched identity/expression vectors (expected ({model.num_vertices}, 3))"
        )
    tri_corners = _skin_tile_triangles(model)  # (T, 3) corner indices
    topo = model.topology
    p = verts_mm[topo.corner_verts[tri_corners]]  # (T, 3, 3) mm
    uv = topo.uvs[topo.corner_uvs[tri_corners]].astype(np.float64)  # (T, 3, 2)
    e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=2)  # (T, 3, 2): columns are the 3-D edges
    d = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)  # (T, 2, 2): columns are the UV edges
    det = d[:, 0, 0] * d[:, 1, 1] - d[:, 0, 1] * d[:, 1, 0]
    ok = np.abs(det) > 1e-14
    e, d, det, uv = e[ok], d[ok], det[ok], uv[ok]
    d_inv = np.stack([np.stack([d[:, 1, 1], -d[:, 0, 1]], 1), np.stack([-d[:, 1, 0], d[:, 0, 0]], 1)], 1)
    jac = e @ (d_inv / det[:, None, None])  # (T, 3, 2): dP/du, dP/dv in mm per unit UV
    per_tri = np.linalg.norm(jac, axis=1) / size  # (T, 2) mm per texel
    good = np.isfinite(per_tri).all(1) & (per_tri > 0).all(1)
    if not good.any():
        raise ShapeError(f"face model {model.name} has no usable skin triangle in the unit UV tile")
    total, count = _rasterize_values(uv[good] * size - 0.5, per_tri[good], size)
    covered = count > 0
    if not covered.any():  # every triangle falls between texel centres (a tiny map): use their median
        return np.broadcast_to(np.median(per_tri[good], 0), (size, size, 2)).astype(np.float32)
    out = total / np.maximum(count, 1)[..., None]
    if not covered.all():
        out = _fill_nearest(out, covered)
    return out.astype(np.float32)


def _fill_nearest(values: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Uncovered texels take the nearest covered texel's value (scipy); without scipy (a stock Blender), the
    median of the covered texels: only texels off the skin, where detail maps are zero, are affected."""
    try:
        from scipy import ndimage
    except ImportError:
        out = values.copy()
        out[~covered] = np.median(values[covered], axis=0)
        return out
    idx = ndimage.distance_transform_edt(~covered, return_distances=False, return_indices=True)
    return values[idx[0], idx[1]]


def _skin_tile_triangles(model: FaceModel) -> np.ndarray:
    """(T, 3) corner indices of the fan triangles of skin polygons whose UVs all lie in [0, 1]^2."""
    topo = model.topology
    starts = topo.poly_offsets[:-1]
    sizes = topo.polygon_sizes
    corner_uv = topo.uvs[topo.corner_uvs]
    skin = np.zeros(model.num_vertices, bool)
    skin[model.skin_vertices] = True
    corner_ok = skin[topo.corner_verts] & ((corner_uv >= 0) & (corner_uv <= 1)).all(1)
    poly_ok = np.logical_and.reduceat(corner_ok, starts) & (sizes >= 3)
    tris = []
    for n in np.unique(sizes[poly_ok]):
        s = starts[poly_ok & (sizes == n)]
        tris.extend(np.stack([s, s + k, s + k + 1], axis=1) for k in range(1, n - 1))
    if not tris:
        raise ShapeError(f"face model {model.name} has no skin polygon in the unit UV tile")
    return np.concatenate(tris)


def _rasterize_values(tri_px: np.ndarray, values: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum and count of per-triangle values at the texel centres each triangle covers (edges included).

    tri_px: (T, 3, 2) triangle corners in texel coordinates (centre of texel (j, i) at x = i, y = j).
    values: (T, C). Returns (size, size, C) sums and (size, size) counts.
    """
    lo = np.clip(np.ceil(tri_px.min(1) - 1e-9), 0, size).astype(np.int64)  # (T, 2) first x, y
    hi = np.clip(np.floor(tri_px.max(1) + 1e-9), -1, size - 1).astype(np.int64)  # (T, 2) last x, y
    extent = np.maximum(hi - lo + 1, 0)
    n_cand = extent[:, 0] * extent[:, 1]
    total = np.zeros((size * size, values.shape[1]), np.float64)
    count = np.zeros(size * size, np.int64)
    a, b, c = tri_px[:, 0], tri_px[:, 1], tri_px[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ends = np.cumsum(n_cand)
    first = 0
    while first < len(n_cand):  # chunks of triangles with at most _MAX_CANDIDATES texel tests
        base = ends[first - 1] if first else 0
        last = max(int(np.searchsorted(ends, base + _MAX_CANDIDATES, side="right")), first + 1)
        sl = slice(first, last)
        first = last
        tri = np.repeat(np.arange(sl.start, sl.stop), n_cand[sl])
        if tri.size == 0:
            continue
        k = np.arange(tri.size) - np.repeat(ends[sl] - n_cand[sl] - base, n_cand[sl])  # index inside its bbox
        x = lo[tri, 0] + k % extent[tri, 0]
        y = lo[tri, 1] + k // extent[tri, 0]
        # Barycentric coordinates (as signed areas) of the texel centre; inside when all share area's sign.
        s = np.sign(area[tri])
        w0 = ((b[tri, 0] - x) * (c[tri, 1] - y) - (b[tri, 1] - y) * (c[tri, 0] - x)) * s
        w1 = ((c[tri, 0] - x) * (a[tri, 1] - y) - (c[tri, 1] - y) * (a[tri, 0] - x)) * s
        w2 = ((a[tri, 0] - x) * (b[tri, 1] - y) - (a[tri, 1] - y) * (b[tri, 0] - x)) * s
        eps = -1e-9 * np.abs(area[tri])
        inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
        flat = (y * size + x)[inside]
        count += np.bincount(flat, minlength=size * size)
        for ch in range(values.shape[1]):
            total[:, ch] += np.bincount(flat, weights=values[tri[inside], ch], minlength=size * size)
    return total.reshape(size, size, -1), count.reshape(size, size)


def tangent_normal_map(map_mm, texel_mm, convention: NormalConvention = "OPENGL") -> np.ndarray:
    """The tangent-space normal map of the skin displaced by `map_mm` along its normal, encoded in [0, 1].

    n is proportional to (-dh/dx, -dh/dy, 1) with tangent x = +u (+column) and bitangent y = +v (+row, as row
    0 is v = 0); dh/dx = (central difference of h along the row) / texel_mm[..., 0] and dh/dy likewise along
    the column with texel_mm[..., 1], one-sided at the border (np.gradient). The base surface's own curvature
    is ignored (the normal is relative to the undisplaced surface, which is what a tangent-space map holds).
    Args:
        map_mm: (H, W) displacement in mm, row 0 = v = 0.
        texel_mm: (H, W, 2) mm per texel step along u and v (`texel_size_mm`), or (2,) for a uniform grid.
        convention: "OPENGL" (green = +v, Blender) or "DIRECTX" (green flipped).
    Returns:
        (H, W, 3) float32 RGB in [0, 1]: n * 0.5 + 0.5, unit-length n, row 0 = v = 0.
    Raises:
        ShapeError: a bad map, texel_mm of another shape or not positive and finite, or an unknown convention.
    """
    if convention not in CONVENTIONS:
        raise ShapeError(f"normal-map convention must be one of {CONVENTIONS}, got {convention!r}")
    h = validate_map(map_mm, what="map for the normal map").astype(np.float64)
    texel = np.asarray(texel_mm, dtype=np.float64)
    if texel.shape not in ((2,), (*h.shape, 2)):
        raise ShapeError(
            f"texel_mm has shape {texel.shape}, expected {(*h.shape, 2)} to match the map {h.shape} (or (2,)); "
            "compute it with texel_size_mm at the map's size"
        )
    if not (np.isfinite(texel).all() and (texel > 0).all()):
        raise ShapeError("texel_mm must be positive, finite millimetres per texel; got zero, negative or NaN")
    dh_du = np.gradient(h, axis=1) if h.shape[1] > 1 else np.zeros_like(h)  # mm per texel step along u
    dh_dv = np.gradient(h, axis=0) if h.shape[0] > 1 else np.zeros_like(h)
    n = np.stack([-dh_du / texel[..., 0], -dh_dv / texel[..., 1], np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    if convention == "DIRECTX":
        n[..., 1] = -n[..., 1]
    return np.clip(n * 0.5 + 0.5, 0.0, 1.0).astype(np.float32)
