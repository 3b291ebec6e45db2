"""Lighting of a photo fit: second-order spherical harmonics (9 coefficients per channel, DECA's `add_SHlight` basis
and constants) with a smooth albedo, by linear least squares on the visible vertices' sampled colours.

Colours are linear in [0, 1] (the photo's sRGB decoded); normals are unit vectors in camera space (x right, y up,
z towards the camera). A vertex's colour is albedo × (basis(normal) @ sh), per channel. The albedo is normalised to
mean 1 over the visible vertices, so the coefficients carry the light's colour and the skin's mean colour together.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import FitError, ShapeError
from .image_fit import Camera, project

# DECA (decalib/utils/renderer.py): the Lambertian SH factors for Y00, Y1m, Y2m in its order.
SH_CONSTANTS = np.array([
    1 / np.sqrt(4 * np.pi),
    (2 * np.pi / 3) * np.sqrt(3 / (4 * np.pi)),
    (2 * np.pi / 3) * np.sqrt(3 / (4 * np.pi)),
    (2 * np.pi / 3) * np.sqrt(3 / (4 * np.pi)),
    (np.pi / 4) * 3 * np.sqrt(5 / (12 * np.pi)),
    (np.pi / 4) * 3 * np.sqrt(5 / (12 * np.pi)),
    (np.pi / 4) * 3 * np.sqrt(5 / (12 * np.pi)),
    (np.pi / 4) * (3 / 2) * np.sqrt(5 / (12 * np.pi)),
    (np.pi / 4) * (1 / 2) * np.sqrt(5 / (4 * np.pi)),
])  # fmt: skip
MIN_VISIBLE = 200
ALBEDO_SMOOTHING_STEPS = 30  # neighbour averages of the albedo over the mesh: it keeps the low frequencies only
ROUNDS = 3  # SH / albedo alternations
TRIM = 0.1  # each round drops the worst-fitting 10 % of vertices (hair, beard, highlights, occluders)


@dataclasses.dataclass(frozen=True)
class Lighting:
    sh: np.ndarray  # (9, 3) float64 coefficients per RGB channel, DECA order
    albedo: np.ndarray  # (V, 3) float64 per-vertex albedo (mean 1 over `used`), NaN where not visible
    visible: np.ndarray  # (V,) bool vertices that faced the camera and passed the depth test
    used: np.ndarray  # (V,) bool vertices kept after trimming
    rmse: float  # RMS colour residual over `used`, linear [0, 1] units
    rmse_constant_albedo: float  # the same with albedo 1 (before the albedo rounds)


def sh_basis(normals):
    """(N, 3) unit normals -> (N, 9) DECA's SH basis times its constants (numpy, or a differentiable torch tensor
    in the normals' dtype)."""
    from ..facemodel.base import is_torch

    if is_torch(normals):
        import torch

        x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
        b = torch.stack([torch.ones_like(x), x, y, z, x * y, x * z, y * z, x**2 - y**2, 3 * z**2 - 1], dim=1)
        return b * torch.as_tensor(SH_CONSTANTS, dtype=normals.dtype)
    n = np.asarray(normals, dtype=np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    b = np.stack([np.ones_like(x), x, y, z, x * y, x * z, y * z, x**2 - y**2, 3 * z**2 - 1], axis=1)
    return b * SH_CONSTANTS


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of (V, 3) vertices and (F, 3) counter-clockwise triangles."""
    from .mesh import vertex_normals as area_weighted

    return area_weighted(np.asarray(vertices, dtype=np.float64), triangles)


def visible_vertices(verts_cam: np.ndarray, normals_cam: np.ndarray, camera: Camera, candidates: np.ndarray,
                     cell_px: float = 2.0, depth_tol_cm: float = 0.3) -> np.ndarray:  # fmt: skip
    """(V,) bool: candidate vertices inside the picture, facing the camera, and not behind other candidates by more
    than `depth_tol_cm` (plus the depth a slanted surface spans in a cell) in a z-buffer of `cell_px` cells
    (vertex splats, no rasteriser)."""
    v = np.asarray(verts_cam, dtype=np.float64)
    px = project(v, camera)
    to_cam = -v / np.linalg.norm(v, axis=1, keepdims=True)
    ok = np.zeros(len(v), dtype=bool)
    ok[candidates] = True
    facing = (normals_cam * to_cam).sum(1)
    ok &= facing > 0.05
    ok &= (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    ok &= v[:, 2] < 0
    cand = np.asarray(candidates, dtype=np.int64)
    inside = cand[(v[cand, 2] < 0) & (px[cand] >= 0).all(1) & (px[cand, 0] < camera.width)
                  & (px[cand, 1] < camera.height)]  # fmt: skip
    gw = int(np.ceil(camera.width / cell_px)) + 1
    c = np.floor(px[inside, 1] / cell_px).astype(np.int64) * gw + np.floor(px[inside, 0] / cell_px).astype(np.int64)
    depth = -v[inside, 2]
    zbuf = np.full(c.max() + 1 if len(c) else 1, np.inf)
    np.minimum.at(zbuf, c, depth)
    front = np.zeros(len(v), dtype=bool)
    # a cell spans cell_px · depth / f cm; a surface at angle a to the view changes depth by that · tan(a) in it
    cell_cm = cell_px * depth / camera.focal_px
    cos = np.clip(facing[inside], 0.05, 1.0)
    tol = depth_tol_cm + np.minimum(2.0 * cell_cm * np.sqrt(1 - cos**2) / cos, 3.0)
    front[inside] = depth <= zbuf[c] + tol
    return ok & front


def sample_bilinear(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """(H, W, C) float image at (N, 2) continuous pixel coordinates -> (N, C), clamped at the border."""
    h, w = image.shape[:2]
    x = np.clip(px[:, 0] - 0.5, 0, w - 1)
    y = np.clip(px[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def solve_sh(normals: np.ndarray, colours: np.ndarray, albedo: np.ndarray | None = None) -> np.ndarray:
    """(9, 3) least-squares SH coefficients from (N, 3) normals and (N, 3) colours (albedo (N, 3), default 1)."""
    b = sh_basis(normals)
    if colours.shape != (len(b), 3):
        raise ShapeError(f"expected ({len(b)}, 3) colours, got {colours.shape}")
    a = np.ones_like(colours) if albedo is None else albedo
    sh = np.empty((9, 3))
    for ch in range(3):
        m = b * a[:, ch : ch + 1]
        sh[:, ch] = np.linalg.lstsq(m, colours[:, ch], rcond=None)[0]
    return sh


def shade(normals: np.ndarray, sh: np.ndarray) -> np.ndarray:
    """(N, 3) shading (before albedo) of (N, 3) normals under (9, 3) SH coefficients."""
    return sh_basis(normals) @ sh


def neighbour_matrix(triangles: np.ndarray, num_vertices: int):
    """Sparse (V, V) row-normalised adjacency (each row averages a vertex's mesh neighbours and itself)."""
    import scipy.sparse as sp

    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1], np.stack([np.arange(num_vertices)] * 2, 1)])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_vertices, num_vertices)).tocsr()
    a.data[:] = 1.0
    return sp.diags(1.0 / np.maximum(np.asarray(a.sum(1)).ravel(), 1)) @ a


def fit_lighting(verts_cam: np.ndarray, triangles: np.ndarray, rgb: np.ndarray, camera: Camera,
                 candidates: np.ndarray) -> Lighting:  # fmt: skip
    """SH lighting and a smooth albedo for the posed face (cm, camera space) on the (H, W, 3) uint8 photo."""
    normals = vertex_normals(verts_cam, triangles)
    visible = visible_vertices(verts_cam, normals, camera, candidates)
    if visible.sum() < MIN_VISIBLE:
        raise FitError(f"only {visible.sum()} face vertices are visible in the photo (need {MIN_VISIBLE}): "
                       "the fitted pose puts the face outside the picture")  # fmt: skip
    idx = np.flatnonzero(visible)
    colours = srgb_to_linear(sample_bilinear(rgb.astype(np.float64) / 255.0, project(verts_cam[idx], camera)))
    n = normals[idx]
    use = np.ones(len(idx), dtype=bool)
    sh = solve_sh(n[use], colours[use])
    rmse0 = float(np.sqrt(((shade(n, sh) - colours) ** 2).mean()))
    mix = neighbour_matrix(triangles, len(verts_cam))
    albedo_v = np.ones((len(verts_cam), 3))
    for _ in range(ROUNDS):
        res = np.abs(albedo_v[idx] * shade(n, sh) - colours).sum(1)
        use = res <= np.quantile(res, 1 - TRIM)
        raw = np.ones((len(verts_cam), 3))
        weight = np.zeros(len(verts_cam))
        s = shade(n, sh)
        raw[idx[use]] = colours[use] / np.maximum(s[use], 1e-3)
        weight[idx[use]] = 1.0
        num, den = raw * weight[:, None], weight.copy()
        for _ in range(ALBEDO_SMOOTHING_STEPS):  # normalised convolution: unused vertices do not pull
            num, den = mix @ num, mix @ den
        albedo_v = np.where(den[:, None] > 1e-6, num / np.maximum(den[:, None], 1e-6), 1.0)
        albedo_v /= albedo_v[idx[use]].mean(0)
        sh = solve_sh(n[use], colours[use], albedo_v[idx[use]])
    fitted = albedo_v[idx] * shade(n, sh)
    rmse = float(np.sqrt(((fitted[use] - colours[use]) ** 2).mean()))
    used = np.zeros(len(verts_cam), dtype=bool)
    used[idx[use]] = True
    albedo_out = np.full((len(verts_cam), 3), np.nan)
    albedo_out[visible] = albedo_v[visible]
    return Lighting(sh, albedo_out, visible, used, rmse, rmse0)
