"""Facial anatomy in the detail map's UV space, derived from the face model (never hand-typed pixel positions).

Landmarks are the model's 68 Multi-PIE landmark vertices projected through their UVs; masks are the model's face
polygons rasterised into the unit tile; the skin's scale (mm of skin per texel) comes from the neutral mesh.
Map convention: (H, W) arrays, row 0 = v 0, texel centres at ((i + 0.5)/W, (j + 0.5)/H).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage

from ..facemodel.base import FaceModel

# Multi-PIE 68-point indices (the subject's right is image left; in ICT's UV the subject's right is low u).
JAW = slice(0, 17)
BROW_R, BROW_L = slice(17, 22), slice(22, 27)
NOSE_BRIDGE, NOSE_BASE = slice(27, 31), slice(31, 36)
EYE_R, EYE_L = slice(36, 42), slice(42, 48)
LIPS_OUTER, LIPS_INNER = slice(48, 60), slice(60, 68)
NARROW_FACE_LAST_VERTEX = 6705  # ICT: vertices 0-6705 are the narrow face area (brows to chin, cheek to cheek)


@dataclasses.dataclass(frozen=True, eq=False)
class UVAnatomy:
    size: int
    landmarks_uv: np.ndarray  # (68, 2) UV of the Multi-PIE landmarks
    face_mask: np.ndarray  # (H, W) float32 in [0, 1]: the face's polygons in the unit tile, soft edge
    core_mask: np.ndarray  # (H, W) float32: the narrow face area (brows to chin, cheek to cheek), for statistics
    skin_mask: np.ndarray  # (H, W) bool: texels covered by the face's polygons (the map may be non-zero here)
    mm_per_texel: np.ndarray  # (H, W) float32: skin length per texel on the neutral face (smoothed, filled)
    hairline_v: float  # v of the forehead's top (the face area's highest point near the midline)

    def uv_grid(self) -> tuple[np.ndarray, np.ndarray]:
        c = (np.arange(self.size, dtype=np.float32) + 0.5) / self.size
        u, v = np.meshgrid(c, c)
        return u, v

    def lm(self, i) -> np.ndarray:
        """UV of landmark i, or the mean UV of a slice / list of landmarks."""
        pts = self.landmarks_uv[i]
        return pts if pts.ndim == 1 else pts.mean(0)


def landmark_uvs(model: FaceModel) -> np.ndarray:
    """(68, 2) float64 UV of the model's Multi-PIE landmark vertices."""
    return model.topology.vertex_uvs(model.num_vertices)[model.landmark_vertices].astype(np.float64)


def polyline_distance(points: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point of xy (..., 2) to the polyline `points` (K, 2), and where along it the nearest point
    lies (0 at the first vertex, 1 at the last, by length)."""
    xy = np.asarray(xy, np.float64)
    best = np.full(xy.shape[:-1], np.inf)
    along = np.zeros(xy.shape[:-1])
    seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
    start = np.concatenate([[0.0], np.cumsum(seg_len)]) / seg_len.sum()
    for k in range(len(points) - 1):
        a, ab = points[k], points[k + 1] - points[k]
        t = np.clip(((xy - a) @ ab) / (ab @ ab), 0, 1)
        d = np.linalg.norm(xy - a - t[..., None] * ab, axis=-1)
        closer = d < best
        best[closer] = d[closer]
        along[closer] = (start[k] + t * (start[k + 1] - start[k]))[closer]
    return best, along


def rasterize_polygons(uvs_per_poly: list[np.ndarray], size: int, supersample: int = 4) -> np.ndarray:
    """(H, W) coverage in [0, 1] of UV polygons (row 0 = v 0), by supersampled filling."""
    s = size * supersample
    img = Image.new("L", (s, s), 0)
    draw = ImageDraw.Draw(img)
    for poly in uvs_per_poly:
        # texel centres sit at integer coordinates in PIL's convention; PIL's row 0 is our row 0 (v = 0)
        draw.polygon((np.asarray(poly) * s - 0.5).ravel().tolist(), fill=255)
    a = np.asarray(img, dtype=np.float32) / 255.0
    return a.reshape(size, supersample, size, supersample).mean((1, 3))


def uv_anatomy(model: FaceModel, size: int = 256) -> UVAnatomy:
    """The UV anatomy of a face model at a map size (about 0.3 s; cache the result)."""
    topo = model.topology
    uv_vert = topo.vertex_uvs(model.num_vertices)
    landmarks_uv = uv_vert[model.landmark_vertices].astype(np.float32)
    polys = topo.polygons()
    corner_uv = topo.uvs[topo.corner_uvs]
    poly_uv = np.split(corner_uv, topo.poly_offsets[1:-1])
    skin_set = np.zeros(model.num_vertices, bool)
    skin_set[model.skin_vertices] = True
    # polygons whose every corner lies in the unit tile and on a skin vertex (per corner, then per polygon)
    corner_ok = ((corner_uv >= 0) & (corner_uv <= 1)).all(1)
    in_tile = np.logical_and.reduceat(corner_ok, topo.poly_offsets[:-1])
    on_skin = np.logical_and.reduceat(skin_set[topo.corner_verts], topo.poly_offsets[:-1])
    face_polys = np.flatnonzero(in_tile & on_skin).tolist()
    coverage = rasterize_polygons([poly_uv[p] for p in face_polys], size)
    skin_mask = coverage > 0.5
    # A soft edge (about 3 texels) so generated detail fades out instead of stopping at a polygon border.
    inside = ndimage.binary_erosion(skin_mask, iterations=1)
    dist = ndimage.distance_transform_edt(inside)
    face_mask = np.clip(dist / 3.0, 0.0, 1.0).astype(np.float32)
    narrow = [p for p in face_polys if polys[p].max() <= NARROW_FACE_LAST_VERTEX]
    narrow_in = ndimage.binary_erosion(rasterize_polygons([poly_uv[p] for p in narrow], size) > 0.5, iterations=1)
    core_mask = np.clip(ndimage.distance_transform_edt(narrow_in) / 3.0, 0.0, 1.0).astype(np.float32)

    # Skin scale: mesh edge length (cm) over UV edge length (texels), splatted per polygon centre and smoothed.
    scale = np.zeros((size, size), np.float64)
    weight = np.zeros((size, size), np.float64)
    v_cm = model.neutral_cm
    fp = np.asarray(face_polys, np.int64)
    sizes = np.diff(topo.poly_offsets)[fp]
    ratio = np.zeros(len(fp))  # per face polygon, in its order (float64, as the scalar arithmetic gave)
    centre = np.zeros((len(fp), 2), corner_uv.dtype)
    keep = np.zeros(len(fp), bool)
    for n in np.unique(sizes):  # polygons of n corners at a time: (P, n) corners
        rows = np.flatnonzero(sizes == n)
        corners = topo.poly_offsets[fp[rows]][:, None] + np.arange(n)
        v = v_cm[topo.corner_verts[corners]]
        e3d = np.linalg.norm(np.roll(v, -1, axis=1) - v, axis=2).sum(1).astype(np.float64) * 10.0  # mm
        puv = corner_uv[corners]
        e2d = np.linalg.norm(np.roll(puv, -1, axis=1) - puv, axis=2).sum(1).astype(np.float64) * size  # texels
        keep[rows] = e2d > 1e-9
        ratio[rows] = e3d / np.where(keep[rows], e2d, 1.0)
        centre[rows] = puv.mean(1)
    ij = np.minimum((centre[keep].astype(np.float64) * size).astype(np.int64), size - 1)
    np.add.at(scale, (ij[:, 1], ij[:, 0]), ratio[keep])  # in polygon order, as one at a time
    np.add.at(weight, (ij[:, 1], ij[:, 0]), 1)
    num = ndimage.gaussian_filter(scale, 3)
    den = ndimage.gaussian_filter(weight, 3)
    mm_per_texel = np.where(den > 1e-6, num / np.maximum(den, 1e-12), np.nan)
    fill = np.nanmedian(mm_per_texel)
    mm_per_texel = np.nan_to_num(mm_per_texel, nan=fill).astype(np.float32)

    # The forehead's top (the hairline): the highest-v UV of face vertices within the brows' u range.
    face_idx = np.unique(np.concatenate([polys[p] for p in face_polys]))
    fu, fv = uv_vert[face_idx, 0], uv_vert[face_idx, 1]
    brow_u = landmarks_uv[17:27, 0]
    near_mid = (fu > brow_u.min()) & (fu < brow_u.max()) & np.isfinite(fv)
    hairline_v = float(np.nanmax(fv[near_mid]))
    return UVAnatomy(size, landmarks_uv, face_mask, core_mask, skin_mask, mm_per_texel, hairline_v)
