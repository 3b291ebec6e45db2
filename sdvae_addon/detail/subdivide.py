"""Catmull-Clark subdivision as sparse matrices that reproduce Blender's Subdivision Surface modifier.

Matched against Blender 5.0.1: positions, vertex, polygon and corner order, UVs and vertex-group weights. Blender lays
the result out per ptex face straight from the coarse mesh (`blenkernel/intern/subdiv_foreach.cc`; level 2 is not
level 1 applied twice): the V coarse vertices first, then 2**levels - 1 vertices per coarse edge in edge order (from
`edges[e, 0]` to `edges[e, 1]`), then each polygon's inner vertices; quads grouped by coarse polygon, each quad's
corners in its ptex grid's order (u,v), (u+1,v), (u+1,v+1), (u,v+1). The vertex order thus depends on the coarse
edge order: pass the Blender mesh's edges, or build it with `from_pydata(verts, mesh_edges(topology), faces)`.
Vertex-group weights are interpolated linearly (bilinearly per ptex face), hence `weight_matrix`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import warnings

import numpy as np
import scipy.sparse as sp

from ..errors import ShapeError
from ..facemodel.base import FaceTopology, is_torch

log = logging.getLogger(__name__)

# The Subsurf modifier settings `subdivide`'s defaults reproduce: Blender's defaults, creases off (so that creases
# added by hand cannot break the match).
SUBSURF_SETTINGS = {"subdivision_type": "CATMULL_CLARK", "use_limit_surface": True, "quality": 3,
                    "uv_smooth": "PRESERVE_BOUNDARIES", "boundary_smooth": "ALL", "use_creases": False,
                    "use_custom_normals": False}  # fmt: skip
UV_SMOOTH_MODES = ("PRESERVE_BOUNDARIES", "NONE")
BOUNDARY_SMOOTH_MODES = ("ALL", "PRESERVE_CORNERS")
MAX_LEVELS = 6
# Vertex rules of one refinement step.
_SMOOTH = "smooth"  # Catmull-Clark, boundaries as smooth creases (positions, boundary_smooth='ALL')
_CORNERS = "corners"  # as _SMOOTH, but boundary vertices of a single polygon stay fixed ('PRESERVE_CORNERS')
_LINEAR_BOUNDARY = "linear_boundary"  # smooth inside, boundary vertices fixed, boundary edges linear (UV islands)
_LINEAR = "linear"  # bilinear everywhere (vertex-group weights, uv_smooth='NONE')


@dataclasses.dataclass(frozen=True, eq=False)
class Subdivision:
    """A subdivision as matrices: refined values = matrix @ coarse values (rows in Blender's order)."""

    vertex_matrix: sp.csr_matrix  # (V', V) float32: subdivided vertex positions
    uv_matrix: sp.csr_matrix  # (T', T) float32: subdivided UVs from the coarse `uvs`
    weight_matrix: sp.csr_matrix  # (V', V) float32: vertex-group weights (interpolated linearly by Blender)
    topology: FaceTopology  # the subdivided mesh (quads); its corner_uvs index the T' uvs
    levels: int
    _torch_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_matrix.shape[0])

    def apply(self, vertices):
        """Subdivided vertices: (..., V, 3) numpy array or torch tensor -> (..., V', 3), same units.

        The torch path runs a sparse product on the input's device and dtype and is differentiable.
        """
        return _apply(self.vertex_matrix, vertices, "vertex", self._torch_cache)

    def apply_weights(self, weights):
        """Subdivided per-vertex scalars such as vertex-group weights: (..., V) -> (..., V'), numpy or torch."""
        weights = weights if is_torch(weights) else np.asarray(weights)
        return _apply(self.weight_matrix, weights[..., None], "weight", self._torch_cache)[..., 0]


def _apply(matrix: sp.csr_matrix, x, name: str, cache: dict):
    n_out, n_in = matrix.shape
    if x.ndim < 2 or x.shape[-2] != n_in:
        raise ShapeError(f"expected shape (..., {n_in}, C) for the {name} matrix, got {tuple(x.shape)}")
    lead, c = tuple(x.shape[:-2]), x.shape[-1]
    if is_torch(x):
        key = (name, str(x.device), x.dtype)
        if key not in cache:
            cache[key] = (_torch_csr(matrix, x), _torch_csr(matrix.T.tocsr(), x))
        flat = x.reshape(-1, n_in, c).permute(1, 0, 2).reshape(n_in, -1)
        out = _sparse_matmul().apply(*cache[key], flat)
        return out.reshape(n_out, -1, c).permute(1, 0, 2).reshape(*lead, n_out, c)
    x = np.asarray(x)
    flat = np.moveaxis(x.reshape(-1, n_in, c), 1, 0).reshape(n_in, -1)
    out = np.asarray(matrix @ flat, dtype=np.result_type(x.dtype, np.float32))
    return np.moveaxis(out.reshape(n_out, -1, c), 0, 1).reshape(*lead, n_out, c)


def _torch_csr(matrix: sp.csr_matrix, like):
    import torch

    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        as_t = functools.partial(torch.as_tensor, device=like.device)
        return torch.sparse_csr_tensor(
            as_t(matrix.indptr.astype(np.int64)), as_t(matrix.indices.astype(np.int64)),
            as_t(matrix.data, dtype=like.dtype), matrix.shape,
        )  # fmt: skip


@functools.cache
def _sparse_matmul():
    """A torch autograd Function: (M, M^T, x) -> M @ x with dx = M^T @ dy (M is constant)."""
    import torch

    class SparseMatmul(torch.autograd.Function):
        @staticmethod
        def forward(ctx, matrix, matrix_t, x):
            ctx.matrix_t = matrix_t
            return matrix @ x

        @staticmethod
        def backward(ctx, grad):
            return None, None, ctx.matrix_t @ grad

    return SparseMatmul


# ---------------------------------------------------------------------------------------------------------------
# Edges


def mesh_edges(topology: FaceTopology, num_maps: int = 1) -> np.ndarray:
    """(E, 2) int32 edges, each (low, high), in the order Blender's `mesh_calc_edges` creates them.

    Blender walks the polygons in order, each from its closing edge (last corner, first corner), and keeps first
    occurrences. Meshes of 1000+ polygons are split into `num_maps` tables by `low & (num_maps - 1)` and joined in
    table order, where num_maps = min(8, CPU threads) rounded down to a power of two: that order depends on the
    machine, so build Blender meshes with explicit edges (`num_maps=1`) or pass the mesh's own edges.
    """
    b = np.asarray(topology.corner_verts)
    a = b[_prev_corner(np.asarray(topology.poly_offsets))]
    low, high = np.minimum(a, b).astype(np.int64), np.maximum(a, b).astype(np.int64)
    first = np.sort(np.unique(low << 32 | high, return_index=True)[1])
    edges = np.stack([low[first], high[first]], axis=1)
    if num_maps > 1 and topology.num_polygons >= 1000:
        edges = edges[np.argsort(edges[:, 0] & (num_maps - 1), kind="stable")]
    return edges.astype(np.int32)


def _next_corner(offsets: np.ndarray) -> np.ndarray:
    nxt = np.arange(1, offsets[-1] + 1)
    nxt[offsets[1:] - 1] = offsets[:-1]
    return nxt


def _prev_corner(offsets: np.ndarray) -> np.ndarray:
    prev = np.arange(-1, offsets[-1] - 1)
    prev[offsets[:-1]] = offsets[1:] - 1
    return prev


def _edge_keys(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.minimum(a, b).astype(np.int64) << 32 | np.maximum(a, b)


# ---------------------------------------------------------------------------------------------------------------
# One Catmull-Clark step on a polygon mesh; refined vertices are [vertex points, edge points, face points].


@dataclasses.dataclass(frozen=True)
class _Mesh:
    corner_verts: np.ndarray  # (C,)
    offsets: np.ndarray  # (F+1,)
    num_verts: int
    edges: np.ndarray  # (E, 2)
    corner_edges: np.ndarray  # (C,) the edge from each corner to the next one

    @staticmethod
    def build(corner_verts: np.ndarray, offsets: np.ndarray, num_verts: int, edges=None) -> _Mesh:
        ck = _edge_keys(corner_verts, corner_verts[_next_corner(offsets)])
        if edges is None:
            uniq, inverse = np.unique(ck, return_inverse=True)
            edges = np.stack([uniq >> 32, uniq & 0xFFFFFFFF], axis=1)
            return _Mesh(corner_verts, offsets, num_verts, edges, inverse.reshape(-1))
        ek = _edge_keys(edges[:, 0], edges[:, 1])
        order = np.argsort(ek)
        pos = np.searchsorted(ek[order], ck).clip(0, len(ek) - 1)
        if len(np.unique(ek)) != len(ek) or (ek[order][pos] != ck).any() or len(np.unique(ck)) != len(ek):
            raise ShapeError(
                f"the {len(ek)} edges do not match the polygons' {len(np.unique(ck))} edges (duplicate, loose or "
                "missing edges): pass the Blender mesh's own edges or mesh_edges(topology)"
            )
        return _Mesh(corner_verts, offsets, num_verts, edges, order[pos])

    def refined(self) -> _Mesh:
        """The refined quad mesh: corner c's child (id c) is (vertex c, edge c, face, previous edge)."""
        V, E, C = self.num_verts, len(self.edges), len(self.corner_verts)
        sizes = np.diff(self.offsets)
        face = V + E + np.repeat(np.arange(len(sizes)), sizes)
        prev = _prev_corner(self.offsets)
        cv, ce, pe = self.corner_verts, self.corner_edges, self.corner_edges[prev]
        quads = np.stack([cv, V + ce, face, V + pe], axis=1)
        # Child edges: 2e = (edges[e, 0], edge point), 2e+1 = (edge point, edges[e, 1]); 2E+c = (edge c point, face).
        mid = V + np.arange(E)
        edges = np.concatenate([np.stack([self.edges[:, 0], mid, mid, self.edges[:, 1]], 1).reshape(-1, 2),
                                np.stack([V + ce, face], 1)])  # fmt: skip
        side = lambda e: 2 * e + (self.edges[e, 0] != cv)  # noqa: E731  (the half of edge e at this corner)
        corner_edges = np.stack([side(ce), 2 * E + np.arange(C), 2 * E + prev, side(pe)], axis=1)
        return _Mesh(quads.reshape(-1), np.arange(0, 4 * C + 1, 4), V + E + len(sizes), edges, corner_edges.reshape(-1))

    def classes(self, rule: str):
        """Per vertex: valence, interior and smooth-boundary (crease) flags, face count; per edge: face count."""
        e_faces = np.bincount(self.corner_edges, minlength=len(self.edges))
        valence = np.bincount(self.edges.ravel(), minlength=self.num_verts)
        v_bnd = np.bincount(self.edges[e_faces == 1].ravel(), minlength=self.num_verts)
        v_bad = np.bincount(self.edges[e_faces > 2].ravel(), minlength=self.num_verts) > 0  # non-manifold: fixed
        v_faces = np.bincount(self.corner_verts, minlength=self.num_verts)
        interior = (v_bnd == 0) & ~v_bad & (valence == v_faces) & (valence >= 2)
        crease = (v_bnd == 2) & ~v_bad & (valence == v_faces + 1) & (rule != _LINEAR_BOUNDARY)
        crease &= (v_faces >= 2) | (rule != _CORNERS)
        return valence, interior, crease, v_faces, e_faces


def _csr(rows, cols, vals, shape) -> sp.csr_matrix:
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


def _refine_matrix(m: _Mesh, rule: str) -> sp.csr_matrix:
    """(V+E+F, V) float64 matrix of one refinement step of `m` under `rule`."""
    V, E = m.num_verts, len(m.edges)
    sizes = np.diff(m.offsets)
    face_of = np.repeat(np.arange(len(sizes)), sizes)
    fmat = sp.csr_matrix((1.0 / sizes[face_of], (face_of, m.corner_verts)), shape=(len(sizes), V))
    e0, e1, eidx, vidx = m.edges[:, 0], m.edges[:, 1], np.arange(E), np.arange(V)
    if rule == _LINEAR:
        emat = _csr([eidx, eidx], [e0, e1], [np.full(E, 0.5)] * 2, (E, V))
        return sp.vstack([sp.identity(V, format="csr"), emat, fmat]).tocsr()
    valence, interior, crease, v_faces, e_faces = m.classes(rule)
    # Edge points: (two ends + two face points) / 4 on edges between two polygons, else the midpoint.
    w_end = np.where(e_faces == 2, 0.25, 0.5)
    w_face = np.where(e_faces == 2, 0.25, 0.0)[m.corner_edges]
    emat = _csr([eidx, eidx], [e0, e1], [w_end, w_end], (E, V))
    emat = emat + sp.csr_matrix((w_face, (m.corner_edges, face_of)), shape=(E, len(sizes))) @ fmat
    # Vertex points. Interior, valence n: (n-2)/n v + (edge neighbours + face points) / n^2; crease (1, 6, 1) / 8.
    n = np.maximum(valence, 1).astype(np.float64)
    inv_n2 = np.where(interior, 1 / n**2, 0.0)
    self_w = np.where(interior, (n - 2) / n, 0.0) + np.where(crease, 0.75, 0.0) + (~interior & ~crease)
    bnd = e_faces == 1
    w01 = inv_n2[e0] + np.where(bnd & crease[e0], 0.125, 0.0)  # the weight of e1 in e0's row
    w10 = inv_n2[e1] + np.where(bnd & crease[e1], 0.125, 0.0)
    vmat = _csr([vidx, e0, e1], [vidx, e1, e0], [self_w, w01, w10], (V, V))
    vmat = vmat + sp.csr_matrix((inv_n2[m.corner_verts], (m.corner_verts, face_of)), shape=(V, len(sizes))) @ fmat
    return sp.vstack([vmat, emat, fmat]).tocsr()


def _limit_matrix(m: _Mesh, rule: str, corner_steps: int) -> sp.csr_matrix:
    """(V, V) float64 limit-point masks of a quad mesh, as Blender's OpenSubdiv patches evaluate them.

    Blender does not take a smooth boundary vertex of a single polygon to its limit: its patch evaluates to the
    vertex after `corner_steps` more steps (the modifier's quality minus the levels; measured on Blender 5.0.1).
    """
    V = m.num_verts
    if rule == _LINEAR:
        return sp.identity(V, format="csr")
    valence, interior, crease, v_faces, e_faces = m.classes(rule)
    state = np.eye(3)  # a boundary vertex and its two boundary neighbours over (vertex, neighbour a, neighbour b)
    for _ in range(max(corner_steps, 0)):
        v, a, b = state
        state = np.stack([(6 * v + a + b) / 8, (v + a) / 2, (v + b) / 2])
    corner = crease & (v_faces == 1)
    w_self = np.where(corner, state[0, 0], np.where(crease, 4 / 6, 0.0))  # the crease limit is (1, 4, 1) / 6
    w_side = np.where(corner, state[0, 1], np.where(crease, 1 / 6, 0.0))
    # Interior, valence n: (n^2 v + 4 edge neighbours + diagonal neighbours) / (n (n + 5)).
    n = valence.astype(np.float64)
    den = np.where(interior, n * (n + 5), 1.0)
    self_w = np.where(interior, n * n / den, 0.0) + w_self + (~interior & ~crease)
    e0, e1, bnd = m.edges[:, 0], m.edges[:, 1], e_faces == 1
    w01 = np.where(interior[e0], 4 / den[e0], 0.0) + np.where(bnd, w_side[e0], 0.0)
    w10 = np.where(interior[e1], 4 / den[e1], 0.0) + np.where(bnd, w_side[e1], 0.0)
    cv = m.corner_verts
    diag = cv[np.repeat(m.offsets[:-1], 4) + (np.arange(len(cv)) + 2) % 4]
    vidx = np.arange(V)
    return _csr([vidx, e0, e1, cv], [vidx, e1, e0, diag], [self_w, w01, w10, interior[cv] / den[cv]], (V, V))


# ---------------------------------------------------------------------------------------------------------------
# Ptex grids: which refined vertex sits at each grid point of each ptex face, level after level.


def _refine_grids(grids: dict, face: np.ndarray, rot: np.ndarray, meshes: dict):
    """Refine stacked (P, r, r) id grids of quad meshes into (P, 2r-1, 2r-1) grids of their refined meshes.

    `face` (P, r-1, r-1) is the quad under each grid cell and `rot` its corner at the cell's (x, y): the quad's
    corners rot, rot+1, rot+2, rot+3 sit at (x, y), (x+1, y), (x+1, y+1), (x, y+1). Both are shared by all meshes.
    """
    base = meshes["pos"].offsets[face]
    out = {}
    for key, grid in grids.items():
        V, E, ce = meshes[key].num_verts, len(meshes[key].edges), meshes[key].corner_edges
        g = np.empty((grid.shape[0], 2 * grid.shape[1] - 1, 2 * grid.shape[2] - 1), dtype=np.int64)
        g[:, ::2, ::2] = grid
        g[:, 0:-1:2, 1::2] = V + ce[base + rot]  # bottom edges of the cells
        g[:, -1, 1::2] = V + ce[base[:, -1] + (rot[:, -1] + 2) % 4]  # top edges of the last row
        g[:, 1::2, 0:-1:2] = V + ce[base + (rot + 3) % 4]  # left edges
        g[:, 1::2, -1] = V + ce[base[:, :, -1] + (rot[:, :, -1] + 1) % 4]  # right edges of the last column
        g[:, 1::2, 1::2] = V + E + face
        out[key] = g
    new_face = np.empty((face.shape[0], 2 * face.shape[1], 2 * face.shape[2]), dtype=np.int64)
    new_rot = np.empty_like(new_face)
    # Sub-cell (i, j) of a cell is the child of the quad's corner rot + c and starts at that child's corner c'.
    for (i, j), c, c_child in (((0, 0), 0, 0), ((1, 0), 1, 3), ((1, 1), 2, 2), ((0, 1), 3, 1)):
        new_face[:, j::2, i::2] = base + (rot + c) % 4
        new_rot[:, j::2, i::2] = c_child
    return out, new_face, new_rot


def _ngon_grids(meshes: dict, ids: dict, corner: np.ndarray, prev: np.ndarray, face: np.ndarray):
    """Level-1 (P, 2, 2) grids of each non-quad corner's ptex: (corner, next edge point; previous edge, face point)."""
    grids = {}
    for key, m in meshes.items():
        g = [ids[key][corner], m.num_verts + m.corner_edges[corner], m.num_verts + m.corner_edges[prev]]
        grids[key] = np.stack([*g, m.num_verts + len(m.edges) + face], axis=1)[:, [[0, 1], [2, 3]]]
    return grids, corner[:, None, None], np.zeros((len(corner), 1, 1), dtype=np.int64)


def _fvar_ids(topology: FaceTopology) -> tuple[np.ndarray, np.ndarray]:
    """Per corner UV-vertex id as Blender's OpenSubdiv converter welds UVs, and one coarse uv index per id.

    Blender (`BKE_mesh_uv_vert_map_create`, use_winding) joins a vertex's corners whose UVs coincide (within 1e-4;
    exact equality here) and whose polygons have the same UV winding, whatever their uv indices.
    """
    uv = np.ascontiguousarray(topology.uvs[topology.corner_uvs], dtype=np.float32) + np.float32(0)  # no -0.0
    prev = _prev_corner(np.asarray(topology.poly_offsets))
    uv64 = uv.astype(np.float64)
    cross = (uv64[:, 0] - uv64[prev, 0]) * (uv64[:, 1] + uv64[prev, 1])
    winding = np.add.reduceat(cross, topology.poly_offsets[:-1]) > 0
    key = np.stack([topology.corner_verts, np.repeat(winding, topology.polygon_sizes), *uv.view(np.int32).T], 1)
    _, first, ids = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return ids.reshape(-1), topology.corner_uvs[first]


# ---------------------------------------------------------------------------------------------------------------
# Blender's layout of the subdivided mesh


def _edge_vertex(edges: np.ndarray, e: np.ndarray, start: np.ndarray, k, V: int, res: int) -> np.ndarray:
    """Blender id of the k-th (1-based) subdivided vertex on coarse edge e, counted from its end vertex `start`."""
    base = V + e * (res - 2)
    return np.where(edges[e, 0] == start, base + k - 1, base + (res - 2) - k)


def _quad_cells(res: int) -> np.ndarray:
    """((res-1)^2, 2) (x, y) cells of a coarse quad's ptex in Blender's polygon order: inner rows, then the rim."""
    cells = [(x, y) for y in range(1, res - 2) for x in range(1, res - 2)]
    cells += [(i, 0) for i in range(res - 2)] + [(res - 2, i) for i in range(res - 2)]
    cells += [(res - 2 - i, res - 2) for i in range(res - 2)] + [(0, res - 2 - i) for i in range(res - 2)]
    return np.array(cells, dtype=np.int64)


def _ngon_cells(n: int, r: int) -> np.ndarray:
    """(n (r-1)^2, 3) (ptex, x, y) cells of an n-gon in Blender's polygon order (`subdiv_foreach_loops_special`)."""
    cells = [(c, x, y) for c in range(n) for y in range(1, r - 2) for x in range(1, r - 1)]
    cells += [((c + 1) % n, row, r - 2) for c in range(n) for row in range(1, r - 2)]
    cells += [(c, r - 2, r - 2) for c in range(n)] if r >= 3 else []
    for c in range(n):
        cells += [(c, i, 0) for i in range(r - 1)] + [(c, 0, i + 1) for i in range(r - 2)]
    return np.array(cells, dtype=np.int64)


def _cell_corners(grids: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(G, len(cells) * 4) grid values at each cell's corners (x,y), (x+1,y), (x+1,y+1), (x,y+1)."""
    p = (cells[:, 0],) if cells.shape[1] == 3 else ()
    x, y = cells[:, -2], cells[:, -1]
    picks = [grids[(slice(None), *p, y + j, x + i)] for i, j in ((0, 0), (1, 0), (1, 1), (0, 1))]
    return np.stack(picks, axis=-1).reshape(len(grids), -1)


def _blender_ids(m0: _Mesh, levels: int, quads: np.ndarray, corner: np.ndarray, prev: np.ndarray):
    """Blender's vertex ids on the (Q, res, res) quad ptex grids and the (P, r, r) n-gon corner ptex grids."""
    V, edges, ce, cv, off = m0.num_verts, m0.edges, m0.corner_edges, m0.corner_verts, m0.offsets
    sizes = np.diff(off)
    res, r = 2**levels + 1, 2 ** (levels - 1) + 1
    inner_count = np.where(sizes == 4, (res - 2) ** 2, 1 + sizes * (r - 1) * (r - 2))
    inner_start = V + len(edges) * (res - 2) + np.cumsum(inner_count) - inner_count
    c = [off[quads, None] + k for k in range(4)]
    k = np.arange(1, res - 1)[None, :]
    bq = np.empty((len(quads), res, res), dtype=np.int64)
    bq[:, 0, 0], bq[:, 0, -1], bq[:, -1, -1], bq[:, -1, 0] = (cv[ci[:, 0]] for ci in c)
    bq[:, 0, 1:-1] = _edge_vertex(edges, ce[c[0]], cv[c[0]], k, V, res)  # sides: corner 0 -> 1, 1 -> 2, ...
    bq[:, 1:-1, -1] = _edge_vertex(edges, ce[c[1]], cv[c[1]], k, V, res)
    bq[:, -1, 1:-1] = _edge_vertex(edges, ce[c[2]], cv[c[2]], res - 1 - k, V, res)
    bq[:, 1:-1, 0] = _edge_vertex(edges, ce[c[3]], cv[c[3]], res - 1 - k, V, res)
    bq[:, 1:-1, 1:-1] = inner_start[quads, None, None] + np.arange((res - 2) ** 2).reshape(res - 2, res - 2)
    # An n-gon corner's ptex: (0,0) the corner, u along the next edge, v along the previous one, (1,1) the centre
    # (the polygon's first inner vertex); a ptex owns its u=1 line, its v=1 line is the previous ptex's u=1 line.
    local = corner - off[np.searchsorted(off, corner, side="right") - 1]
    n = np.diff(off)[np.searchsorted(off, corner, side="right") - 1]
    start = inner_start[np.searchsorted(off, corner, side="right") - 1][:, None]
    per_ptex, k = (r - 1) * (r - 2), np.arange(1, r)[None, :]
    bn = np.empty((len(corner), r, r), dtype=np.int64)
    bn[:, 0, 0] = cv[corner]
    bn[:, 0, 1:] = _edge_vertex(edges, ce[corner, None], cv[corner, None], k, V, res)
    bn[:, 1:, 0] = _edge_vertex(edges, ce[prev, None], cv[corner, None], k, V, res)
    bn[:, -1, -1] = start[:, 0]
    if r >= 3:
        own = np.arange(per_ptex).reshape(r - 2, r - 1)
        bn[:, 1:-1, 1:] = (start + 1 + local[:, None] * per_ptex)[:, :, None] + own
        prev_start = start + 1 + ((local - 1) % n)[:, None] * per_ptex
        bn[:, -1, 1:-1] = prev_start + np.arange(r - 2)[None, :] * (r - 1) + (r - 2)
    return bq, bn, int(V + len(edges) * (res - 2) + inner_count.sum())


def _check(topology: FaceTopology, num_vertices: int, levels: int) -> None:
    cv, off = np.asarray(topology.corner_verts), np.asarray(topology.poly_offsets)
    if not isinstance(levels, (int, np.integer)) or not 0 <= levels <= MAX_LEVELS:
        raise ShapeError(f"subdivision levels must be an integer in 0..{MAX_LEVELS}, got {levels!r}")
    if off.ndim != 1 or len(off) < 2 or off[0] != 0 or off[-1] != len(cv) or (np.diff(off) < 3).any():
        raise ShapeError("poly_offsets must start at 0, end at len(corner_verts) and give polygons of 3+ corners")
    if len(cv) and (cv.min() < 0 or cv.max() >= num_vertices):
        raise ShapeError(f"corner_verts index vertices outside 0..{num_vertices - 1} (num_vertices={num_vertices})")
    uvs, cu = np.asarray(topology.uvs), np.asarray(topology.corner_uvs)
    bad_uv = uvs.ndim != 2 or uvs.shape[1] != 2 or cu.shape != cv.shape
    if bad_uv or (len(cu) and not 0 <= cu.min() <= cu.max() < len(uvs)):
        raise ShapeError(f"uvs must be (T, 2) and corner_uvs ({len(cv)},) index them, got {uvs.shape}, {cu.shape}")
    if (cv == cv[_next_corner(off)]).any():
        raise ShapeError("a polygon uses the same vertex twice in a row (a degenerate edge): clean the mesh first")


def subdivide(
    topology: FaceTopology,
    num_vertices: int,
    levels: int,
    *,
    edges: np.ndarray | None = None,
    limit_surface: bool = True,
    quality: int = 3,
    uv_smooth: str = "PRESERVE_BOUNDARIES",
    boundary_smooth: str = "ALL",
) -> Subdivision:
    """Catmull-Clark subdivision matrices, laid out like the output of Blender's Subsurf modifier.

    Args:
        topology: the coarse mesh: triangles, quads, n-gons; boundaries, UV seams and several pieces are fine.
        num_vertices: V, the number of coarse vertices (vertices no polygon uses stay where they are).
        levels: 0 (identity) to MAX_LEVELS, the modifier's `levels` / `render_levels`.
        edges: (E, 2) the Blender mesh's edges in its order (they set the vertex order); None: mesh_edges(topology).
        limit_surface: True gives the modifier's `use_limit_surface=True` positions (and UVs), False the refined
            control points (`use_limit_surface=False`).
        quality: the modifier's `quality`, used with limit_surface (matches Blender for levels <= quality).
        uv_smooth: the modifier's `uv_smooth`, 'PRESERVE_BOUNDARIES' (default) or 'NONE'.
        boundary_smooth: the modifier's `boundary_smooth`, 'ALL' (default) or 'PRESERVE_CORNERS'.

    Verified against Blender 5.0.1 on closed and open meshes of triangles, quads and a pentagon, UV seams, and on
    ICT-FaceKit (levels 1 and 2, relative position error <= 5e-7). Not verified: non-manifold edges or vertices,
    inconsistently wound neighbours, creases; loose edges are rejected.
    """
    _check(topology, num_vertices, levels)
    if uv_smooth not in UV_SMOOTH_MODES or boundary_smooth not in BOUNDARY_SMOOTH_MODES:
        raise ShapeError(
            f"uv_smooth must be one of {UV_SMOOTH_MODES} and boundary_smooth one of {BOUNDARY_SMOOTH_MODES}, "
            f"got {uv_smooth!r} and {boundary_smooth!r}"
        )
    cv = np.asarray(topology.corner_verts, dtype=np.int64)
    off = np.asarray(topology.poly_offsets, dtype=np.int64)
    edges = np.asarray(mesh_edges(topology) if edges is None else edges, dtype=np.int64)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ShapeError(f"edges must have shape (E, 2), got {edges.shape}")
    V, T = int(num_vertices), len(topology.uvs)
    m0 = _Mesh.build(cv, off, V, edges)
    if levels == 0:
        eye = sp.identity(V, dtype=np.float32, format="csr")
        return Subdivision(eye, sp.identity(T, dtype=np.float32, format="csr"), eye, topology, 0)
    rules = {"pos": _SMOOTH if boundary_smooth == "ALL" else _CORNERS}
    rules["uv"] = _LINEAR_BOUNDARY if uv_smooth == "PRESERVE_BOUNDARIES" else _LINEAR
    fvar, fvar_uv = _fvar_ids(topology)
    ids = {"pos": cv, "uv": fvar}
    meshes = {"pos": m0, "uv": _Mesh.build(fvar, off, len(fvar_uv))}
    mats = {"pos": sp.identity(V, format="csr"), "weight": sp.identity(V, format="csr")}
    mats["uv"] = sp.csr_matrix((np.ones(len(fvar_uv)), (np.arange(len(fvar_uv)), fvar_uv)), shape=(len(fvar_uv), T))
    sizes = np.diff(off)
    quads, ngons = np.flatnonzero(sizes == 4), np.flatnonzero(sizes != 4)
    corner = np.flatnonzero(np.repeat(sizes != 4, sizes))  # the corners of the n-gons, whose ptexes are quads
    prev = _prev_corner(off)[corner]
    # Ptex grids: one per quad from level 0, one per n-gon corner from level 1 (after the first split).
    stacks = [({k: c[off[quads, None, None] + np.array([[0, 1], [3, 2]])] for k, c in ids.items()},
               quads[:, None, None], np.zeros((len(quads), 1, 1), dtype=np.int64))]  # fmt: skip
    for level in range(1, levels + 1):
        for key in ("pos", "uv"):
            mats[key] = _refine_matrix(meshes[key], rules[key]) @ mats[key]
        mats["weight"] = _refine_matrix(meshes["pos"], _LINEAR) @ mats["weight"]
        stacks = [_refine_grids(*stack, meshes) for stack in stacks]
        if level == 1:
            stacks.append(_ngon_grids(meshes, ids, corner, prev, np.repeat(np.arange(len(sizes)), sizes)[corner]))
        if level < levels or limit_surface:
            meshes = {key: m.refined() for key, m in meshes.items()}
    if limit_surface:
        for key in ("pos", "uv"):
            mats[key] = _limit_matrix(meshes[key], rules[key], quality - levels) @ mats[key]
    bq, bn, num_out = _blender_ids(m0, levels, quads, corner, prev)
    (grid_q, _, _), (grid_n, _, _) = stacks
    perm = np.full(num_out, -1, dtype=np.int64)  # Blender id -> refined id
    perm[:V] = np.arange(V)  # vertices no polygon uses keep their place
    perm[bq], perm[bn] = grid_q["pos"], grid_n["pos"]
    if mats["pos"].shape[0] != num_out or (perm < 0).any():
        raise ShapeError("internal error: the refined mesh does not map onto Blender's vertex layout")
    # Polygons, grouped by coarse polygon in order.
    res, r = 2**levels + 1, 2 ** (levels - 1) + 1
    face_count = np.where(sizes == 4, (res - 1) ** 2, sizes * (r - 1) ** 2)
    face_start = np.cumsum(face_count) - face_count
    out_v, out_uv = np.empty((2, 4 * int(face_count.sum())), dtype=np.int64)
    groups = [(quads, _quad_cells(res), bq, grid_q["uv"])]
    ptex_start = np.cumsum(sizes[ngons]) - sizes[ngons]
    for n in np.unique(sizes[ngons]):
        ptex = ptex_start[sizes[ngons] == n, None] + np.arange(n)
        groups.append((ngons[sizes[ngons] == n], _ngon_cells(int(n), r), bn[ptex], grid_n["uv"][ptex]))
    for faces, cells, blender_grid, uv_grid in groups:
        slots = 4 * face_start[faces, None] + np.arange(4 * len(cells))
        out_v[slots], out_uv[slots] = _cell_corners(blender_grid, cells), _cell_corners(uv_grid, cells)
    vertex_matrix, weight_matrix = (mats[k][perm].astype(np.float32) for k in ("pos", "weight"))
    uv_matrix = mats["uv"].astype(np.float32).tocsr()
    for mat in (vertex_matrix, weight_matrix, uv_matrix):
        mat.eliminate_zeros()
    uvs = np.asarray(uv_matrix @ np.asarray(topology.uvs, dtype=np.float64), dtype=np.float32)
    out = FaceTopology(
        out_v.astype(np.int32), np.arange(0, len(out_v) + 1, 4, dtype=np.int32), uvs, out_uv.astype(np.int32)
    )
    log.debug("subdivided %d -> %d vertices, %d polygons (level %d)", V, num_out, out.num_polygons, levels)
    return Subdivision(vertex_matrix, uv_matrix, weight_matrix, out, levels)
