"""The large-scale fit: similarity + identity + expression coefficients of the face model to a scan, by LBFGS in
torch on the model's differentiable vertices.

Energy (lengths in model cm; the scan is first mapped into the model's frame by the landmark similarity):
    w_lm · mean_k c_k |x_k − L_k|²                       landmarks (jaw contour points weigh less)
  + w_icp · (mean r_m→s² + mean r_s→m²)                  trimmed, normal-compatible ICP, both directions
  + λ_id |identity|² + λ_exp |expression|² + λ_box Σ (max(0, −e)² + max(0, e − 1)²)   priors and bounds
  [+ λ_couple |expression − detail code|²]               tying rounds of the alternation to the detail fit
Residuals are point-to-plane (model→scan along the scan's normal, scan→model along the model's area-weighted
normal, differentiable). A point cloud's normals are estimated from its points' neighbours: plain point-to-point
ICP (`ScanTarget.normals` None, still supported) converged to 1.4-2 mm of surface error on synthetic clouds where
point-to-plane reaches the mesh's 0.15 mm. Correspondences come from scipy cKDTree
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
    outer_iterations: int = 12  # correspondence updates, each a Gauss-Newton step
    inner_iterations: int = 6  # LBFGS iterations per update in the last `polish_iterations` updates
    polish_iterations: int = 2
    rigid_iterations: int = 0  # first updates move only the similarity
    model_points: int = 3000  # model vertices used for model→scan pairs
    scan_points: int = 5000  # scan points used for scan→model pairs
    landmark_weight: float = 1.0
    landmark_weight_late: float = 0.05  # once ICP has settled, landmarks only keep it from drifting
    jaw_landmark_weight: float = 0.3  # the 17 contour points are silhouette points, not fixed vertices
    icp_weight: float = 1.0
    identity_prior: float = 1e-5  # per unit coefficient², in cm² of mean squared residual
    expression_prior: float = 1e-5
    box_weight: float = 1.0  # expression coefficients outside [0, 1]
    trim_quantile: float = 0.9  # keep the closest 90 % of the pairs
    normal_cos: float = 0.5  # pairs whose normals differ by more than 60° are dropped
    max_distance_cm: float = 1.5  # pairs farther apart never count
    min_distance_cm: float = 0.15  # the adaptive trim threshold never goes below this
    prior_anneal: float = 1e2  # coarse to fine: the priors start this much stronger and relax to their value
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


@functools.lru_cache(maxsize=2)
def limit_basis(model: FaceModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The face area's vertices on the subdivision limit surface (what Blender shows and scans see), as a linear
    model: neutral (R, 3), identity (I, R, 3), expression (E, R, 3), cm. Catmull-Clark keeps the coarse vertices
    first, so rows 0..V-1 of any level's matrix are their limit positions."""
    from ..detail.subdivide import subdivide

    region = _region(model)
    v = model.num_vertices
    rows = subdivide(model.topology, v, 1).vertex_matrix[:v][region.vertices].astype(np.float64)

    def lift(basis):  # (K, V, 3) -> (K, R, 3)
        k = basis.shape[0]
        flat = np.ascontiguousarray(np.moveaxis(basis, 0, 1).reshape(v, k * 3), dtype=np.float64)
        return np.moveaxis((rows @ flat).reshape(len(region.vertices), k, 3), 1, 0)

    neutral = rows @ np.asarray(model.neutral_cm, np.float64)
    return neutral, lift(model.identity_basis_cm), lift(model.expression_basis_cm)


_STACKED: dict = {}


def _stacked(basis) -> np.ndarray:
    key = id(basis[1])
    if key not in _STACKED:
        _STACKED.clear()
        _STACKED[key] = np.concatenate([basis[1], basis[2]])
    return _STACKED[key]


def limit_vertices(model: FaceModel, identity, expression) -> np.ndarray:
    """(R, 3) cm: the face area's limit-surface vertices for coefficients."""
    neutral, ib, eb = limit_basis(model)
    return (
        neutral
        + np.tensordot(np.asarray(identity, np.float64), ib, 1)
        + np.tensordot(np.asarray(expression, np.float64), eb, 1)
    )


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
    basis_np = limit_basis(model)
    neutral, id_basis, exp_basis = (torch.as_tensor(a, dtype=dt) for a in basis_np)
    n_id, n_exp = id_basis.shape[0], exp_basis.shape[0]
    # Preconditioning: every variable moves the surface by about 1 cm (rms) per unit, so LBFGS sees a round bowl.
    id_scale = id_basis.square().sum(-1).mean(-1).sqrt().clamp_min(1e-6)  # (I,) cm rms per coefficient
    exp_scale = exp_basis.square().sum(-1).mean(-1).sqrt().clamp_min(1e-6)  # (E,)
    id_flat = (id_basis / id_scale[:, None, None]).reshape(n_id, -1)
    exp_flat = (exp_basis / exp_scale[:, None, None]).reshape(n_exp, -1)
    radius = float(np.sqrt(((neutral - neutral.mean(0)) ** 2).sum(1).mean()))  # cm
    d0 = delta0 or Similarity(1.0, np.eye(3), np.zeros(3))
    id0 = np.zeros(n_id) if identity0 is None else np.asarray(identity0, np.float64)
    exp0 = np.zeros(n_exp) if expression0 is None else np.asarray(expression0, np.float64)
    p_id = (torch.tensor(id0, dtype=dt) * id_scale).requires_grad_(True)
    p_exp = (torch.tensor(exp0, dtype=dt) * exp_scale).requires_grad_(True)
    p_rot = torch.tensor(_log_rotation(d0.rotation) * radius, dtype=dt, requires_grad=True)
    p_t = torch.tensor(d0.translation, dtype=dt, requires_grad=True)
    p_ls = torch.tensor([np.log(d0.scale) * radius], dtype=dt, requires_grad=config.free_scale)
    lm_target = torch.as_tensor(np.nan_to_num(landmarks_cm), dtype=dt)
    lm_w = np.where(landmark_ok, 1.0, 0.0)
    lm_w[JAW] *= config.jaw_landmark_weight
    lm_w = torch.as_tensor(lm_w / max(lm_w.sum(), 1e-9), dtype=dt)
    couple = None if couple_expression is None else torch.as_tensor(couple_expression, dtype=dt)
    tris = torch.as_tensor(region.triangles)
    rng_points = subsample(np.zeros((len(region.vertices), 1)), config.model_points, seed=1)
    model_sample = rng_points[~region.border[rng_points]]

    def rotation():
        w = p_rot / radius
        k = torch.zeros(3, 3, dtype=dt)
        k = k.index_put((torch.tensor([2, 0, 1]), torch.tensor([1, 2, 0])), w)
        k = k.index_put((torch.tensor([1, 2, 0]), torch.tensor([2, 0, 1])), -w)
        return torch.linalg.matrix_exp(k)

    def surface():
        v = neutral + (p_id @ id_flat + p_exp @ exp_flat).reshape(-1, 3)
        return torch.exp(p_ls / radius) * v @ rotation().T + p_t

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
        free = max(config.outer_iterations - config.rigid_iterations - 1, 1)
        anneal = config.prior_anneal ** max(0.0, 1.0 - (outer - config.rigid_iterations) / free)
        # Gauss-Newton on pose and coefficients for these correspondences (the energy is quadratic in the
        # coefficients and nearly so in a small pose change), then LBFGS polishes with the exact normals.
        with torch.no_grad():
            pose = (float(torch.exp(p_ls / radius)), rotation().numpy(), p_t.numpy().copy())
            lw = np.asarray(lm_w) * w_lm
            coeffs = np.r_[(p_id / id_scale).numpy(), (p_exp / exp_scale).numpy()]
            scale, rot, trans, c = _gauss_newton(basis_np, pose, coeffs, pairs, nx, lm_target.numpy(), lw, region,
                                                 config, anneal, None if couple is None else couple.numpy(),
                                                 couple_weight, free_scale=config.free_scale, rigid=rigid)  # fmt: skip
            p_rot.copy_(torch.as_tensor(_log_rotation(rot) * radius))
            p_t.copy_(torch.as_tensor(trans))
            p_ls.copy_(torch.as_tensor([np.log(scale) * radius]))
            p_id.copy_(torch.as_tensor(c[:n_id]) * id_scale)
            p_exp.copy_(torch.as_tensor(c[n_id:]) * exp_scale)
        params = [p_rot, p_t] + ([p_ls] if config.free_scale else []) + ([] if rigid else [p_id, p_exp])
        polish = outer >= config.outer_iterations - config.polish_iterations and config.inner_iterations > 0
        if polish:
            opt = torch.optim.LBFGS(params, lr=1.0, max_iter=config.inner_iterations, line_search_fn="strong_wolfe")
        q_m2s = torch.as_tensor(pairs.m2s_points, dtype=dt)
        n_m2s = None if pairs.m2s_normals is None else torch.as_tensor(pairs.m2s_normals, dtype=dt)
        q_s2m = torch.as_tensor(pairs.s2m_points, dtype=dt)

        def closure(opt=opt if polish else None, pairs=pairs, q_m2s=q_m2s, n_m2s=n_m2s, q_s2m=q_s2m, w_lm=w_lm,
                    anneal=anneal):  # fmt: skip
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
            ident, expr = p_id / id_scale, p_exp / exp_scale
            box = torch.relu(-expr) ** 2 + torch.relu(expr - 1.0) ** 2
            e = w_lm * e_lm + config.icp_weight * e_icp
            e = e + anneal * (config.identity_prior * (ident**2).sum() + config.expression_prior * (expr**2).sum())
            e = e + config.box_weight * box.sum()
            if couple is not None and couple_weight > 0:
                e = e + couple_weight * ((expr - couple) ** 2).sum()
            e.backward()
            return e

        if polish:
            opt.step(closure)
        with torch.no_grad():
            x = surface()
            stats["landmark_rms_mm"].append(
                float(10 * ((lm_w * ((x[region.landmarks] - lm_target) ** 2).sum(-1)).sum()).sqrt())
            )
        if step is not None:
            step((outer + 1) / config.outer_iterations)
    with torch.no_grad():
        rot = rotation().numpy()
        ident = (p_id / id_scale).numpy().copy()
        expr = (p_exp / exp_scale).clamp(0.0, 1.0).numpy().copy()
    delta = Similarity(float(np.exp(p_ls.item() / radius)), rot, p_t.detach().numpy().copy())
    stats["pairs"] = [int(len(pairs.m2s_model)), int(len(pairs.s2m_model))]
    return ShapeFit(init.compose(delta), ident, expr, delta, stats)


def _gauss_newton(
    basis,
    pose,
    coeffs,
    pairs,
    nx,
    lm_target,
    lm_w,
    region,
    cfg,
    anneal,
    couple,
    couple_weight,
    free_scale: bool,
    rigid: bool,
):
    """One Gauss-Newton step of the fit's energy in the pose (rotation, translation, log-scale) and the
    coefficients (I + E) for fixed correspondences and normals; the expression is then clamped to [0, 1] and the
    rest solved again. Returns the new (scale, rotation, translation, coefficients)."""
    from scipy.linalg import expm

    neutral, ib, eb = basis
    full = _stacked(basis)  # (K, R, 3)
    n_id, k = len(ib), len(full)
    s, rot, t = pose
    v = neutral + (coeffs @ full.reshape(k, -1)).reshape(-1, 3)  # (R, 3) current vertices, model units
    rows, rhs = [], []

    def add(idx, normals, targets, weight):
        if len(idx) == 0:
            return
        p = s * v[idx] @ rot.T  # (P, 3) before translation
        r0 = targets - (p + t)
        b = s * np.einsum("kpd,ed->kpe", full[:, idx], rot)  # (K, P, 3): d x / d c
        w = np.sqrt(np.broadcast_to(np.asarray(weight, np.float64), (len(idx),)))[:, None]
        if normals is None:  # point to point: three rows per pair
            rot_cols = np.cross(np.eye(3)[None, :, :], p[:, None, :])  # (P, 3 axes, 3): d x / d omega_a = e_a × p
            jac = np.concatenate([rot_cols.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (len(p), 3, 3)),
                                  p[:, :, None], b.transpose(1, 2, 0)], axis=2)  # fmt: skip
            rows.append((w[:, :, None] * jac).reshape(-1, 7 + k))
            rhs.append((w * r0).reshape(-1))
        else:
            jac = np.concatenate([np.cross(p, normals), normals, (p * normals).sum(-1, keepdims=True),
                                  np.einsum("kpd,pd->pk", b, normals)], axis=1)  # fmt: skip
            rows.append(w * jac)
            rhs.append(w[:, 0] * (r0 * normals).sum(-1))

    add(pairs.m2s_model, pairs.m2s_normals, pairs.m2s_points, cfg.icp_weight / max(len(pairs.m2s_model), 1))
    s2m_n = nx[pairs.s2m_model] if pairs.m2s_normals is not None else None
    add(pairs.s2m_model, s2m_n, pairs.s2m_points, cfg.icp_weight / max(len(pairs.s2m_model), 1))
    lm_idx = np.flatnonzero(lm_w > 0)
    add(region.landmarks[lm_idx], None, lm_target[lm_idx], lm_w[lm_idx])
    a, b = np.concatenate(rows), np.concatenate(rhs)
    reg = np.r_[
        np.full(7, 1e-9), anneal * np.r_[np.full(n_id, cfg.identity_prior), np.full(len(eb), cfg.expression_prior)]
    ]
    # The priors act on the new coefficients c + dc: their gradient at c enters the right-hand side.
    prior_rhs = -reg * np.r_[np.zeros(7), coeffs]
    if couple is not None and couple_weight > 0:
        reg[7 + n_id :] += couple_weight
        prior_rhs[7 + n_id :] -= couple_weight * (coeffs[n_id:] - couple)
    fixed = np.zeros(7 + k, bool)
    if not free_scale:
        fixed[6] = True
    if rigid:
        fixed[7:] = True
    ata, atb = a.T @ a + np.diag(reg), a.T @ b + prior_rhs
    delta = np.zeros(7 + k)
    for _ in range(4):  # expression bounds: coefficients that leave [0, 1] are held at the bound
        free = ~fixed
        delta[free] = np.linalg.solve(ata[np.ix_(free, free)], atb[free] - ata[np.ix_(free, fixed)] @ delta[fixed])
        e = coeffs[n_id:] + delta[7 + n_id :]
        out = np.r_[np.zeros(7 + n_id, bool), (e < -1e-9) | (e > 1 + 1e-9)] & ~fixed
        if not out.any():
            break
        delta[7 + n_id :] = np.clip(e, 0.0, 1.0) - coeffs[n_id:]
        fixed |= out
    omega, dt, dls = delta[:3], delta[3:6], delta[6]
    c = coeffs + delta[7:]
    c[n_id:] = np.clip(c[n_id:], 0.0, 1.0)
    return s * float(np.exp(dls)), expm(_skew(omega)) @ rot, t + dt, c


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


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
