"""How each expression moves the skin in UV: the face model's blendshapes as flow fields on the detail map.

A displacement map lives in the UV space of a fitted base mesh, but the structures it records (the nasolabial
ridge, the lips' borders, the eye rings, the cheek's fat pads) are set by the flesh under the skin, which slides
and bunches as the expression changes. In real captures their outlines therefore shift by a few texels between
expressions and sharpen where the skin is compressed. We model that with the face model itself: for every
blendshape, the tangential part of its per-vertex motion (cm) mapped into UV through each vertex's UV Jacobian
(texels per cm on the neutral surface) gives a flow field; an expression code's flow is the linear mix, and its
divergence is the skin's areal strain (negative = compressed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.interpolate import LinearNDInterpolator

from ..facemodel.base import FaceModel
from ..paths import atomic_path, user_cache_dir

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class ExpressionFlow:
    """Per-blendshape skin motion on the map: flow_px[e] is (H, W, 2) texels (x = column, y = row) at coefficient 1."""

    flow_px: np.ndarray  # (E, H, W, 2) float32
    size: int

    def flow(self, code: np.ndarray) -> np.ndarray:
        """(H, W, 2) texels: the skin's motion in UV for an expression code (E,), linear in the code."""
        code = np.asarray(code, np.float32)
        nz = np.flatnonzero(code)
        if len(nz) == 0:
            return np.zeros((self.size, self.size, 2), np.float32)
        return np.tensordot(code[nz], self.flow_px[nz], axes=1).astype(np.float32)

    @staticmethod
    def shear(flow: np.ndarray) -> np.ndarray:
        """(H, W) magnitude of the flow's shear (texels per texel): skin dragged sideways, as by a jaw move."""
        dux, duy = np.gradient(flow[..., 0], axis=1), np.gradient(flow[..., 0], axis=0)
        dvx, dvy = np.gradient(flow[..., 1], axis=1), np.gradient(flow[..., 1], axis=0)
        return np.sqrt((dux - dvy) ** 2 + (duy + dvx) ** 2).astype(np.float32)

    @staticmethod
    def strain(flow: np.ndarray) -> np.ndarray:
        """(H, W) areal strain (divergence of the flow; texels per texel): < 0 where the skin is compressed."""
        return (np.gradient(flow[..., 0], axis=1) + np.gradient(flow[..., 1], axis=0)).astype(np.float32)


def _vertex_uv_jacobians(model: FaceModel, verts: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(V, 2, 3) for each vertex the least-squares map from a tangential 3D step (cm) to a UV step."""
    tris = model.topology.triangles()
    keep = np.isin(tris, verts).all(1)
    tris = tris[keep]
    p = model.neutral_cm.astype(np.float64)
    e = np.stack([p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]]], axis=2)  # (T, 3, 2)
    t = np.stack([uv[tris[:, 1]] - uv[tris[:, 0]], uv[tris[:, 2]] - uv[tris[:, 0]]], axis=2)  # (T, 2, 2)
    ok = np.isfinite(t).all((1, 2)) & (np.abs(np.linalg.det(np.einsum("tki,tkj->tij", e, e))) > 1e-14)
    e, t, tris = e[ok], t[ok], tris[ok]
    j = np.einsum("tij,tjk->tik", t, np.linalg.pinv(e))  # (T, 2, 3): UV per cm within the triangle's plane
    acc = np.zeros((model.num_vertices, 2, 3))
    cnt = np.zeros(model.num_vertices)
    for k in range(3):
        np.add.at(acc, tris[:, k], j)
        np.add.at(cnt, tris[:, k], 1)
    return acc / np.maximum(cnt, 1)[:, None, None]


def expression_flow(model: FaceModel, size: int, mask: np.ndarray) -> ExpressionFlow:
    """The flow fields of all blendshapes on a `size`² map (about 1 s; keep the result).

    `mask` (H, W) marks where the map holds skin; outside it the fields fade to 0 (they are smoothed by 2 texels
    so one vertex's noise does not make a seam).
    """
    uv_all = model.topology.vertex_uvs(model.num_vertices).astype(np.float64)
    skin = np.asarray(model.skin_vertices)
    in_tile = np.isfinite(uv_all[skin]).all(1) & (uv_all[skin] >= 0).all(1) & (uv_all[skin] <= 1).all(1)
    verts = skin[in_tile]
    jac = _vertex_uv_jacobians(model, verts, uv_all)[verts]  # (V', 2, 3)
    basis = model.expression_basis_cm[:, verts].astype(np.float64)  # (E, V', 3)
    duv = np.einsum("vij,evj->evi", jac, basis) * size  # (E, V', 2) texels (u → column, v → row)
    interp = LinearNDInterpolator(uv_all[verts], duv.transpose(1, 0, 2).reshape(len(verts), -1), fill_value=0.0)
    c = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(c, c)
    grid = interp(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(size, size, -1, 2)  # (H, W, E, 2)
    fade = ndimage.gaussian_filter((mask > 0.05).astype(np.float64), 2.0)
    grid = ndimage.gaussian_filter(grid, (2.0, 2.0, 0, 0)) * fade[..., None, None]
    return ExpressionFlow(np.ascontiguousarray(grid.transpose(2, 0, 1, 3)).astype(np.float32), size)


_CACHE: dict[tuple[int, int], ExpressionFlow] = {}
FLOW_CACHE_VERSION = 1  # bump when `expression_flow` changes what it computes


def flow_cache_path(model: FaceModel, size: int, mask: np.ndarray) -> Path:
    """Where `cached_expression_flow` keeps the fields of this face model, map size and mask on disk: the user
    cache, named by a hash of everything they are computed from (and numpy's and scipy's versions)."""
    import scipy

    topo = model.topology
    h = hashlib.sha1(f"expression flow v{FLOW_CACHE_VERSION} {size} {np.__version__} {scipy.__version__}".encode())
    arrays = (model.neutral_cm, model.expression_basis_cm, model.skin_vertices, topo.corner_verts,
              topo.poly_offsets, topo.uvs, topo.corner_uvs, np.asarray(mask, np.float32))  # fmt: skip
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return user_cache_dir() / "expression-flow" / f"{h.hexdigest()[:24]}.npy"


def cached_expression_flow(model: FaceModel, size: int, mask: np.ndarray) -> ExpressionFlow:
    """`expression_flow` once per face model and map size in this process, and once per machine: the fields are
    kept in the user cache (`flow_cache_path`, 28 MB at 256²) and read back by every later process.

    Why on disk: the fields take 0.5 s to compute alone, but the scattered-data interpolation inside slowed down
    by up to 300x (2.5 minutes) when two processes computed it at once on a 2-core machine, as every corpus
    worker used to. Reading the file costs milliseconds; an unwritable cache only means computing each time."""
    key = (id(model), size)
    if key not in _CACHE:
        _CACHE.clear()  # one face model at a time
        path = flow_cache_path(model, size, mask)
        expected = (model.num_expressions, size, size, 2)
        flow = None
        try:
            stored = np.load(path, allow_pickle=False)
            if stored.shape == expected and stored.dtype == np.float32:
                flow = ExpressionFlow(stored, size)
        except (OSError, ValueError):
            pass  # absent, unreadable or truncated: computed below
        if flow is None:
            flow = expression_flow(model, size, mask)
            try:
                with atomic_path(path) as tmp:
                    np.save(tmp, flow.flow_px)
            except OSError as e:
                log.debug("expression flow not cached at %s: %s", path, e)
        _CACHE[key] = flow
    return _CACHE[key]
