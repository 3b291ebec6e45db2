"""The large-scale fit: similarity + identity + expression coefficients of the face model to a scan, by LBFGS in
torch on the model's differentiable vertices.

Energy (lengths in model cm; the scan is first mapped into the model's frame by the landmark similarity):
    w_lm · mean_k c_k |x_k − L_k|²                       landmarks (jaw contour points weigh less)
  + w_icp · (mean r_m→s² + mean r_s→m²)                  trimmed, normal-compatible ICP, both directions
  + λ_id |identity|² + λ_exp |expression|² + λ_box Σ (max(0, −e)² + max(0, e − 1)²)   priors and bounds
  [+ λ_couple |expression − detail code|²]               tying rounds of the alternation to the detail fit
Mesh scans use point-to-plane residuals (model→scan along the scan's normal, scan→model along the model's
area-weighted normal, differentiable); point clouds use point-to-point. Correspondences come from scipy cKDTree
nearest neighbours, refreshed every outer iteration; pairs on a border (the scan's holes, the face area's edge,
eyes and mouth) or facing away from each other are dropped, and the farthest are trimmed.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..facemodel.base import FaceModel
from .align import Similarity
from .mesh import boundary_vertices, subsample

log = logging.getLogger(__name__)

FACE_PART = "face"
JAW = slice(0, 17)


@dataclasses.dataclass(frozen=True)
class ShapeConfig:
    outer_iterations: int = 10  # correspondence updates
    inner_iterations: int = 12  # LBFGS iterations per update
    rigid_iterations: int = 2  # first updates move only the similarity
    model_points: int = 3000  # model vertices used for model→scan pairs
    scan_points: int = 5000  # scan points used for scan→model pairs
    landmark_weight: float = 1.0
    landmark_weight_late: float = 0.05  # once ICP has settled, landmarks only keep it from drifting
    jaw_landmark_weight: float = 0.3  # the 17 contour points are silhouette points, not fixed vertices
    icp_weight: float = 1.0
    identity_prior: float = 2e-4  # per unit coefficient², in cm² of mean squared residual
    expression_prior: float = 2e-4
    box_weight: float = 1.0  # expression coefficients outside [0, 1]
    trim_quantile: float = 0.9  # keep the closest 90 % of the pairs
    normal_cos: float = 0.5  # pairs whose normals differ by more than 60° are dropped
    max_distance_cm: float = 1.5  # pairs farther apart never count
    min_distance_cm: float = 0.15  # the adaptive trim threshold never goes below this
    free_scale: bool = False  # True for scans without a real unit


@dataclasses.dataclass(frozen=True, eq=False)
class FitRegion:
    """The face area of the model (ICT vertices 0-9408) with its triangles, border and landmark rows."""

    vertices: np.ndarray  # (R,) model vertex indices
    triangles: np.ndarray  # (T, 3) local indices
    border: np.ndarray  # (R,) bool
    landmarks: np.ndarray  # (68,) local indices of the landmark vertices

    @classmethod
    def of(cls, model: FaceModel) -> FitRegion:
        return _region(model)


@functools.lru_cache(maxsize=4)
def _region_cached(model_id: int, model: FaceModel) -> FitRegion:
    lo, hi = model.parts.get(FACE_PART, (0, model.num_vertices - 1))
    verts = np.arange(lo, hi + 1)
    tris = model.topology.triangles().astype(np.int64)
    tris = tris[((tris >= lo) & (tris <= hi)).all(axis=1)] - lo
    border = boundary_vertices(tris, len(verts))
    lm = np.asarray(model.landmark_vertices, np.int64) - lo
    return FitRegion(verts, tris, border, lm)


def _region(model: FaceModel) -> FitRegion:
    return _region_cached(id(model), model)


def area_normals(x, triangles):
    """(..., R, 3) unit area-weighted vertex normals of a triangle mesh, torch (differentiable) — a fraction of
    the cost of the composition's angle-weighted normals, which fitting does not need."""
    import torch

    t = torch.as_tensor(triangles, device=x.device)
    a, b, c = x[..., t[:, 0], :], x[..., t[:, 1], :], x[..., t[:, 2], :]
    fn = torch.linalg.cross(b - a, c - a, dim=-1)
    acc = torch.zeros_like(x)
    for k in range(3):
        acc = acc.index_add(-2, t[:, k], fn)
    return acc / acc.norm(dim=-1, keepdim=True).clamp_min(1e-12)


@dataclasses.dataclass(frozen=True)
class ScanTarget:
    """The scan in the model's frame (cm): points, normals (None for a point cloud), border flags, KD-tree."""

    points_cm: np.ndarray  # (N, 3)
    normals: np.ndarray | None  # (N, 3) unit, oriented outwards
    border: np.ndarray  # (N,) bool
    tree: cKDTree
    sample: np.ndarray  # (S,) indices used for scan→model pairs


@dataclasses.dataclass(frozen=True)
class ShapeFit:
    similarity: Similarity  # model cm -> scan units
    identity: np.ndarray  # (I,) float64
    expression: np.ndarray  # (E,) float64, in [0, 1]
    delta: Similarity  # the refinement in the model frame (scan_frame = init ∘ delta)
    stats: dict


def fit_shape(
    model: FaceModel,
    target: ScanTarget,
    landmarks_cm: np.ndarray,
    landmark_ok: np.ndarray,
    init: Similarity,
    config: ShapeConfig = ShapeConfig(),
    identity0=None,
    expression0=None,
    delta0: Similarity | None = None,
    couple_expression=None,
    couple_weight: float = 0.0,
    step: Callable[[float], None] | None = None,
) -> ShapeFit:
    """Fit the model to `target` (already in the frame of `init`, cm). landmarks_cm (68, 3) in that frame,
    landmark_ok (68,) which to use. Warm-starts from identity0, expression0, delta0. Returns the similarity
    model → scan (init ∘ delta) and the coefficients."""
    import torch

    region = _region(model)
    dt = torch.float64
    neutral, id_basis, exp_basis = (torch.as_tensor(a[region.vertices], dtype=dt) for a in
                                    (model.neutral_cm, model.identity_basis_cm, model.expression_basis_cm))  # fmt: skip
    n_id, n_exp = id_basis.shape[0], exp_basis.shape[0]
    id_flat, exp_flat = id_basis.reshape(n_id, -1), exp_basis.reshape(n_exp, -1)
    d0 = delta0 or Similarity(1.0, np.eye(3), np.zeros(3))
    p_id = torch.tensor(np.zeros(n_id) if identity0 is None else identity0, dtype=dt, requires_grad=True)
    p_exp = torch.tensor(np.zeros(n_exp) if expression0 is None else expression0, dtype=dt, requires_grad=True)
    p_rot = torch.tensor(_log_rotation(d0.rotation), dtype=dt, requires_grad=True)
    p_t = torch.tensor(d0.translation, dtype=dt, requires_grad=True)
    p_ls = torch.tensor([np.log(d0.scale)], dtype=dt, requires_grad=config.free_scale)
    lm_target = torch.as_tensor(np.nan_to_num(landmarks_cm), dtype=dt)
    lm_w = np.where(landmark_ok, 1.0, 0.0)
    lm_w[JAW] *= config.jaw_landmark_weight
    lm_w = torch.as_tensor(lm_w / max(lm_w.sum(), 1e-9), dtype=dt)
    couple = None if couple_expression is None else torch.as_tensor(couple_expression, dtype=dt)
    tris = torch.as_tensor(region.triangles)
    rng_points = subsample(np.zeros((len(region.vertices), 1)), config.model_points, seed=1)
    model_sample = rng_points[~region.border[rng_points]]

    def rotation():
        k = torch.zeros(3, 3, dtype=dt)
        k = k.index_put((torch.tensor([2, 0, 1]), torch.tensor([1, 2, 0])), p_rot)
        k = k.index_put((torch.tensor([1, 2, 0]), torch.tensor([2, 0, 1])), -p_rot)
        return torch.linalg.matrix_exp(k)

    def surface():
        v = neutral + (p_id @ id_flat + p_exp @ exp_flat).reshape(-1, 3)
        return torch.exp(p_ls) * v @ rotation().T + p_t

    stats = {"icp_median_mm": [], "landmark_rms_mm": []}
    for outer in range(config.outer_iterations):
        rigid = outer < config.rigid_iterations
        with torch.no_grad():
            x = surface()
            nx = area_normals(x, tris).numpy()
            x = x.numpy()
        pairs = _correspondences(x, nx, region, model_sample, target, config)
        stats["icp_median_mm"].append(pairs.median_cm * 10)
        w_lm = config.landmark_weight if outer < config.outer_iterations // 2 else config.landmark_weight_late
        params = [p_rot, p_t] + ([p_ls] if config.free_scale else []) + ([] if rigid else [p_id, p_exp])
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=config.inner_iterations, line_search_fn="strong_wolfe")
        q_m2s = torch.as_tensor(pairs.m2s_points, dtype=dt)
        n_m2s = None if pairs.m2s_normals is None else torch.as_tensor(pairs.m2s_normals, dtype=dt)
        q_s2m = torch.as_tensor(pairs.s2m_points, dtype=dt)

        def closure():
            opt.zero_grad()
            x = surface()
            e_lm = (lm_w * ((x[region.landmarks] - lm_target) ** 2).sum(-1)).sum()
            d = x[pairs.m2s_model] - q_m2s
            r_m2s = (d * n_m2s).sum(-1) ** 2 if n_m2s is not None else (d * d).sum(-1)
            d = q_s2m - x[pairs.s2m_model]
            if target.normals is not None:
                n = area_normals(x, tris)[pairs.s2m_model]
                r_s2m = (d * n).sum(-1) ** 2
            else:
                r_s2m = (d * d).sum(-1)
            e_icp = _mean(r_m2s) + _mean(r_s2m)
            box = torch.relu(-p_exp) ** 2 + torch.relu(p_exp - 1.0) ** 2
            e = w_lm * e_lm + config.icp_weight * e_icp
            e = e + config.identity_prior * (p_id**2).sum() + config.expression_prior * (p_exp**2).sum()
            e = e + config.box_weight * box.sum()
            if couple is not None and couple_weight > 0:
                e = e + couple_weight * ((p_exp - couple) ** 2).sum()
            e.backward()
            return e

        opt.step(closure)
        with torch.no_grad():
            x = surface()
            stats["landmark_rms_mm"].append(float(10 * ((lm_w * ((x[region.landmarks] - lm_target) ** 2).sum(-1)).sum()).sqrt()))
        if step is not None:
            step((outer + 1) / config.outer_iterations)
    with torch.no_grad():
        p_exp.clamp_(0.0, 1.0)
        rot = rotation().numpy()
    delta = Similarity(float(np.exp(p_ls.item())), rot, p_t.detach().numpy().copy())
    stats["pairs"] = [int(len(pairs.m2s_model)), int(len(pairs.s2m_model))]
    return ShapeFit(init.compose(delta), p_id.detach().numpy().copy(), p_exp.detach().numpy().copy(), delta, stats)


def _mean(r):
    return r.mean() if r.numel() else r.sum()


@dataclasses.dataclass(frozen=True)
class _Pairs:
    m2s_model: np.ndarray  # (P,) local model vertex of each model→scan pair
    m2s_points: np.ndarray  # (P, 3) scan points
    m2s_normals: np.ndarray | None  # (P, 3) scan normals (None: point-to-point)
    s2m_model: np.ndarray  # (Q,) nearest local model vertex of each scan→model pair
    s2m_points: np.ndarray  # (Q, 3)
    median_cm: float


def _correspondences(x, nx, region: FitRegion, model_sample, target: ScanTarget, cfg: ShapeConfig) -> _Pairs:
    # model → scan
    d, j = target.tree.query(x[model_sample], distance_upper_bound=cfg.max_distance_cm)
    ok = np.isfinite(d)
    j = np.where(ok, j, 0)
    ok &= ~target.border[j]
    if target.normals is not None:
        ok &= (nx[model_sample] * target.normals[j]).sum(-1) > cfg.normal_cos
    # scan → model
    q = target.points_cm[target.sample]
    d2, k = cKDTree(x).query(q, distance_upper_bound=cfg.max_distance_cm)
    ok2 = np.isfinite(d2)
    k = np.where(ok2, k, 0)
    ok2 &= ~region.border[k]
    if target.normals is not None:
        ok2 &= (nx[k] * target.normals[target.sample]).sum(-1) > cfg.normal_cos
    both = np.concatenate([d[ok], d2[ok2]])
    median = float(np.median(both)) if len(both) else cfg.max_distance_cm
    tau = float(np.clip(3.0 * median, cfg.min_distance_cm, cfg.max_distance_cm))
    if len(both):
        tau = min(tau, max(float(np.quantile(both, cfg.trim_quantile)), cfg.min_distance_cm))
    ok &= d <= tau
    ok2 &= d2 <= tau
    m = model_sample[ok]
    return _Pairs(m, target.points_cm[j[ok]], None if target.normals is None else target.normals[j[ok]],
                  k[ok2], q[ok2], median)  # fmt: skip


def _log_rotation(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (the inverse of matrix_exp of its skew matrix)."""
    c = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(c)
    if angle < 1e-9:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return w * angle


def region_surface_cm(model: FaceModel, identity, expression) -> np.ndarray:
    """(R, 3) the face area's vertices in model cm for coefficients (numpy)."""
    region = _region(model)
    return np.asarray(model.vertices(identity, expression))[region.vertices]
