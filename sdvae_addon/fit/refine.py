"""Dense refinement of the large-scale fit from the extraction's own rays.

The landmark + ICP fit (`shape.py`) matches a few thousand sampled points under priors strong enough to keep a
partial scan sane; what it leaves is smooth misfit of 0.05–0.5 mm, and the 8-texel high-pass lets a part of it
through into the extracted detail (on `eval-fit scan`'s scans about 0.02 mm of the 0.03 mm extraction error).
Every texel's ray, though, already measures the scan's offset along the fitted surface's normal: a point-to-plane
residual at 60,000 places. The face model is linear in its coefficients and the texel points are a fixed sparse
interpolation of its vertices, so one Gauss-Newton step on those residuals is a linear least-squares problem in the
identity and expression coefficients and a small rigid (and, for scans without a unit, scale) update:

    r_t ≈ n_t · (Σ_k Δc_k ∂p_t/∂c_k + ω × p_t + τ + σ p_t)

robustly weighted (Huber; beyond 4 robust standard deviations a residual is another surface and does not count), with
the expression kept in [0, 1] (active set) and a weak ridge towards the ICP fit's coefficients, so what the rays
cannot see (a half scan's other side) stays about where that fit put it (a ridge of 1e-7 towards zero let the
half scan's surface error grow 0.47 → 0.83 mm; towards the ICP fit 0.64, and 0.44 at 1e-6). The detail itself is
high-pass and nearly orthogonal to the model's smooth modes, so it does not bias the step. Only texels measured in
the first extraction take part (rays that start to hit the scan's cut edges as the unobserved side moves would
otherwise pull it further).

The rays measure one direction only (the model's normals onto the scan). The other direction decides whether the
result is kept: the scan's points' distances to the refined surface (median and 90th percentile) must not grow by
more than 2 %, else the ICP fit stands. On synthetic scans both directions improve; on the real LeePerrySmith head,
whose shape the face model cannot reach, the rays' median offset fell 0.59 → 0.48 mm while the scan's points moved
farther (90th percentile 1.52 → 2.29 mm), so there the ICP fit is kept.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .align import Similarity
from .extract import ExtractConfig, Extraction, ScanGeometry, TexelSampler, extract_detail, surface_at_texels


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    iterations: int = 2  # Gauss-Newton steps, each followed by a new extraction (two converge on eval-fit scan)
    prior: float = 1e-6  # ridge per coefficient² towards the ICP fit's, in cm² per unit of total weight (1e-7: the
    # half scan's extraction 0.0302 against 0.0311 mm, but its unseen side 0.64 mm off against 0.44)
    huber: float = 2.0  # residuals beyond this many robust standard deviations are down-weighted
    reject: float = 4.0  # and beyond this many they do not count
    reweights: int = 2  # weighted solves per step
    max_texels: int = 40_000  # texels used per step (a random subset beyond that)
    scan_points: int = 20_000  # scan points whose distances to the surface decide whether the refinement is kept
    tangential_mm: float = 2.0  # a point counts when it lies within this distance of its nearest texel's normal
    accept: float = 1.02  # kept when their median and 90th percentile grow by at most this factor


@dataclasses.dataclass(frozen=True, eq=False)
class Refinement:
    identity: np.ndarray  # (I,) float64
    expression: np.ndarray  # (E,) float64 in [0, 1]
    similarity: Similarity  # model cm -> scan units
    extraction: Extraction  # of the refined surface
    stats: dict  # per step (mm): offsets' rms and median before it, weighted residual after; the scan's points'
    # distances before and after ("scan_to_surface_mm") and whether the refinement was kept ("accepted")


@functools.lru_cache(maxsize=2)
def _texel_matrix(sampler: TexelSampler) -> tuple[sp.csr_matrix, np.ndarray]:
    """(P, U) sparse: the sampler's points from the U coarse vertices that reach them, and those vertices' ids."""
    s = sampler.subdivision.vertex_matrix.tocsr().astype(np.float64)
    p = len(sampler.texels)
    rows = np.repeat(np.arange(p), 3)
    t = sp.csr_matrix((sampler.bary.ravel(), (rows, sampler.verts.ravel())), shape=(p, s.shape[0]))
    m = (t @ s).tocsc()
    used = np.flatnonzero(np.diff(m.indptr))
    return m[:, used].tocsr(), used


def refine_from_rays(
    model,
    sampler: TexelSampler,
    identity,
    expression,
    similarity: Similarity,
    geom: ScanGeometry,
    mm_per_unit: float,
    face_mask: np.ndarray,
    extract_config: ExtractConfig = ExtractConfig(),
    config: RefineConfig = RefineConfig(),
    free_scale: bool = False,
    seed: int = 0,
    final_sampler: TexelSampler | None = None,
) -> Refinement:
    """Refine coefficients and similarity so that the scan's measured offsets along the normals are minimal.

    sampler: for the steps (one ray a texel: `texel_sampler(model, H, levels)`); final_sampler: for the extraction
    of the refined surface (default `sampler`; a supersampled one averages the scan's noise); face_mask (H, W)."""
    m, used = _texel_matrix(sampler)
    basis = np.concatenate([model.identity_basis_cm, model.expression_basis_cm])[:, used]  # (K, U, 3)
    basis = np.ascontiguousarray(np.moveaxis(basis, 0, 1), dtype=np.float64)  # (U, K, 3)
    n_id, k = model.identity_basis_cm.shape[0], basis.shape[1]
    ident = np.asarray(identity, np.float64).copy()
    expr = np.asarray(expression, np.float64).copy()
    sim = similarity
    ss = sampler.size // face_mask.shape[0]
    rows, cols = np.divmod(sampler.texels, sampler.size)
    coarse = (rows // ss) * face_mask.shape[1] + cols // ss  # each sub-texel's texel
    inside = face_mask.ravel()[coarse] > 0
    rng = np.random.default_rng(seed)
    pts = geom.vertices[rng.choice(len(geom.vertices), min(config.scan_points, len(geom.vertices)), replace=False)]
    stats = {"offset_rms_mm": [], "offset_median_mm": [], "residual_rms_mm": []}
    first = distances = None
    candidates = np.flatnonzero(inside)
    start = (ident.copy(), expr.copy(), sim)
    c_start = np.concatenate([ident, expr])
    start_surface = None  # the ICP fit's vertices and texel surface (the first step's; kept if the refinement is not)
    for _ in range(config.iterations):
        verts = np.asarray(model.vertices(ident.astype(np.float32), expr.astype(np.float32)))
        p_all, n_all = surface_at_texels(sampler, verts)
        start_surface = start_surface or (verts, p_all, n_all)
        extraction = extract_detail(sampler, verts, sim, mm_per_unit, geom, face_mask, extract_config, (p_all, n_all))
        raw = extraction.raw_mm.ravel()[coarse]  # the texel's mean offset, used at each of its sub-texel points
        ok = np.isfinite(raw) & inside
        first = ok if first is None else first
        ok &= first
        idx = np.flatnonzero(ok)
        if len(idx) < 4 * (k + 7):
            break
        if len(idx) > config.max_texels:
            idx = np.sort(rng.choice(idx, config.max_texels, replace=False))
        if distances is None:
            distances = _scan_distances(pts, sim, p_all, n_all, candidates, mm_per_unit, extract_config, config)
        f = sim.scale * mm_per_unit  # mm per model cm
        stats["offset_rms_mm"].append(float(np.sqrt(np.mean(raw[idx] ** 2))))
        stats["offset_median_mm"].append(float(np.median(np.abs(raw[idx]))))
        p, n = p_all[idx], n_all[idx]
        r = raw[idx] / f  # cm along the normal
        rows_m = m[idx]
        jc = sum((rows_m @ basis[..., d]) * n[:, d : d + 1] for d in range(3))  # (N, K): n · d p_t / d c_k
        rigid = [np.cross(p, n), n] + ([(p * n).sum(1, keepdims=True)] if free_scale else [])
        jac = np.concatenate([jc, *rigid], axis=1)
        c0 = np.concatenate([ident, expr])
        w = np.ones(len(r))
        x = np.zeros(jac.shape[1])
        for _ in range(config.reweights):
            a = jac.T @ (jac * w[:, None])
            b = jac.T @ (w * r)
            reg = np.zeros(jac.shape[1])
            reg[:k] = config.prior * w.sum()
            a[np.diag_indices_from(a)] += reg
            b[:k] -= reg[:k] * (c0 - c_start)
            x = _solve_boxed(a, b, expr, n_id, k)
            res = r - jac @ x
            scale = 1.4826 * np.median(np.abs(res)) + 1e-12
            w = np.minimum(1.0, config.huber * scale / np.maximum(np.abs(res), 1e-12))
            w[np.abs(res) > config.reject * scale] = 0.0  # another surface (an eyeball, the mouth's inside, a stray)
        stats["residual_rms_mm"].append(float(np.sqrt(np.mean(w * res**2)) * f))
        ident = ident + x[:n_id]
        expr = np.clip(expr + x[n_id:k], 0.0, 1.0)
        omega, tau = x[k : k + 3], x[k + 3 : k + 6]
        sigma = x[k + 6] if free_scale else 0.0
        # p -> (1 + σ)(p + ω × p) + τ in the model frame, then the old similarity.
        sim = Similarity(
            sim.scale * (1.0 + sigma),
            sim.rotation @ Rotation.from_rotvec(omega).as_matrix(),
            sim.translation + sim.scale * sim.rotation @ tau,
        )
    verts = np.asarray(model.vertices(ident.astype(np.float32), expr.astype(np.float32)))
    p_all, n_all = surface_at_texels(sampler, verts)
    if distances is not None:  # the other direction must not get worse: the scan's points to the refined surface
        after = _scan_distances(pts, sim, p_all, n_all, candidates, mm_per_unit, extract_config, config)
        stats["scan_to_surface_mm"] = {"before": distances, "after": after}
        stats["accepted"] = bool(after["median"] <= config.accept * distances["median"]
                                 and after["p90"] <= config.accept * distances["p90"])  # fmt: skip
        if not stats["accepted"]:
            ident, expr, sim = start
            verts, p_all, n_all = start_surface
    final = final_sampler or sampler
    surface = (p_all, n_all) if final is sampler else None
    extraction = extract_detail(final, verts, sim, mm_per_unit, geom, face_mask, extract_config, surface)
    return Refinement(ident, expr, sim, extraction, stats)


def _scan_distances(pts, sim, p_all, n_all, candidates, mm_per_unit, extract_config, config) -> dict:
    """Median and 90th percentile (mm) of the scan points' point-to-plane distances to their nearest texel point,
    for points within the extraction's reach along the normal and `tangential_mm` across it."""
    f = sim.scale * mm_per_unit
    q = sim.inverse_apply(pts)
    d, j = cKDTree(p_all[candidates]).query(q, distance_upper_bound=(extract_config.far_mm + config.tangential_mm) / f)
    hit = np.isfinite(d)
    t = candidates[j[hit]]
    delta = q[hit] - p_all[t]
    along = (delta * n_all[t]).sum(1)
    across = np.linalg.norm(delta - along[:, None] * n_all[t], axis=1) * f
    along = np.abs(along) * f
    a = along[(along <= extract_config.far_mm) & (across <= config.tangential_mm)]
    if len(a) == 0:
        return {"median": float("inf"), "p90": float("inf"), "points": 0}
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "points": int(len(a))}


def _solve_boxed(a: np.ndarray, b: np.ndarray, expr: np.ndarray, n_id: int, k: int) -> np.ndarray:
    """a x = b with expr + x[n_id:k] kept in [0, 1]: coefficients that leave the box are fixed at it (active set)."""
    x = np.zeros(len(b))
    fixed = np.zeros(len(b), bool)
    for _ in range(10):
        free = ~fixed
        x[free] = np.linalg.solve(a[np.ix_(free, free)], b[free] - a[np.ix_(free, fixed)] @ x[fixed])
        e = expr + x[n_id:k]
        out = ((e < 0.0) | (e > 1.0)) & ~fixed[n_id:k]
        if not out.any():
            break
        x[n_id:k] = np.where(fixed[n_id:k] | out, np.clip(e, 0.0, 1.0) - expr, x[n_id:k])
        fixed[n_id:k] |= out
    return x
