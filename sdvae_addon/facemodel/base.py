"""The face model interface: topology, UVs, landmark and skin sets, and `vertices(identity, expression)`.

Conventions (shared by every loader):
- vertices are in centimetres, in the model's own axes (ICT: Y up, +Z out of the face);
- polygons are stored as in Blender: a flat array of corner vertex indices plus offsets, so quads and
  triangles mix freely (`poly_offsets[f]:poly_offsets[f+1]` are the corners of polygon f);
- UVs are per corner (`corner_uvs` indexes `uvs`), so UV seams are kept; the detail map covers the unit tile.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..errors import ShapeError


@dataclasses.dataclass(frozen=True, eq=False)
class FaceTopology:
    """Polygons and UVs of a face mesh (Blender's layout: corners + offsets)."""

    corner_verts: np.ndarray  # (C,) int32, vertex index of each polygon corner
    poly_offsets: np.ndarray  # (F+1,) int32, polygon f uses corners poly_offsets[f]:poly_offsets[f+1]
    uvs: np.ndarray  # (T, 2) float32, UV coordinates (u right, v up; v=0 is the image bottom)
    corner_uvs: np.ndarray  # (C,) int32, index into `uvs` of each corner

    @property
    def num_polygons(self) -> int:
        return int(len(self.poly_offsets) - 1)

    @property
    def polygon_sizes(self) -> np.ndarray:
        """(F,) int32 number of corners of each polygon."""
        return np.diff(self.poly_offsets).astype(np.int32)

    def polygons(self) -> list[np.ndarray]:
        """The polygons as a list of vertex-index arrays (convenient, slow: use corners for bulk work)."""
        return np.split(self.corner_verts, self.poly_offsets[1:-1])

    def triangles(self) -> np.ndarray:
        """(T, 3) int32 fan triangulation of every polygon (for trimesh, ray casting, rendering)."""
        sizes = self.polygon_sizes
        tris = []
        for n in np.unique(sizes):
            starts = self.poly_offsets[:-1][sizes == n]
            for k in range(1, n - 1):
                tris.append(np.stack([starts, starts + k, starts + k + 1], axis=1))
        order = np.argsort(np.concatenate([t[:, 0] for t in tris]), kind="stable")
        corners = np.concatenate(tris)[order]
        return self.corner_verts[corners].astype(np.int32)

    def vertex_uvs(self, num_vertices: int) -> np.ndarray:
        """(V, 2) one UV per vertex: the UV of the first polygon corner that uses the vertex.

        This is the rule Blender's Displace modifier applies (MOD_get_texture_coords: "verts are given the UV
        from the first face that uses them"). Vertices used by no polygon get NaN so callers can mask them.
        """
        uv = np.full((num_vertices, 2), np.nan, dtype=np.float32)
        # Reverse order so the first corner's assignment is the one that survives fancy-index assignment.
        rev = slice(None, None, -1)
        uv[self.corner_verts[rev]] = self.uvs[self.corner_uvs[rev]]
        return uv


@dataclasses.dataclass(frozen=True, eq=False)
class FaceModel:
    """A parametric face model. Subclasses implement `vertices()`; everything else is plain data."""

    name: str
    neutral_cm: np.ndarray  # (V, 3) float32
    topology: FaceTopology
    expression_names: tuple[str, ...]  # (E,)
    landmark_vertices: np.ndarray  # (68,) int32, Multi-PIE 68-point landmark vertex indices
    skin_vertices: np.ndarray  # (S,) int32, the vertices the detail map may move (face, head and neck)
    parts: dict[str, tuple[int, int]]  # name -> [first, last] vertex index (inclusive), e.g. "face"
    source: str = ""  # where the model was loaded from
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.neutral_cm.shape[0])

    @property
    def num_expressions(self) -> int:
        return len(self.expression_names)

    @property
    def num_identities(self) -> int:
        raise NotImplementedError

    def skin_mask(self) -> np.ndarray:
        """(V,) float32 weight 1 on skin vertices, 0 elsewhere (the Displace vertex group)."""
        w = np.zeros(self.num_vertices, dtype=np.float32)
        w[self.skin_vertices] = 1.0
        return w

    def expression_index(self, name: str) -> int:
        try:
            return self.expression_names.index(name)
        except ValueError:
            raise ShapeError(
                f"unknown expression name {name!r} for face model {self.name}; known names: "
                + ", ".join(self.expression_names)
            ) from None

    def vertices(self, identity=None, expression=None):
        """Vertices in cm for identity and expression coefficients.

        Args:
            identity: (..., I) or None (zeros). numpy array or torch tensor; fewer than I coefficients use the
                first modes.
            expression: (..., E) or None (zeros, the neutral face).
        Returns:
            (..., V, 3) vertices in cm, numpy float32 for numpy input; a torch tensor (differentiable, on the
            input's device and dtype) when either argument is a tensor.
        """
        raise NotImplementedError

    def vertices_torch(self, identity, expression):
        """`vertices` for torch tensors (convenience alias that insists on torch)."""
        import torch

        if not (isinstance(identity, torch.Tensor) or isinstance(expression, torch.Tensor)):
            raise ShapeError("vertices_torch needs at least one torch.Tensor argument")
        return self.vertices(identity, expression)


def is_torch(x) -> bool:
    """True when x is a torch tensor, without importing torch when it is not already imported."""
    import sys

    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def check_coefficients(x, max_len: int, what: str):
    """Validate a coefficient array (..., K) with K <= max_len; returns it unchanged (numpy float32 or tensor)."""
    if x is None:
        return None
    if not is_torch(x):
        x = np.asarray(x, dtype=np.float32)
    if x.ndim == 0:
        raise ShapeError(f"{what} coefficients must be a vector (..., K), got a scalar")
    if x.shape[-1] > max_len:
        raise ShapeError(f"{what} coefficients have {x.shape[-1]} entries; this model has {max_len}")
    finite = bool(x.isfinite().all()) if is_torch(x) else bool(np.isfinite(x).all())
    if not finite:
        raise ShapeError(f"{what} coefficients contain NaN or infinity")
    return x
