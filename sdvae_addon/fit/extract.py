"""Detail extraction: the scan's offset from the fitted surface along its normals, in mm, in the add-on's UV map.

Every texel of the face's unit UV tile is located on the subdivided fitted surface (a sparse barycentric
interpolation of the subdivided vertices, fixed for the topology) at ss × ss sub-texel points, a ray is cast from
each along the vertex-normal direction both ways, and the mean signed distance to the scan is the raw map. Then,
as the corpus: the 8-texel Gaussian high-pass inside the valid texels, times the face mask. A sub-texel ray is
invalid when it misses, hits at a grazing angle, hits a back face or lands farther than `far_mm`; a texel, when
fewer than half its rays are valid or it is a spike against its neighbours.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..corpus.preprocess import highpass
from ..detail.compose import CornerIndex, vertex_normals
from ..detail.subdivide import Subdivision, subdivide
from ..facemodel.base import FaceModel


@dataclasses.dataclass(frozen=True)
class ExtractConfig:
    far_mm: float = 4.0  # a hit farther than this from the fitted surface is another surface
    grazing_deg: float = 75.0  # rays meeting the scan flatter than this are unreliable
    spike_mm: float = 0.6  # a texel this far from its neighbours' median is noise or a stray hit
    candidates: int = 16  # scan triangles (or points) tested per ray
    supersample: int = 2  # rays per texel side: each texel is the mean of ss × ss sub-texel rays (the scan's noise
    # averages over the texel's footprint: `scripts/scan_extraction_budget.py`, true surface, 0.0279 → 0.0255 mm)


@dataclasses.dataclass(frozen=True, eq=False)
class TexelSampler:
    """Where each covered texel centre lies on the subdivided face: 3 subdivided vertices and barycentrics."""

    size: int
    subdivision: Subdivision
    corners: CornerIndex
    texels: np.ndarray  # (P,) flat index row * size + col (row 0 = v 0)
    verts: np.ndarray  # (P, 3) subdivided vertex ids
    bary: np.ndarray  # (P, 3)


@functools.lru_cache(maxsize=4)
def texel_sampler(model: FaceModel, size: int = 256, levels: int = 1) -> TexelSampler:
    """The sampler of the face's unit-tile polygons (skin vertices only) at a map size (about 1 s; cached)."""
    topo = model.topology
    sub = subdivide(topo, model.num_vertices, levels)
    sizes = topo.polygon_sizes.astype(np.int64)
    corner_uv = topo.uvs[topo.corner_uvs]
    poly = np.repeat(np.arange(len(sizes)), sizes)
    skin = np.zeros(model.num_vertices, bool)
    skin[model.skin_vertices] = True
    inside = ((corner_uv >= 0) & (corner_uv <= 1)).all(axis=1) & skin[topo.corner_verts]
    face_poly = np.ones(len(sizes), bool)
    np.logical_and.at(face_poly, poly, inside)
    # Subdivided polygons are grouped by coarse polygon: 4^L quads per quad, n·4^(L-1) per n-gon.
    per = np.where(sizes == 4, 4**levels, sizes * 4 ** max(levels - 1, 0)) if levels else np.ones_like(sizes)
    keep = np.repeat(face_poly, per)
    st = sub.topology
    off = st.poly_offsets
    polys = np.flatnonzero(keep)
    if not (np.diff(off)[polys] == 4).all() and levels:
        raise RuntimeError("internal error: subdivided polygons are not all quads")
    tris = []
    for a, b, c in ((0, 1, 2), (0, 2, 3)) if levels else ((0, 1, 2),):
        tris.append(off[polys][:, None] + np.array([a, b, c]))
    tri_corners = np.concatenate(tris)
    uv = st.uvs[st.corner_uvs[tri_corners]].astype(np.float64) * size - 0.5  # (T, 3, 2) texel-centre coordinates
    texels, tri, bary = _rasterize(uv, size)
    verts = st.corner_verts[tri_corners[tri]].astype(np.int64)
    order = np.argsort(texels, kind="stable")
    texels, verts, bary = texels[order], verts[order], bary[order]
    first = np.r_[True, texels[1:] != texels[:-1]]  # a texel on a shared edge: the first triangle wins
    return TexelSampler(size, sub, CornerIndex.of(st), texels[first], verts[first], bary[first])


def _rasterize(uv: np.ndarray, size: int):
    """Texel centres inside UV triangles: uv (T, 3, 2) in texel coordinates -> (texel, triangle, barycentrics)."""
    lo = np.ceil(uv.min(axis=1) - 1e-9).astype(np.int64)
    hi = np.floor(uv.max(axis=1) + 1e-9).astype(np.int64)
    span = np.maximum(hi - lo + 1, 0)
    out_t, out_k, out_b = [], [], []
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    good = np.abs(den) > 1e-12
    for dx in range(int(span[:, 0].max(initial=0))):
        for dy in range(int(span[:, 1].max(initial=0))):
            sel = np.flatnonzero(good & (span[:, 0] > dx) & (span[:, 1] > dy))
            px, py = lo[sel, 0] + dx, lo[sel, 1] + dy
            w0 = ((b[sel, 1] - c[sel, 1]) * (px - c[sel, 0]) + (c[sel, 0] - b[sel, 0]) * (py - c[sel, 1])) / den[sel]
            w1 = ((c[sel, 1] - a[sel, 1]) * (px - c[sel, 0]) + (a[sel, 0] - c[sel, 0]) * (py - c[sel, 1])) / den[sel]
            w2 = 1 - w0 - w1
            ins = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9) & (px >= 0) & (py >= 0) & (px < size) & (py < size)
            out_t.append(py[ins] * size + px[ins])
            out_k.append(sel[ins])
            out_b.append(np.stack([w0[ins], w1[ins], w2[ins]], axis=1))
    return np.concatenate(out_t), np.concatenate(out_k), np.concatenate(out_b)


def surface_at_texels(sampler: TexelSampler, vertices_cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) points in cm and (P, 3) unit normals of the subdivided surface at the sampler's texels."""
    sv = np.asarray(sampler.subdivision.apply(np.asarray(vertices_cm, np.float32)), np.float64)
    sn = np.asarray(vertex_normals(sv, sampler.corners), np.float64)
    p = (sv[sampler.verts] * sampler.bary[..., None]).sum(axis=1)
    n = (sn[sampler.verts] * sampler.bary[..., None]).sum(axis=1)
    return p, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


@dataclasses.dataclass(frozen=True, eq=False)
class ScanGeometry:
    """The scan for ray casting, in its own unit: triangles (with a centroid tree) or points."""

    vertices: np.ndarray  # (N, 3)
    faces: np.ndarray | None  # (F, 3)
    face_normals: np.ndarray | None  # (F, 3) unit, oriented like the face model's normals
    tree: cKDTree  # over face centroids (mesh) or points (cloud)
    spacing: float  # median nearest-neighbour distance of the points (scan units)

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray | None, flip: bool = False) -> ScanGeometry:
        v = np.asarray(vertices, np.float64)
        tree_v = cKDTree(v[:: max(1, len(v) // 20000)])
        d, _ = tree_v.query(v[:: max(1, len(v) // 2000)], k=2)
        spacing = float(np.median(d[:, 1]))
        if faces is None:
            return cls(v, None, None, cKDTree(v), spacing)
        a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
        fn = np.cross(b - a, c - a)
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        return cls(v, faces, -fn if flip else fn, cKDTree((a + b + c) / 3), spacing)


@dataclasses.dataclass(frozen=True)
class RayHits:
    t: np.ndarray  # (P,) signed distance along the direction, scan units (NaN: miss)
    cos: np.ndarray  # (P,) cosine between the direction and the hit surface's normal (NaN: unknown)


def cast_rays(geom: ScanGeometry, origins: np.ndarray, dirs: np.ndarray, max_t: float, k: int = 16) -> RayHits:
    """Nearest hit along ±dirs within max_t (scan units): Möller–Trumbore against the k triangles nearest to each
    origin (a mesh), or the mean offset of the points within a thin cylinder around the ray (a point cloud)."""
    k = min(k, geom.tree.n)
    _, cand = geom.tree.query(origins, k=k)
    cand = cand.reshape(len(origins), k)
    if geom.faces is None:
        q = geom.vertices[cand] - origins[:, None]  # (P, k, 3)
        along = (q * dirs[:, None]).sum(-1)
        perp = np.linalg.norm(q - along[..., None] * dirs[:, None], axis=-1)
        radius = 1.5 * geom.spacing
        w = np.exp(-((perp / radius) ** 2)) * (perp < radius) * (np.abs(along) <= max_t)
        ws = w.sum(1)
        t = np.where(ws > 0, (w * along).sum(1) / np.maximum(ws, 1e-300), np.nan)
        return RayHits(t, np.full(len(t), np.nan))
    f = geom.faces[cand]  # (P, k, 3)
    v0, v1, v2 = geom.vertices[f[..., 0]], geom.vertices[f[..., 1]], geom.vertices[f[..., 2]]
    e1, e2 = v1 - v0, v2 - v0
    d = dirs[:, None, :]
    h = np.cross(d, e2)
    a = (e1 * h).sum(-1)
    inv = np.where(np.abs(a) > 1e-300, 1.0 / np.where(a == 0, 1.0, a), 0.0)
    s = origins[:, None, :] - v0
    u = inv * (s * h).sum(-1)
    qv = np.cross(s, e1)
    v = inv * (d * qv).sum(-1)
    t = inv * (e2 * qv).sum(-1)
    ok = (np.abs(a) > 1e-300) & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (np.abs(t) <= max_t)
    score = np.where(ok, np.abs(t), np.inf)
    best = np.argmin(score, axis=1)
    rows = np.arange(len(origins))
    hit = np.isfinite(score[rows, best])
    tri = cand[rows, best]
    cos = (geom.face_normals[tri] * dirs).sum(-1)
    return RayHits(np.where(hit, t[rows, best], np.nan), np.where(hit, cos, np.nan))


@dataclasses.dataclass(frozen=True, eq=False)
class Extraction:
    map_mm: np.ndarray  # (H, W) float32: high-passed offsets × face mask, 0 where invalid
    mask: np.ndarray  # (H, W) bool: valid texels inside the face mask
    raw_mm: np.ndarray  # (H, W) float32 offsets before the high-pass (NaN where invalid)
    coverage: float  # valid share of the face's texels
    rejected: dict  # texel counts per reason: miss, far, grazing, back_face, spike


def extract_detail(
    sampler: TexelSampler,
    vertices_cm: np.ndarray,
    to_scan,
    mm_per_unit: float,
    geom: ScanGeometry,
    face_mask: np.ndarray,
    config: ExtractConfig = ExtractConfig(),
    surface: tuple[np.ndarray, np.ndarray] | None = None,
) -> Extraction:
    """The detail map of the scan over the fitted face (coarse model vertices in cm, model frame).

    to_scan: the fitted `Similarity` (model cm -> scan units); mm_per_unit: the scan's unit; face_mask (H, W).
    `sampler` is for H × ss texels (`texel_sampler(model, H * config.supersample, levels)`): each texel averages
    its ss × ss sub-texel rays. `surface`: `surface_at_texels(sampler, vertices_cm)` when the caller has it."""
    size = face_mask.shape[0]
    ss = sampler.size // size
    if ss * size != sampler.size:
        raise ValueError(f"internal error: a {sampler.size}-texel sampler cannot supersample a {size}-texel map")
    p_cm, n = surface if surface is not None else surface_at_texels(sampler, vertices_cm)
    origins = to_scan.apply(p_cm)
    dirs = n @ to_scan.rotation.T
    hits = cast_rays(geom, origins, dirs, 2 * config.far_mm / mm_per_unit, config.candidates)
    t_mm = hits.t * mm_per_unit
    far = np.abs(np.nan_to_num(t_mm, nan=0.0)) > config.far_mm
    miss = ~np.isfinite(t_mm)
    cos = np.nan_to_num(hits.cos, nan=1.0)
    back = ~miss & (cos < 0)
    grazing = ~miss & ~back & (cos < math.cos(math.radians(config.grazing_deg)))
    fine = np.full(sampler.size**2, np.nan)
    good = ~(miss | back | grazing | far)
    fine[sampler.texels[good]] = t_mm[good]
    # A texel is the mean of its valid sub-texel rays; it needs half of them.
    fine = fine.reshape(size, ss, size, ss)
    count = np.isfinite(fine).sum(axis=(1, 3))
    with np.errstate(invalid="ignore"):
        raw = np.nansum(fine, axis=(1, 3)) / np.maximum(count, 1)
    raw[count < max(1, (ss * ss + 1) // 2)] = np.nan
    valid = np.isfinite(raw)
    w = valid.astype(np.float64)
    local = ndimage.gaussian_filter(np.where(valid, raw, 0.0), 1.5) / np.maximum(ndimage.gaussian_filter(w, 1.5), 1e-9)
    spike = valid & (np.abs(np.nan_to_num(raw) - local) > config.spike_mm)
    valid &= ~spike
    inside = face_mask > 0
    mask = valid & inside
    filled = np.where(mask, raw, 0.0).astype(np.float32)
    hp = highpass(filled, mask.astype(np.float32)) * face_mask
    face_texels = max(int((face_mask > 0.5).sum()), 1)
    per = ss * ss  # the reasons are counted in texels (sub-texel rays / ss²)
    rejected = {"miss": int(miss.sum()) // per, "far": int((far & ~miss).sum()) // per,
                "grazing": int(grazing.sum()) // per, "back_face": int(back.sum()) // per,
                "spike": int(spike.sum())}  # fmt: skip
    return Extraction(
        np.where(mask, hp, 0.0).astype(np.float32),
        mask,
        np.where(valid, raw, np.nan).astype(np.float32),
        float((mask & (face_mask > 0.5)).sum() / face_texels),
        rejected,
    )
