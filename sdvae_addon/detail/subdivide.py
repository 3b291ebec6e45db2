"""Catmull-Clark subdivision as sparse matrices, matching Blender's Subdivision Surface modifier.

The result reproduces what Blender 5.0's Subsurf modifier (OpenSubdiv, Catmull-Clark) outputs for the same mesh:
vertex positions, the order of vertices and polygons, the corner order of each polygon and the UVs. Blender lays the
subdivided mesh out per ptex face (`blenkernel/intern/subdiv_foreach.cc`):

- vertices: the V coarse vertices first (same indices), then 2**levels - 1 vertices per coarse edge in edge order,
  running from `edges[e, 0]` to `edges[e, 1]`, then the inner vertices of each coarse polygon in polygon order;
- polygons: all quads, grouped by coarse polygon in order; each quad's corners follow its ptex grid
  (u, v), (u+du, v), (u+du, v+dv), (u, v+dv).

The vertex order therefore depends on the coarse mesh's edge order: pass the Blender mesh's edges
(`mesh.edges.foreach_get("vertices", ...)`), or build the Blender mesh with `from_pydata(verts, edges, faces)` using
`mesh_edges(topology)` (Blender keeps explicit edges in the given order).

Blender's Subsurf settings reproduced exactly (see `BLENDER_SETTINGS`): `use_limit_surface=False` (positions are the
refined control points; `limit_surface=True` evaluates them on the limit surface like the modifier's default),
`boundary_smooth='ALL'`, `uv_smooth='PRESERVE_BOUNDARIES'` or `'NONE'`, no creases. Vertex-group weights are
interpolated linearly (bilinearly per ptex face) by the modifier, so they use `weight_matrix`, not `vertex_matrix`.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ShapeError
from ..facemodel.base import FaceTopology, is_torch

log = logging.getLogger(__name__)

# The Subsurf modifier settings this module reproduces (the limit surface flag follows `limit_surface`).
BLENDER_SETTINGS = {
    "subdivision_type": "CATMULL_CLARK",
    "use_limit_surface": False,
    "uv_smooth": "PRESERVE_BOUNDARIES",
    "boundary_smooth": "ALL",
    "use_creases": True,  # no crease data on the mesh, so this changes nothing
    "use_custom_normals": False,
}
UV_SMOOTH_MODES = ("PRESERVE_BOUNDARIES", "NONE")
BOUNDARY_SMOOTH_MODES = ("ALL", "PRESERVE_CORNERS")
MAX_LEVELS = 6

# Vertex rules of one refinement step.
_SMOOTH = "smooth"  # Catmull-Clark, boundaries as smooth creases (positions, boundary_smooth='ALL')
_CORNERS = "corners"  # as _SMOOTH, but vertices of a single polygon on the boundary stay fixed ('PRESERVE_CORNERS')
_LINEAR_BOUNDARY = "linear_boundary"  # smooth inside, boundary vertices fixed, boundary edges linear (UVs)
_LINEAR = "linear"  # bilinear everywhere (vertex-group weights, uv_smooth='NONE')


@dataclasses.dataclass(frozen=True, eq=False)
class Subdivision:
    """A subdivision as matrices: refined values = matrix @ coarse values (rows follow Blender's order)."""

    vertex_matrix: sp.csr_matrix  # (V', V) float32: subdivided vertex positions
    uv_matrix: sp.csr_matrix  # (T', T) float32: subdivided UVs from the coarse `topology.uvs`
    weight_matrix: sp.csr_matrix  # (V', V) float32: vertex-group weights (Blender interpolates them linearly)
    topology: FaceTopology  # the subdivided mesh (quads); corner_uvs index the T' uvs
    levels: int
    _torch_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_matrix.shape[0])

    def apply(self, vertices):
        """Subdivided vertices: (..., V, 3) numpy array or torch tensor -> (..., V', 3), same units.

        The torch path is differentiable (a sparse matrix product on the input's device and dtype).
        """
        return _apply(self.vertex_matrix, vertices, "vertex_matrix", self._torch_cache)

    def apply_weights(self, weights):
        """Subdivided per-vertex scalars, e.g. vertex-group weights: (..., V) -> (..., V'), numpy or torch."""
        expanded = weights[..., None]
        return _apply(self.weight_matrix, expanded, "weight_matrix", self._torch_cache)[..., 0]


def _apply(matrix: sp.csr_matrix, x, name: str, cache: dict):
    n_out, n_in = matrix.shape
    if x.ndim < 2 or x.shape[-2] != n_in:
        raise ShapeError(f"expected an array of shape (..., {n_in}, C) for {name}, got {tuple(x.shape)}")
    lead, c = tuple(x.shape[:-2]), x.shape[-1]
    if is_torch(x):
        import torch

        key = (name, str(x.device), x.dtype)
        if key not in cache:
            coo = matrix.tocoo()
            idx = torch.from_numpy(np.stack([coo.row, coo.col]).astype(np.int64))
            val = torch.from_numpy(coo.data).to(x.dtype)
            cache[key] = torch.sparse_coo_tensor(idx, val, matrix.shape).coalesce().to(x.device)
        flat = x.reshape(-1, n_in, c).permute(1, 0, 2).reshape(n_in, -1)
        out = torch.sparse.mm(cache[key], flat)
        return out.reshape(n_out, -1, c).permute(1, 0, 2).reshape(*lead, n_out, c)
    x = np.asarray(x)
    flat = np.moveaxis(x.reshape(-1, n_in, c), 1, 0).reshape(n_in, -1)
    out = np.asarray(matrix @ flat, dtype=np.result_type(x.dtype, np.float32))
    return np.moveaxis(out.reshape(n_out, -1, c), 0, 1).reshape(*lead, n_out, c)


# --------------------------------------------------------------------------------------------------------------
# Edges


def mesh_edges(topology: FaceTopology, num_maps: int = 1) -> np.ndarray:
    """(E, 2) int32 edges in the order Blender's `mesh_calc_edges` gives them (each edge as (low, high)).

    Blender walks polygons in order, each from its closing edge (last corner, first corner), and keeps first
    occurrences; meshes of 1000+ polygons are split into `num_maps` = min(8, CPU threads) rounded down to a power
    of two tables by `low & (num_maps - 1)`, concatenated in table order. `num_maps=1` is the order of small meshes
    and the one to pass with `from_pydata(verts, edges, faces)`, which keeps explicit edges as given.
    """
    corner_verts, offsets = topology.corner_verts, topology.poly_offsets
    sizes = np.diff(offsets)
    # Corner sequence per polygon: last, first, second, ...; each corner c pairs with its successor.
    start = np.repeat(offsets[:-1], sizes)
    local = np.arange(len(corner_verts)) - start
    n = np.repeat(sizes, sizes)
    seq = start + (local - 1) % n
    a, b = corner_verts[seq], corner_verts[start + local]
    low, high = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    keys = low << 32 | high
    _, first = np.unique(keys, return_index=True)
    first = np.sort(first)
    edges = np.stack([low[first], high[first]], axis=1)
    if num_maps > 1 and topology.num_polygons >= 1000:
        edges = edges[np.argsort(edges[:, 0] & (num_maps - 1), kind="stable")]
    return edges.astype(np.int32)


def _next_corner(offsets: np.ndarray) -> np.ndarray:
    nxt = np.arange(1, offsets[-1] + 1)
    nxt[offsets[1:] - 1] = offsets[:-1]
    return nxt


def _corner_edges(corner_verts: np.ndarray, offsets: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(C,) index of the edge from each corner to the next one; ShapeError if `edges` doesn't match the faces."""
    a, b = corner_verts, corner_verts[_next_corner(offsets)]
    ck = np.minimum(a, b).astype(np.int64) << 32 | np.maximum(a, b)
    ek = np.minimum(edges[:, 0], edges[:, 1]).astype(np.int64) << 32 | np.maximum(edges[:, 0], edges[:, 1])
    order = np.argsort(ek)
    pos = np.clip(np.searchsorted(ek[order], ck), 0, len(ek) - 1)
    found = ek[order][pos] == ck
    if len(np.unique(ek)) != len(ek) or not found.all() or len(np.unique(ck)) != len(ek):
        raise ShapeError(
            f"the {len(edges)} edges do not match the polygons' {len(np.unique(ck))} distinct edges (duplicates, "
            "loose or missing edges): pass the Blender mesh's own edges or mesh_edges(topology)"
        )
    return order[pos]


# --------------------------------------------------------------------------------------------------------------
# One Catmull-Clark step on a general polygon mesh; refined vertices are [vertex points, edge points, face points].


@dataclasses.dataclass(frozen=True)
class _Mesh:
    corner_verts: np.ndarray  # (C,)
    offsets: np.ndarray  # (F+1,)
    num_verts: int
    edges: np.ndarray  # (E, 2)
    corner_edges: np.ndarray  # (C,) edge from corner c to the next corner

    @staticmethod
    def build(corner_verts, offsets, num_verts, edges=None) -> _Mesh:
        if edges is None:
            a, b = corner_verts, corner_verts[_next_corner(offsets)]
            keys = np.minimum(a, b).astype(np.int64) << 32 | np.maximum(a, b)
            uniq, inverse = np.unique(keys, return_inverse=True)
            edges = np.stack([uniq >> 32, uniq & 0xFFFFFFFF], axis=1)
            return _Mesh(corner_verts, offsets, num_verts, edges, inverse.reshape(-1))
        return _Mesh(corner_verts, offsets, num_verts, edges, _corner_edges(corner_verts, offsets, edges))


def _csr(rows, cols, vals, shape) -> sp.csr_matrix:
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


def _vertex_classes(m: _Mesh):
    """Per vertex: valence, interior flag, smooth-boundary (crease) flag; and per edge: its face count."""
    e_faces = np.bincount(m.corner_edges, minlength=len(m.edges))
    bnd = e_faces == 1
    valence = np.bincount(m.edges.ravel(), minlength=m.num_verts)
    v_bnd = np.bincount(m.edges[bnd].ravel(), minlength=m.num_verts)
    v_bad = np.bincount(m.edges[e_faces > 2].ravel(), minlength=m.num_verts) > 0
    v_faces = np.bincount(m.corner_verts, minlength=m.num_verts)
    interior = (v_bnd == 0) & ~v_bad & (valence == v_faces) & (valence >= 2)
    crease = (v_bnd == 2) & ~v_bad & (valence == v_faces + 1)
    return valence, interior, crease, e_faces, v_faces


def _refine_matrix(m: _Mesh, rule: str) -> sp.csr_matrix:
    """(V+E+F, V) float64 one Catmull-Clark step (`rule` picks the vertex and boundary rules)."""
    V, E = m.num_verts, len(m.edges)
    sizes = np.diff(m.offsets)
    F = len(sizes)
    face_of = np.repeat(np.arange(F), sizes)
    fmat = sp.csr_matrix((1.0 / sizes[face_of], (face_of, m.corner_verts)), shape=(F, V))
    e0, e1 = m.edges[:, 0], m.edges[:, 1]
    eidx = np.arange(E)
    if rule == _LINEAR:
        emat = _csr([eidx, eidx], [e0, e1], [np.full(E, 0.5)] * 2, (E, V))
        return sp.vstack([sp.identity(V, format="csr"), emat, fmat]).tocsr()
    valence, interior, crease, e_faces, v_faces = _vertex_classes(m)
    # Edge points: smooth (ends + adjacent face points) / 4 on two-face edges, else the midpoint.
    smooth_e = e_faces == 2
    w_end = np.where(smooth_e, 0.25, 0.5)
    ef = sp.csr_matrix((np.where(smooth_e, 0.25, 0.0)[m.corner_edges], (m.corner_edges, face_of)), shape=(E, F))
    emat = _csr([eidx, eidx], [e0, e1], [w_end, w_end], (E, V)) + ef @ fmat
    # Vertex points. Interior valence n: (n-2)/n v + sum(edge neighbours)/n^2 + sum(face points)/n^2.
    n = valence.astype(np.float64)
    inv_n2 = np.where(interior, 1.0 / np.maximum(n, 1) ** 2, 0.0)
    if rule == _LINEAR_BOUNDARY:  # every boundary vertex stays where it is
        crease = np.zeros_like(crease)
    elif rule == _CORNERS:
        crease &= v_faces >= 2
    fixed = ~interior & ~crease
    self_w = np.where(interior, (n - 2) / np.maximum(n, 1), 0.0) + np.where(crease, 0.75, 0.0) + fixed
    bnd_e = e_faces == 1
    w01 = inv_n2[e0] + np.where(bnd_e & crease[e0], 0.125, 0.0)  # weight of e1 in row e0
    w10 = inv_n2[e1] + np.where(bnd_e & crease[e1], 0.125, 0.0)
    vidx = np.arange(V)
    vmat = _csr([vidx, e0, e1], [vidx, e1, e0], [self_w, w01, w10], (V, V))
    vf = sp.csr_matrix((inv_n2[m.corner_verts], (m.corner_verts, face_of)), shape=(V, F))
    vmat = vmat + vf @ fmat
    return sp.vstack([vmat, emat, fmat]).tocsr()


def _limit_matrix(m: _Mesh, rule: str, corner_steps: int) -> sp.csr_matrix:
    """(V, V) float64 limit-point masks of a quad mesh, as Blender's OpenSubdiv patches evaluate them.

    A smooth boundary vertex of a single polygon is not taken to its limit: Blender's patch there evaluates to the
    vertex after `corner_steps` more refinement steps (the modifier's `quality` minus the levels; measured).
    """
    V = m.num_verts
    if rule == _LINEAR:
        return sp.identity(V, format="csr")
    valence, interior, crease, e_faces, v_faces = _vertex_classes(m)
    if rule == _LINEAR_BOUNDARY:
        crease = np.zeros_like(crease)
    elif rule == _CORNERS:
        crease &= v_faces >= 2
    # Boundary rows (self, each boundary neighbour): the limit (4, 1) / 6, or the corner's refined position.
    wv, wn = np.where(crease, 4 / 6, 0.0), np.where(crease, 1 / 6, 0.0)
    state = np.eye(3)  # the vertex and its two boundary neighbours, over (vertex, neighbour a, neighbour b)
    for _ in range(max(corner_steps, 0)):
        state = np.stack([(6 * state[0] + state[1] + state[2]) / 8, (state[0] + state[1]) / 2, (state[0] + state[2]) / 2])
    corner = crease & (v_faces == 1)
    wv, wn = np.where(corner, state[0, 0], wv), np.where(corner, state[0, 1], wn)
    n = valence.astype(np.float64)
    # Interior: (n^2 v + 4 sum(edge neighbours) + sum(diagonals)) / (n (n + 5)).
    den = np.where(interior, n * (n + 5), 1.0)
    self_w = np.where(interior, n * n / den, 0.0) + wv + (~interior & ~crease)
    e0, e1 = m.edges[:, 0], m.edges[:, 1]
    bnd_e = e_faces == 1
    w01 = np.where(interior[e0], 4 / den[e0], 0.0) + np.where(bnd_e & crease[e0], wn[e0], 0.0)
    w10 = np.where(interior[e1], 4 / den[e1], 0.0) + np.where(bnd_e & crease[e1], wn[e1], 0.0)
    cv = m.corner_verts
    diag = cv[np.repeat(m.offsets[:-1], 4) + (np.arange(len(cv)) + 2) % 4]
    wd = np.where(interior[cv], 1 / den[cv], 0.0)
    vidx = np.arange(V)
    return _csr([vidx, e0, e1, cv], [vidx, e1, e0, diag], [self_w, w01, w10, wd], (V, V))


def _refine_topology(m: _Mesh) -> _Mesh:
    """The refined quad mesh: the child of corner c (its id is c) is (vertex c, edge c, face, previous edge)."""
    V, E = m.num_verts, len(m.edges)
    C = len(m.corner_verts)
    sizes = np.diff(m.offsets)
    face_of = np.repeat(np.arange(len(sizes)), sizes)
    prev = np.arange(C) - 1
    prev[m.offsets[:-1]] = m.offsets[1:] - 1
    quads = np.stack([m.corner_verts, V + m.corner_edges, np.full(C, V + E) + face_of, V + m.corner_edges[prev]], 1)
    return _Mesh.build(quads.reshape(-1), np.arange(0, 4 * C + 1, 4), V + E + len(sizes))


def _refine_grids(grids: np.ndarray, cell_face: np.ndarray, cell_rot: np.ndarray, m: _Mesh):
    """Refine stacked ptex grids (P, r, r) of vertex ids of quad mesh `m` into (P, 2r-1, 2r-1) grids of `m`'s child.

    `cell_face` (P, r-1, r-1) is the quad of each grid cell and `cell_rot` the quad corner at the cell's (x, y)
    (its corners k, k+1, k+2, k+3 are (x, y), (x+1, y), (x+1, y+1), (x, y+1)).
    """
    V, E = m.num_verts, len(m.edges)
    P, r = grids.shape[0], grids.shape[1]
    base = m.offsets[cell_face]
    ce = m.corner_edges
    out = np.empty((P, 2 * r - 1, 2 * r - 1), dtype=np.int64)
    out[:, ::2, ::2] = grids
    out[:, 0:-1:2, 1::2] = V + ce[base + cell_rot]  # bottom edges of each cell
    out[:, -1, 1::2] = V + ce[base[:, -1] + (cell_rot[:, -1] + 2) % 4]  # top edges of the last row
    out[:, 1::2, 0:-1:2] = V + ce[base + (cell_rot + 3) % 4]  # left edges
    out[:, 1::2, -1] = V + ce[base[:, :, -1] + (cell_rot[:, :, -1] + 1) % 4]  # right edges of the last column
    out[:, 1::2, 1::2] = V + E + cell_face
    new_face = np.empty((P, 2 * r - 2, 2 * r - 2), dtype=np.int64)
    new_rot = np.empty_like(new_face)
    # Sub-cell (i, j) of a cell lies at the quad's corner rot + c and starts at its child's corner c'.
    for (i, j), c, c_child in (((0, 0), 0, 0), ((1, 0), 1, 3), ((1, 1), 2, 2), ((0, 1), 3, 1)):
        new_face[:, j::2, i::2] = base + (cell_rot + c) % 4
        new_rot[:, j::2, i::2] = c_child
    return out, new_face, new_rot


# --------------------------------------------------------------------------------------------------------------
# Blender's layout of the subdivided mesh


def _edge_vertex(edges: np.ndarray, e: np.ndarray, start: np.ndarray, k: np.ndarray, V: int, res: int) -> np.ndarray:
    """Id of the k-th (1-based) subdivided vertex on coarse edge e, counted from its end vertex `start`."""
    base = V + e * (res - 2)
    return np.where(edges[e, 0] == start, base + k - 1, base + (res - 2) - k)


def _ngon_cells(n: int, r: int) -> np.ndarray:
    """(n (r-1)^2, 3) (ptex, x, y) of each quad of an n-gon in Blender's polygon order (`subdiv_foreach_loops`)."""
    cells = [(c, x, y) for c in range(n) for y in range(1, r - 2) for x in range(1, r - 1)]
    cells += [((c + 1) % n, row, r - 2) for c in range(n) for row in range(1, r - 2)]
    if r >= 3:
        cells += [(c, r - 2, r - 2) for c in range(n)]
    for c in range(n):
        cells += [(c, i, 0) for i in range(r - 1)] + [(c, 0, i + 1) for i in range(r - 2)]
    return np.array(cells, dtype=np.int64).reshape(-1, 3)


def _quad_cells(res: int) -> np.ndarray:
    """((res-1)^2, 2) (x, y) of each quad of a coarse quad in Blender's polygon order."""
    cells = [(x, y) for y in range(1, res - 2) for x in range(1, res - 2)]
    cells += [(i, 0) for i in range(res - 2)] + [(res - 2, i) for i in range(res - 2)]
    cells += [(res - 2 - i, res - 2) for i in range(res - 2)] + [(0, res - 2 - i) for i in range(res - 2)]
    return np.array(cells, dtype=np.int64)


def _cell_corners(grids: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(..., len(cells), 4) grid values at each cell's corners (u,v), (u+1,v), (u+1,v+1), (u,v+1); grids (..., r, r)."""
    x, y = cells[:, -2], cells[:, -1]
    if cells.shape[1] == 3:
        p = cells[:, 0]
        pick = [grids[:, p, y, x], grids[:, p, y, x + 1], grids[:, p, y + 1, x + 1], grids[:, p, y + 1, x]]
    else:
        pick = [grids[:, y, x], grids[:, y, x + 1], grids[:, y + 1, x + 1], grids[:, y + 1, x]]
    return np.stack(pick, axis=-1)


def _fvar_ids(topology: FaceTopology) -> tuple[np.ndarray, np.ndarray]:
    """Per corner UV-vertex id as Blender's OpenSubdiv converter welds them, and a coarse uv index per id.

    Blender (`BKE_mesh_uv_vert_map_create`, `use_winding=True`) joins the corners of a vertex whose UVs coincide
    (it uses a 1e-4 tolerance; exact equality here) and whose polygons have the same UV winding.
    """
    uv = topology.uvs[topology.corner_uvs].astype(np.float64)
    prev = np.arange(len(uv)) - 1
    prev[topology.poly_offsets[:-1]] = topology.poly_offsets[1:] - 1
    cross = (uv[:, 0] - uv[prev, 0]) * (uv[:, 1] + uv[prev, 1])
    winding = np.add.reduceat(cross, topology.poly_offsets[:-1]) > 0
    sizes = topology.polygon_sizes
    key = np.stack([topology.corner_verts, np.repeat(winding, sizes), *topology.uvs[topology.corner_uvs].view(np.int32).T], 1)
    _, first, ids = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return ids.reshape(-1), topology.corner_uvs[first]


def _check(topology: FaceTopology, num_vertices: int, levels: int) -> None:
    cv, off = np.asarray(topology.corner_verts), np.asarray(topology.poly_offsets)
    if not isinstance(levels, (int, np.integer)) or not 0 <= levels <= MAX_LEVELS:
        raise ShapeError(f"subdivision levels must be an integer in 0..{MAX_LEVELS}, got {levels!r}")
    if off.ndim != 1 or len(off) < 2 or off[0] != 0 or off[-1] != len(cv) or (np.diff(off) < 3).any():
        raise ShapeError("poly_offsets must start at 0, end at len(corner_verts) and give polygons of 3+ corners")
    if len(cv) and (cv.min() < 0 or cv.max() >= num_vertices):
        raise ShapeError(f"corner_verts index vertices outside 0..{num_vertices - 1}")
    if len(topology.corner_uvs) != len(cv) or (len(cv) and topology.corner_uvs.max() >= len(topology.uvs)):
        raise ShapeError(f"corner_uvs must have {len(cv)} entries indexing the {len(topology.uvs)} uvs")
    if (cv == cv[_next_corner(off)]).any():
        raise ShapeError("a polygon uses the same vertex twice in a row (degenerate edge); clean the mesh first")


def subdivide(
    topology: FaceTopology,
    num_vertices: int,
    levels: int,
    *,
    edges: np.ndarray | None = None,
    limit_surface: bool = False,
    uv_smooth: str = "PRESERVE_BOUNDARIES",
    boundary_smooth: str = "ALL",
    quality: int = 3,
) -> Subdivision:
    """Catmull-Clark subdivision matrices of a polygon mesh, laid out like Blender's Subsurf modifier output.

    Args:
        topology: the coarse mesh (triangles, quads, n-gons; boundaries, seams and several pieces are fine).
        num_vertices: V, the number of coarse vertices (unused vertices stay as they are).
        levels: subdivision levels, 0 (identity) to MAX_LEVELS; the modifier's `levels`/`render_levels`.
        edges: (E, 2) the Blender mesh's edges in its order; None uses `mesh_edges(topology)`.
        limit_surface: evaluate on the limit surface (Blender's `use_limit_surface=True`), else the refined points.
        uv_smooth: 'PRESERVE_BOUNDARIES' (Blender's default) or 'NONE' (linear UVs).
        boundary_smooth: 'ALL' (Blender's default) or 'PRESERVE_CORNERS' (single-polygon boundary vertices pinned).
        quality: the modifier's `quality`; only used with `limit_surface` (exact for levels <= quality).
    Returns:
        a Subdivision with (V', V) vertex and weight matrices, the (T', T) uv matrix and the subdivided topology.
    """
    _check(topology, num_vertices, levels)
    if uv_smooth not in UV_SMOOTH_MODES:
        raise ShapeError(f"uv_smooth must be one of {UV_SMOOTH_MODES}, got {uv_smooth!r}")
    cv = np.asarray(topology.corner_verts, dtype=np.int64)
    off = np.asarray(topology.poly_offsets, dtype=np.int64)
    edges = mesh_edges(topology) if edges is None else np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ShapeError(f"edges must have shape (E, 2), got {edges.shape}")
    edges = edges.astype(np.int64)
    V, E, F = int(num_vertices), len(edges), len(off) - 1
    T = len(topology.uvs)
    if levels == 0:
        eye = sp.identity(V, dtype=np.float32, format="csr")
        return Subdivision(eye, sp.identity(T, dtype=np.float32, format="csr"), eye, topology, 0)
    if boundary_smooth not in BOUNDARY_SMOOTH_MODES:
        raise ShapeError(f"boundary_smooth must be one of {BOUNDARY_SMOOTH_MODES}, got {boundary_smooth!r}")
    uv_rule = _LINEAR_BOUNDARY if uv_smooth == "PRESERVE_BOUNDARIES" else _LINEAR
    pos_rule = _SMOOTH if boundary_smooth == "ALL" else _CORNERS
    fvar, fvar_uv = _fvar_ids(topology)
    m0 = _Mesh.build(cv, off, V, edges)
    meshes = {"pos": m0, "uv": _Mesh.build(fvar, off, int(fvar.max()) + 1)}
    mats = {"pos": sp.identity(V, format="csr"), "weight": sp.identity(V, format="csr")}
    mats["uv"] = sp.csr_matrix((np.ones(len(fvar_uv)), (np.arange(len(fvar_uv)), fvar_uv)), shape=(len(fvar_uv), T))
    sizes = np.diff(off)
    quad_faces, ngon_faces = np.flatnonzero(sizes == 4), np.flatnonzero(sizes != 4)
    ng_sizes = sizes[ngon_faces]
    ng_local = np.arange(ng_sizes.sum()) - np.repeat(np.cumsum(ng_sizes) - ng_sizes, ng_sizes)
    ng_corner = np.repeat(off[ngon_faces], ng_sizes) + ng_local
    ng_prev = np.repeat(off[ngon_faces], ng_sizes) + (ng_local - 1) % np.repeat(ng_sizes, ng_sizes)
    # Ptex grids of ids: one per quad (from level 0) and one per n-gon corner (from level 1, after the first split).
    # Cell faces and rotations are shared by the position and UV meshes (same polygons, same corner order).
    ids = {"pos": cv, "uv": fvar}
    grid_q = {k: c[off[quad_faces, None, None] + np.array([[0, 1], [3, 2]])] for k, c in ids.items()}
    face_q, rot_q = quad_faces[:, None, None], np.zeros((len(quad_faces), 1, 1), dtype=np.int64)
    grid_n: dict[str, np.ndarray] = {}
    face_n, rot_n = ng_corner[:, None, None], np.zeros((len(ng_corner), 1, 1), dtype=np.int64)
    for level in range(1, levels + 1):
        for key, rule in (("pos", pos_rule), ("uv", uv_rule)):
            m = meshes[key]
            mats[key] = _refine_matrix(m, rule) @ mats[key]
            if key == "pos":
                mats["weight"] = _refine_matrix(m, _LINEAR) @ mats["weight"]
            grid_q[key], new_face_q, new_rot_q = _refine_grids(grid_q[key], face_q, rot_q, m)
            if level == 1:  # an n-gon corner's ptex: (corner, next edge, face point, previous edge)
                g = [ids[key][ng_corner], m.num_verts + m.corner_edges[ng_corner]]
                g += [m.num_verts + m.corner_edges[ng_prev], m.num_verts + len(m.edges) + np.repeat(ngon_faces, ng_sizes)]
                grid_n[key] = np.stack(g, axis=1)[:, [[0, 1], [2, 3]]]
            else:
                grid_n[key], new_face_n, new_rot_n = _refine_grids(grid_n[key], face_n, rot_n, m)
            meshes[key] = _refine_topology(m)
        face_q, rot_q = new_face_q, new_rot_q
        if level > 1:
            face_n, rot_n = new_face_n, new_rot_n
    if limit_surface:
        mats["pos"] = _limit_matrix(meshes["pos"], pos_rule, quality - levels) @ mats["pos"]
        mats["uv"] = _limit_matrix(meshes["uv"], uv_rule, quality - levels) @ mats["uv"]
    return _blender_layout(topology, m0, levels, meshes["pos"].num_verts, mats, grid_q, grid_n, quad_faces, ngon_faces)


def _blender_layout(topology, m0, levels, num_refined, mats, grid_q, grid_n, quad_faces, ngon_faces) -> Subdivision:
    """Permute the refined vertices into Blender's order and build the subdivided polygons from the ptex grids."""
    V, E, edges, ce = m0.num_verts, len(m0.edges), m0.edges, m0.corner_edges
    cv, off = m0.corner_verts, m0.offsets
    sizes = np.diff(off)
    res, r = 2**levels + 1, 2 ** (levels - 1) + 1  # grid points per side of a quad's ptex, of an n-gon's ptexes
    inner_count = np.where(sizes == 4, (res - 2) ** 2, 1 + sizes * (r - 1) * (r - 2))
    inner_start = V + E * (res - 2) + np.cumsum(inner_count) - inner_count
    num_out = int(V + E * (res - 2) + inner_count.sum())
    # Blender ids on each quad's grid (y, x): corners, edge vertices along the four sides, then the inner rows.
    c = [off[quad_faces] + k for k in range(4)]
    k = np.arange(1, res - 1)[None, :]
    bq = np.empty((len(quad_faces), res, res), dtype=np.int64)
    bq[:, 0, 0], bq[:, 0, -1], bq[:, -1, -1], bq[:, -1, 0] = (cv[ci] for ci in c)
    bq[:, 0, 1:-1] = _edge_vertex(edges, ce[c[0]][:, None], cv[c[0]][:, None], k, V, res)
    bq[:, 1:-1, -1] = _edge_vertex(edges, ce[c[1]][:, None], cv[c[1]][:, None], k, V, res)
    bq[:, -1, 1:-1] = _edge_vertex(edges, ce[c[2]][:, None], cv[c[2]][:, None], res - 1 - k, V, res)
    bq[:, 1:-1, 0] = _edge_vertex(edges, ce[c[3]][:, None], cv[c[3]][:, None], res - 1 - k, V, res)
    inner = np.arange((res - 2) ** 2).reshape(res - 2, res - 2)
    bq[:, 1:-1, 1:-1] = inner_start[quad_faces, None, None] + inner
    # ... and on each n-gon corner's ptex: (0,0) the corner, u along the next edge, v along the previous one,
    # (1,1) the face centre; a ptex owns its u=1 line, its v=1 line is the previous ptex's u=1 line.
    n = np.repeat(sizes[ngon_faces], sizes[ngon_faces])
    corner = np.concatenate([np.arange(off[f], off[f + 1]) for f in ngon_faces]) if len(ngon_faces) else n
    local = corner - np.repeat(off[ngon_faces], sizes[ngon_faces])
    prev = corner - local + (local - 1) % np.maximum(n, 1)
    start = np.repeat(inner_start[ngon_faces], sizes[ngon_faces])[:, None]
    per_ptex = (r - 1) * (r - 2)
    k = np.arange(1, r)[None, :]
    bn = np.empty((len(corner), r, r), dtype=np.int64)
    bn[:, 0, 0] = cv[corner]
    bn[:, 0, 1:] = _edge_vertex(edges, ce[corner][:, None], cv[corner][:, None], k, V, res)
    bn[:, 1:, 0] = _edge_vertex(edges, ce[prev][:, None], cv[corner][:, None], k, V, res)
    bn[:, -1, -1] = start[:, 0]
    if r >= 3:
        own = np.arange(per_ptex).reshape(r - 2, r - 1)
        bn[:, 1:-1, 1:] = (start + 1 + local[:, None] * per_ptex)[:, :, None] + own
        prev_local = ((local - 1) % np.maximum(n, 1))[:, None]
        bn[:, -1, 1:-1] = start + 1 + prev_local * per_ptex + np.arange(r - 2)[None, :] * (r - 1) + (r - 2)
    perm = np.full(num_out, -1, dtype=np.int64)
    perm[:V] = np.arange(V)  # loose vertices keep their place
    perm[bq] = grid_q["pos"]
    perm[bn] = grid_n["pos"]
    if num_refined != num_out or (perm < 0).any():
        raise ShapeError("internal error: the refined mesh does not map onto Blender's vertex layout")
    # Polygons, grouped by coarse polygon in order.
    face_count = np.where(sizes == 4, (res - 1) ** 2, sizes * (r - 1) ** 2)
    face_start = np.cumsum(face_count) - face_count
    out_v = np.empty(4 * int(face_count.sum()), dtype=np.int64)
    out_uv = np.empty_like(out_v)
    cells = _quad_cells(res)
    slots = 4 * face_start[quad_faces, None] + np.arange(4 * len(cells))
    out_v[slots] = _cell_corners(bq, cells).reshape(len(quad_faces), -1)
    out_uv[slots] = _cell_corners(grid_q["uv"], cells).reshape(len(quad_faces), -1)
    ptex_start = np.cumsum(sizes[ngon_faces]) - sizes[ngon_faces]
    for size in np.unique(sizes[ngon_faces]):
        sel = sizes[ngon_faces] == size
        faces, ptex = ngon_faces[sel], ptex_start[sel, None] + np.arange(size)
        cells = _ngon_cells(int(size), r)
        slots = 4 * face_start[faces, None] + np.arange(4 * len(cells))
        out_v[slots] = _cell_corners(bn[ptex], cells).reshape(len(faces), -1)
        out_uv[slots] = _cell_corners(grid_n["uv"][ptex], cells).reshape(len(faces), -1)
    vertex_matrix = mats["pos"][perm].astype(np.float32)
    weight_matrix = mats["weight"][perm].astype(np.float32)
    uv_matrix = mats["uv"].tocsr().astype(np.float32)
    for mat in (vertex_matrix, weight_matrix, uv_matrix):
        mat.eliminate_zeros()
    uvs = np.asarray(uv_matrix @ topology.uvs.astype(np.float64), dtype=np.float32)
    out = FaceTopology(
        corner_verts=out_v.astype(np.int32),
        poly_offsets=np.arange(0, len(out_v) + 1, 4, dtype=np.int32),
        uvs=uvs,
        corner_uvs=out_uv.astype(np.int32),
    )
    log.debug("subdivided %d -> %d vertices, %d polygons (level %d)", V, num_out, out.num_polygons, levels)
    return Subdivision(vertex_matrix, uv_matrix, weight_matrix, out, levels)
