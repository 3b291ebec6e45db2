"""Detail composition (the paper's eq. 3): displace the (subdivided) face along its normals by a map in mm.

    v' = v + w · s · d(uv(v)) · n(v)

with d the displacement map in millimetres sampled bilinearly at the vertex UV, n Blender's vertex normal, w the
skin weight (the Displace modifier's vertex group) and s the strength. Every step follows Blender's Displace
modifier exactly, so the core and the Blender scene agree:
- UV of a vertex = the UV of the first polygon corner that uses it (`FaceTopology.vertex_uvs`);
- texel centres at ((i + 0.5)/W, (j + 0.5)/H), row 0 = v 0, bilinear; outside the unit tile the map reads 0
  (the texture's CLIP extension), so eyes, teeth and the mouth socket in other tiles are never displaced;
- vertex normals are face normals weighted by the corner angles (Blender's `normals_calc_verts`).
Every function takes numpy arrays or torch tensors; with tensors the result is differentiable in the vertices
and the map (image fitting needs both).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import ShapeError
from ..facemodel.base import FaceTopology, is_torch

MM_PER_CM = 10.0
MM_PER_M = 1000.0


class _Np:
    @staticmethod
    def cross(a, b):
        return np.cross(a, b)

    @staticmethod
    def norm(a):
        return np.linalg.norm(a, axis=-1, keepdims=True)

    @staticmethod
    def acos(x):
        return _acos_approx(np.abs(np.clip(x, -1.0, 1.0)), np.sqrt, x < 0, np.where)

    @staticmethod
    def scatter_add(values, index, size):
        # values (..., N, C) summed into (..., size, C) at index (N,)
        out = np.zeros(values.shape[:-2] + (size, values.shape[-1]), dtype=values.dtype)
        np.add.at(out, (..., index, slice(None)), values)
        return out

    @staticmethod
    def floor(x):
        return np.floor(x)

    @staticmethod
    def where(c, a, b):
        return np.where(c, a, b)

    @staticmethod
    def as_index(x):
        return x.astype(np.int64)


class _Torch:
    @staticmethod
    def cross(a, b):
        import torch

        return torch.linalg.cross(a, b, dim=-1)

    @staticmethod
    def norm(a):
        return a.norm(dim=-1, keepdim=True)

    @staticmethod
    def acos(x):
        import torch

        # Clamp inside (-1, 1): the gradient is infinite at the ends (degenerate, zero-angle corners).
        m = x.clamp(-1.0 + 1e-7, 1.0 - 1e-7)
        return _acos_approx(m.abs(), torch.sqrt, m < 0, torch.where)

    @staticmethod
    def scatter_add(values, index, size):
        import torch

        idx = torch.as_tensor(index, device=values.device, dtype=torch.long)
        out = values.new_zeros(values.shape[:-2] + (size, values.shape[-1]))
        return out.index_add(-2, idx, values)

    @staticmethod
    def floor(x):
        return x.floor()

    @staticmethod
    def where(c, a, b):
        import torch

        return torch.where(c, a, b)

    @staticmethod
    def as_index(x):
        import torch

        return x.to(torch.long)


def _acos_approx(m, sqrt, negative, where):
    """Blender's `safe_acos_approx` (max error 4.5e-5 rad), which weights its vertex normals: m = |x| <= 1."""
    a = sqrt(1.0 - m) * (1.5707963267 + m * (-0.213300989 + m * (0.077980478 + m * -0.02164095)))
    return where(negative, np.pi - a, a)


def _xp(*arrays):
    return _Torch if any(is_torch(a) for a in arrays) else _Np


@dataclasses.dataclass(frozen=True, eq=False)
class CornerIndex:
    """Per-corner neighbour indices of a topology, precomputed once (numpy int64)."""

    verts: np.ndarray  # (C,) vertex of each corner
    prev_verts: np.ndarray  # (C,) vertex of the previous corner in its polygon
    next_verts: np.ndarray  # (C,) vertex of the next corner in its polygon
    poly: np.ndarray  # (C,) polygon of each corner
    first_verts: np.ndarray  # (C,) first vertex of the corner's polygon (a local origin for Newell's sum)
    num_polygons: int

    @classmethod
    def of(cls, topology: FaceTopology) -> CornerIndex:
        offsets = topology.poly_offsets.astype(np.int64)
        sizes = np.diff(offsets)
        poly = np.repeat(np.arange(len(sizes)), sizes)
        local = np.arange(len(topology.corner_verts)) - offsets[:-1][poly]
        start, n = offsets[:-1][poly], sizes[poly]
        cv = topology.corner_verts.astype(np.int64)
        return cls(cv, cv[start + (local - 1) % n], cv[start + (local + 1) % n], poly, cv[start], len(sizes))


def face_normals(vertices, corners: CornerIndex):
    """(..., F, 3) unit polygon normals (Newell's method; equals Blender's for triangles and quads)."""
    xp = _xp(vertices)
    # Relative to each polygon's first vertex: Newell's sum on absolute float32 positions loses precision.
    origin = vertices[..., corners.first_verts, :]
    v = vertices[..., corners.verts, :] - origin
    vn = vertices[..., corners.next_verts, :] - origin
    area2 = xp.scatter_add(xp.cross(v, vn), corners.poly, corners.num_polygons)  # (..., F, 3), twice the area
    return area2 / xp.where(xp.norm(area2) > 0, xp.norm(area2), 1.0 + 0 * xp.norm(area2))


def vertex_normals(vertices, topology: FaceTopology | CornerIndex):
    """(..., V, 3) unit vertex normals: face normals weighted by the corner angle, as Blender computes them
    (including its polynomial approximation of acos).

    Args:
        vertices: (..., V, 3) any length unit.
        topology: the mesh's polygons (or its precomputed CornerIndex).
    """
    corners = topology if isinstance(topology, CornerIndex) else CornerIndex.of(topology)
    xp = _xp(vertices)
    fn = face_normals(vertices, corners)
    v = vertices[..., corners.verts, :]
    e_prev = vertices[..., corners.prev_verts, :] - v
    e_next = vertices[..., corners.next_verts, :] - v
    e_prev = e_prev / xp.where(xp.norm(e_prev) > 0, xp.norm(e_prev), 1.0 + 0 * xp.norm(e_prev))
    e_next = e_next / xp.where(xp.norm(e_next) > 0, xp.norm(e_next), 1.0 + 0 * xp.norm(e_next))
    angle = xp.acos((e_prev * e_next).sum(-1))[..., None]  # (..., C, 1)
    acc = xp.scatter_add(fn[..., corners.poly, :] * angle, corners.verts, vertices.shape[-2])
    length = xp.norm(acc)
    return acc / xp.where(length > 0, length, 1.0 + 0 * length)


def sample_map(map_mm, uv, extension: str = "CLIP"):
    """Bilinear samples of a map at UVs with Blender's image-texture convention.

    Args:
        map_mm: (..., H, W) displacement in mm, row 0 = v 0 (the image bottom).
        uv: (N, 2) or (..., N, 2) UVs; NaN UVs (unused vertices) read 0.
        extension: "CLIP" (0 outside the unit tile, Blender's CLIP) or "REPEAT" (wrap around).
    Returns:
        (..., N) values in mm.
    """
    if extension not in ("CLIP", "REPEAT"):
        raise ShapeError(f"extension must be 'CLIP' or 'REPEAT', got {extension!r}")
    xp = _xp(map_mm, uv)
    if xp is _Torch and not is_torch(uv):
        import torch

        uv = torch.as_tensor(np.asarray(uv), device=map_mm.device, dtype=map_mm.dtype)
    h, w = map_mm.shape[-2], map_mm.shape[-1]
    u, v = uv[..., 0], uv[..., 1]
    valid = (u == u) & (v == v)  # not NaN
    if extension == "CLIP":
        valid = valid & (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    u = xp.where(valid, u, 0 * u)
    v = xp.where(valid, v, 0 * v)
    x = u * w - 0.5
    y = v * h - 0.5
    x0f, y0f = xp.floor(x), xp.floor(y)
    fx, fy = x - x0f, y - y0f
    x0, y0 = xp.as_index(x0f), xp.as_index(y0f)
    x1, y1 = x0 + 1, y0 + 1
    if extension == "CLIP":
        # Blender's CLIP reads texels beyond the border as 0 (a zero-padded bilinear filter; measured in bpy 5.0).
        fx0, fx1 = (1 - fx) * (x0 >= 0), fx * (x1 < w)
        fy0, fy1 = (1 - fy) * (y0 >= 0), fy * (y1 < h)
    else:
        fx0, fx1, fy0, fy1 = 1 - fx, fx, 1 - fy, fy
    x0, x1, y0, y1 = x0 % w, x1 % w, y0 % h, y1 % h
    flat = map_mm.reshape(*map_mm.shape[:-2], h * w)

    def at(yy, xx):
        return flat[..., yy * w + xx]

    val = at(y0, x0) * fx0 * fy0 + at(y0, x1) * fx1 * fy0 + at(y1, x0) * fx0 * fy1 + at(y1, x1) * fx1 * fy1
    return xp.where(valid, val, 0 * val)


@dataclasses.dataclass(frozen=True, eq=False)
class Composed:
    """The displaced surface and what produced it (all on the subdivided mesh when a subdivision was given)."""

    vertices_cm: object  # (..., V', 3) displaced vertices
    base_vertices_cm: object  # (..., V', 3) before displacement
    normals: object  # (..., V', 3) unit vertex normals of the base surface
    offsets_mm: object  # (..., V') w · s · d along the normal, in mm
    topology: FaceTopology  # the mesh the vertices belong to


def compose_detail(
    vertices_cm,
    topology: FaceTopology,
    map_mm,
    weights=None,
    strength: float = 1.0,
    subdivision=None,
    extension: str = "CLIP",
) -> Composed:
    """Eq. 3: the face surface displaced along its normals by a detail map in mm.

    Args:
        vertices_cm: (..., V, 3) coarse face vertices in cm (numpy or torch).
        topology: the coarse mesh's polygons and UVs.
        map_mm: (H, W) or (..., H, W) displacement map in mm, row 0 = v 0.
        weights: (V,) skin weights in [0, 1] (None: every vertex), as the Displace modifier's vertex group.
        strength: multiplier of the map (1 = the map's millimetres).
        subdivision: a `detail.subdivide.Subdivision` of `topology` (None: level 0, the coarse mesh).
        extension: how UVs outside the unit tile read the map ("CLIP": 0).
    """
    if map_mm.ndim < 2:
        raise ShapeError(f"map_mm must be (..., H, W), got shape {tuple(map_mm.shape)}")
    if vertices_cm.shape[-1] != 3:
        raise ShapeError(f"vertices_cm must be (..., V, 3), got shape {tuple(vertices_cm.shape)}")
    n_coarse = vertices_cm.shape[-2]
    w = np.ones(n_coarse, np.float32) if weights is None else np.asarray(weights, np.float32)
    if w.shape != (n_coarse,):
        raise ShapeError(f"weights must be (V,) = ({n_coarse},), got {w.shape}")
    if subdivision is not None:
        base = subdivision.apply(vertices_cm)
        topo = subdivision.topology
        w = subdivision.apply_weights(w)
    else:
        base, topo = vertices_cm, topology
    xp = _xp(base, map_mm)
    uv = topo.vertex_uvs(base.shape[-2])
    normals = vertex_normals(base, topo)
    values = sample_map(map_mm, uv, extension)  # (..., V')
    if xp is _Torch:
        import torch

        w = torch.as_tensor(w, device=base.device, dtype=base.dtype)
    offsets = values * w * strength
    displaced = base + normals * (offsets / MM_PER_CM)[..., None]
    return Composed(displaced, base, normals, offsets, topo)
