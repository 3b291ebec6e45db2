"""Detail from shading (paper eq. 15): the detail model's identity code (and age) that make the subdivided face,
displaced by the decoded map along its normals (eq. 3), shade like the photo, in gradient space:

    E = n_eff / (2 σ² P) · Σ_(i,j) ((I_r(i) − I_r(j)) − (I(p_i) − I(p_j)))²  − log p(z)  [+ box(age)]

over P adjacent vertex pairs (i, j) of the subdivided face, both visible (front-facing, passing the z-buffer test of
`image_light.visible_vertices`) and kept by the light fit's trimming; I_r = albedo · (SH basis(n') @ sh) with the
light fit's SH and smooth albedo and n' the displaced mesh's normals, I(p) the photo's linear colour sampled
bilinearly at the vertex's projection (of the undisplaced surface: details move a vertex by under a millimetre,
a fraction of a pixel). Differences of neighbours cancel the smooth albedo's error. σ² is the mean squared pair
residual of the undisplaced face (the misfit the map must explain); n_eff says how many independent observations
the strongly correlated pairs are worth against the prior. The same energy with a PCA basis and its Gaussian prior
(`fit_shading_pca`) is the baseline. Everything is torch on the CPU; a decode and its gradient dominate (~0.3 s).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..detail.compose import CornerIndex, sample_map, vertex_normals
from ..errors import FitError
from ..facemodel.base import FaceTopology
from ..model import normalise_age
from .detail_fit import _unnormalise
from .image_fit import Camera, project
from .image_light import Lighting, sample_bilinear, sh_basis, srgb_to_linear, visible_vertices
from .mesh import boundary_vertices

MM_PER_CM = 10.0
MIN_PAIRS = 500  # fewer usable pairs (a tiny, hidden or unlit face) say nothing about the details


@dataclasses.dataclass(frozen=True)
class ShadingConfig:
    levels: int = 1  # subdivision of the face (1: ~37k face vertices, about a photo pixel apart on a 250 px face)
    # LBFGS iterations (each ~1.3 energy evaluations, a decode and its gradient each). 10 is an early stop: on
    # `eval-fit image`'s Cycles renders 40 fit the held-out maps worse (1.16x the zero map's error against 1.03x),
    # though on this module's own shading of a decoded map 40 recover it 4x better (tests/test_fit_shading.py).
    iterations: int = 10
    max_pairs: int = 60000  # adjacent pairs kept (a random subset past this)
    effective_pairs: float = 20000.0  # n_eff: what the pairs weigh against the latent prior (set on a case
    # rendered by this module's own shading: 2000 halved the zero map's error, 20000 quartered it)
    fit_age: bool = True
    seed: int = 0
    # leave out the eyebrows, the lips and the lash line (`hair_and_lips`): albedo edges, not relief, that
    # differences of neighbours do not cancel
    skin_only: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class ShadingProblem:
    """The photo side of eq. 15 on the face's subdivided vertices (camera space, cm), fixed during the fit."""

    base_cm: np.ndarray  # (N, 3) float64 undisplaced subdivided face vertices
    normals: np.ndarray  # (N, 3) float64 their unit normals
    uv: np.ndarray  # (N, 2) float32 Displace UVs
    weights: np.ndarray  # (N,) float32 skin weights (the Displace vertex group)
    albedo: np.ndarray  # (N, 3) float64 the light fit's smooth albedo
    target: np.ndarray  # (N, 3) float64 the photo's linear colour at the vertices' projections
    pairs: np.ndarray  # (P, 2) int64 adjacent vertex pairs, both usable
    usable: np.ndarray  # (N,) bool visible, lit (kept by the light fit), inside the skin tile, off the border
    sh: np.ndarray  # (9, 3) float64
    corners: CornerIndex  # the subset's quads
    topology: FaceTopology  # the subset's quads (for writing)
    camera: Camera
    subdivided_index: np.ndarray  # (N,) rows of the whole subdivided mesh


@dataclasses.dataclass(frozen=True)
class ShadingFit:
    map_mm: np.ndarray  # (H, W) float32 the fitted detail map
    code: np.ndarray  # (Z,) float32 z_id (SDVAE) or the PCA coefficients
    age_years: float
    stats: dict


@functools.lru_cache(maxsize=2)
def _face_subset(model, levels: int):
    """Rows of the level-`levels` subdivision inside the face part, and its quads among them (local indices)."""
    from .scan import _subdivision

    sub = _subdivision(model, levels)
    a, b = model.parts["face"]
    ind = np.zeros(model.num_vertices, np.float32)
    ind[a : b + 1] = 1.0
    inside = sub.apply_weights(ind) > 0.999
    topo = sub.topology
    cv = topo.corner_verts.astype(np.int64)
    off = topo.poly_offsets.astype(np.int64)
    sizes = np.diff(off)
    poly_ok = np.add.reduceat(inside[cv].astype(np.int64), off[:-1]) == sizes
    keep_corner = np.repeat(poly_ok, sizes)
    rows = np.flatnonzero(inside)
    local = np.full(sub.num_vertices, -1, np.int64)
    local[rows] = np.arange(len(rows))
    new_off = np.concatenate([[0], np.cumsum(sizes[poly_ok])]).astype(np.int32)
    sub_topo = FaceTopology(local[cv[keep_corner]].astype(np.int32), new_off, topo.uvs,
                            topo.corner_uvs[keep_corner])  # fmt: skip
    skin = sub.apply_weights(model.skin_mask())[rows].astype(np.float32)
    uv = topo.vertex_uvs(sub.num_vertices)[rows]
    return sub, rows, sub_topo, CornerIndex.of(sub_topo), skin, uv


# UV margins of what `hair_and_lips` leaves out (UV units; on the forehead 0.01 is about 4 mm)
BROW_ABOVE_UV, BROW_BELOW_UV, BROW_BEYOND_UV = 0.012, 0.05, 0.02
LIP_MARGIN_UV, LASH_MARGIN_UV = 0.012, 0.012


def hair_and_lips(model, uv: np.ndarray) -> np.ndarray:
    """(N,) bool: the UVs that show eyebrows, lips or the lash line in a photo, placed from the model's 68
    landmarks (their UVs): a band from just above each brow's landmark line (the brow's upper edge) to 0.05 below
    it, reaching 0.02 past its ends; the outer lip contour grown by 0.012; 0.012 around each eye's contour."""
    from matplotlib.path import Path as PolyPath

    from ..corpus.anatomy import BROW_L, BROW_R, EYE_L, EYE_R, LIPS_OUTER, landmark_uvs, polyline_distance

    lm = landmark_uvs(model)
    uv = np.nan_to_num(np.asarray(uv, np.float64), nan=-1.0)
    out = np.zeros(len(uv), bool)
    for sl in (BROW_R, BROW_L):
        brow = lm[sl][np.argsort(lm[sl][:, 0])]
        line_v = np.interp(uv[:, 0], brow[:, 0], brow[:, 1])
        along = (uv[:, 0] > brow[0, 0] - BROW_BEYOND_UV) & (uv[:, 0] < brow[-1, 0] + BROW_BEYOND_UV)
        out |= along & (uv[:, 1] < line_v + BROW_ABOVE_UV) & (uv[:, 1] > line_v - BROW_BELOW_UV)
    for contour, margin in ((LIPS_OUTER, LIP_MARGIN_UV), (EYE_R, LASH_MARGIN_UV), (EYE_L, LASH_MARGIN_UV)):
        ring = np.vstack([lm[contour], lm[contour][:1]])
        out |= PolyPath(ring).contains_points(uv) | (polyline_distance(ring, uv)[0] < margin)
    return out


@functools.lru_cache(maxsize=2)
def _non_skin(model, levels: int) -> np.ndarray:
    return hair_and_lips(model, _face_subset(model, levels)[5])


def build_problem(model, verts_cam: np.ndarray, lighting: Lighting, rgb: np.ndarray, camera: Camera,
                  config: ShadingConfig = ShadingConfig()) -> ShadingProblem:  # fmt: skip
    """The fixed side of eq. 15 for a posed face: verts_cam (V, 3) coarse vertices in camera space (cm), the light
    fit on them, the (H, W, 3) uint8 photo and its camera."""
    sub, rows, topo, corners, skin, uv = _face_subset(model, config.levels)
    base = sub.apply(np.asarray(verts_cam, np.float64))[rows]
    normals = vertex_normals(base, corners)
    tris = topo.triangles().astype(np.int64)
    border = boundary_vertices(tris, len(rows))
    visible = visible_vertices(base, normals, camera, np.arange(len(rows)))
    used = sub.apply_weights(lighting.used.astype(np.float32))[rows] > 0.5
    albedo = np.nan_to_num(lighting.albedo, nan=1.0)
    albedo = np.stack([sub.apply_weights(albedo[:, c])[rows] for c in range(3)], 1).astype(np.float64)
    in_tile = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv <= 1).all(1)
    usable = visible & used & ~border & in_tile & (skin > 0.5)
    if config.skin_only:
        usable &= ~_non_skin(model, config.levels)
    target = srgb_to_linear(sample_bilinear(rgb.astype(np.float64) / 255.0, project(base, camera)))
    cv = topo.corner_verts.astype(np.int64)
    nxt = np.roll(cv.reshape(-1, 4), -1, axis=1).ravel()  # Catmull-Clark: every subdivided polygon is a quad
    e = np.sort(np.stack([cv, nxt], 1), axis=1)
    e = np.unique(e, axis=0)
    e = e[usable[e].all(1)]
    if len(e) > config.max_pairs:
        e = e[np.sort(np.random.default_rng(config.seed).choice(len(e), config.max_pairs, replace=False))]
    return ShadingProblem(base, normals, uv, skin, albedo, target, e, usable, lighting.sh, corners, topo, camera,
                          rows)  # fmt: skip


class _Energy:
    """Eq. 15's data term as a torch function of a (H, W) map in mm, over a fixed problem."""

    def __init__(self, problem: ShadingProblem, dtype=None):
        import torch

        t = functools.partial(torch.as_tensor, dtype=dtype or torch.float32)
        self.p = problem
        self.base, self.normals = t(problem.base_cm), t(problem.normals)
        self.uv, self.w = t(problem.uv), t(problem.weights)
        self.albedo, self.target, self.sh = t(problem.albedo), t(problem.target), t(problem.sh)
        self.i, self.j = torch.as_tensor(problem.pairs[:, 0]), torch.as_tensor(problem.pairs[:, 1])
        self.photo_diff = self.target[self.i] - self.target[self.j]
        self.quads = torch.as_tensor(problem.topology.corner_verts.astype(np.int64).reshape(-1, 4))

    def normals_of(self, verts):
        """(N, 3) unit vertex normals: the sum of the incident quads' diagonal cross products (area-weighted; a
        cheaper stand-in for Blender's angle weights, within a degree of them on this mesh)."""
        import torch

        q = self.quads
        fn = torch.linalg.cross(verts[q[:, 2]] - verts[q[:, 0]], verts[q[:, 3]] - verts[q[:, 1]], dim=-1)
        acc = torch.zeros_like(verts).index_add_(0, q.reshape(-1), fn.repeat_interleave(4, dim=0))
        return acc / acc.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def displaced(self, map_mm):
        off = sample_map(map_mm, self.uv) * self.w  # (N,) mm
        return self.base + self.normals * (off / MM_PER_CM)[:, None]

    def rendered(self, map_mm):
        """(N, 3) I_r: the SH shading of the displaced face times the smooth albedo."""
        n = self.normals_of(self.displaced(map_mm))
        return self.albedo * (sh_basis(n) @ self.sh)

    def residuals(self, map_mm):
        """(P, 3) the pairs' rendered minus photo intensity differences (linear colour)."""
        r = self.rendered(map_mm)
        return (r[self.i] - r[self.j]) - self.photo_diff


def energy_terms(problem: ShadingProblem, map_mm):
    """Σ over pairs and channels of the squared gradient-space residual, for a torch (H, W) map in mm (the
    unweighted data term; differentiable)."""
    return (_Energy(problem, map_mm.dtype).residuals(map_mm) ** 2).sum()


def _fit(terms, code0, prior, age0_years: float, config: ShadingConfig) -> list[ShadingFit]:
    """One code (and age) for `terms`, (problem, decode) pairs (a decode: (code, normalised age) -> (1, 1, H, W)
    map in mm): their data terms, each scaled by its own σ² and pair count, add up against one prior. A ShadingFit
    per term: its map, the shared code and age, its own pair statistics (energy, evaluations and seconds shared)."""
    import time

    import torch

    t0 = time.perf_counter()
    for problem, _ in terms:
        if len(problem.pairs) < MIN_PAIRS:
            raise FitError(f"only {len(problem.pairs)} visible, lit vertex pairs on the face (need {MIN_PAIRS}) "
                           "for the detail step: use a larger, frontal, evenly lit photo")  # fmt: skip
    ens = [_Energy(problem) for problem, _ in terms]
    with torch.no_grad():
        zero = torch.zeros_like(terms[0][1](code0, torch.tensor([0.0]))[0, 0])
        sigma2 = [float((en.residuals(zero) ** 2).mean()) + 1e-12 for en in ens]
    scales = [config.effective_pairs / (2 * s2 * len(en.p.pairs) * 3) for s2, en in zip(sigma2, ens, strict=True)]

    def energy(code, a):
        maps = [decode(code, a)[0, 0] for _, decode in terms]
        data = sum((en.residuals(g) ** 2).sum() * s for en, g, s in zip(ens, maps, scales, strict=True))
        box = (torch.relu(a.abs() - 1.0) ** 2).sum() * 1e3
        return data - prior(code) + box, data, maps

    code = code0.clone().requires_grad_(True)
    a = torch.tensor([float(normalise_age(age0_years))], requires_grad=config.fit_age)
    params = [code, a] if config.fit_age else [code]
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=config.iterations, line_search_fn="strong_wolfe")
    calls = [0]
    with torch.no_grad():
        e0, d0, _ = energy(code, a)

    def closure():
        opt.zero_grad()
        e, _, _ = energy(code, a)
        e.backward()
        calls[0] += 1
        return e

    opt.step(closure)
    with torch.no_grad():
        a.clamp_(-1.0, 1.0)
        e, d, maps = energy(code, a)
        pair_mse = [(float((en.residuals(zero) ** 2).mean()), float((en.residuals(g) ** 2).mean()))
                    for en, g in zip(ens, maps, strict=True)]  # fmt: skip
    age = _unnormalise(float(a.detach()))
    z = code.detach()[0].numpy().copy()
    seconds = time.perf_counter() - t0
    return [ShadingFit(g.numpy().astype(np.float32), z, age,
                       {"pairs": int(len(en.p.pairs)), "sigma": float(np.sqrt(s2)), "energy": [float(e0), float(e)],
                        "data": [float(d0), float(d)], "pair_mse_zero": mz, "pair_mse_fit": mf,
                        "evaluations": calls[0], "seconds": seconds})
            for en, g, s2, (mz, mf) in zip(ens, maps, sigma2, pair_mse, strict=True)]  # fmt: skip


def fit_shading_sdvae(problem: ShadingProblem, detail_model, expression: np.ndarray, age_years: float,
                      config: ShadingConfig = ShadingConfig()) -> ShadingFit:  # fmt: skip
    """z_id (and age, `config.fit_age`) of a `DetailModel` by eq. 15, the expression code fixed to the large-scale
    fit's (E,) in [0, 1]; the code starts at the prior's most likely component mean (0 without a prior)."""
    return fit_shading_sdvae_frames([problem], detail_model, [expression], age_years, config)[0]


def fit_shading_sdvae_frames(problems, detail_model, expressions, age_years: float,
                             config: ShadingConfig = ShadingConfig()) -> list[ShadingFit]:  # fmt: skip
    """One z_id (and age) for several pictures of one face (a video's keyframes): eq. 15 summed over the
    `problems`, each decoded with its own (E,) expression in [0, 1]; a ShadingFit per problem (its own map)."""
    import torch

    net, prior = detail_model.net, detail_model.prior
    cs = [torch.as_tensor(np.clip(e, 0, 1), dtype=torch.float32)[None] for e in expressions]
    if prior is not None:
        z0 = torch.tensor(np.array(prior.means[int(np.argmax(prior.weights))]), dtype=torch.float32)[None]
        log_p = lambda z: prior.log_prob(z).sum()  # noqa: E731
    else:
        z0 = torch.zeros(1, detail_model.latent)
        log_p = lambda z: -0.5 * (z**2).sum()  # noqa: E731
    from ..model.edit_head import torch_generator

    head = getattr(detail_model, "edit_head", None)  # what the product shows of a code: `DetailRuntime.generate`
    gens = [torch_generator(net, head, c[0].numpy()) for c in cs]
    terms = [(p, lambda z, a, c=c, g=g: g(z, c, a)) for p, c, g in zip(problems, cs, gens, strict=True)]
    return _fit(terms, z0, log_p, age_years, config)


def fit_shading_pca(problem: ShadingProblem, pca, train_maps: int,
                    config: ShadingConfig = ShadingConfig()) -> ShadingFit:  # fmt: skip
    """The same energy over a `model.baselines.PCABaseline`'s coefficients, with its Gaussian prior (variance
    s_k² / (N − 1) per component, N = train_maps), as `detail_fit.fit_pca` does for scans. Age is not a PCA input."""
    import torch

    h, w = pca.shape
    pix = torch.as_tensor(np.flatnonzero(pca.mask.ravel()) if pca.mask is not None else np.arange(h * w))
    comps = torch.as_tensor(pca.components, dtype=torch.float32)
    mean = torch.as_tensor(pca.mean_mm, dtype=torch.float32)
    inv_var = torch.as_tensor((max(train_maps - 1, 1)) / np.maximum(pca.singular_values_mm**2, 1e-12),
                              dtype=torch.float32)  # fmt: skip

    def decode(code, a):
        flat = torch.zeros(h * w, dtype=torch.float32).index_put((pix,), mean + code[0] @ comps)
        return flat.reshape(1, 1, h, w)

    cfg = dataclasses.replace(config, fit_age=False)
    log_p = lambda c: -0.5 * (c**2 * inv_var).sum()  # noqa: E731
    return _fit([(problem, decode)], torch.zeros(1, pca.latent), log_p, 40.0, cfg)[0]


def vertex_residuals(problem: ShadingProblem, map_mm: np.ndarray) -> np.ndarray:
    """(N,) per vertex: the mean over its pairs of |residual| (grey, linear), NaN on vertices without pairs."""
    import torch

    with torch.no_grad():
        r = _Energy(problem).residuals(torch.as_tensor(map_mm, dtype=torch.float32)).abs().mean(1).numpy()
    n = len(problem.base_cm)
    acc = np.bincount(problem.pairs.ravel(), np.repeat(r, 2), n)
    cnt = np.bincount(problem.pairs.ravel(), minlength=n)
    return np.where(cnt > 0, acc / np.maximum(cnt, 1), np.nan)


def visible_texels(problem: ShadingProblem, size: int, radius_texels: float = 1.5) -> np.ndarray:
    """(size, size) bool: texels within `radius_texels` of a usable vertex's UV (row 0 = v 0): where the photo
    says something about the map."""
    from scipy.spatial import cKDTree

    uv = problem.uv[problem.usable].astype(np.float64) * size - 0.5
    yy, xx = np.mgrid[0:size, 0:size]
    d, _ = cKDTree(uv).query(np.stack([xx.ravel(), yy.ravel()], 1), distance_upper_bound=radius_texels)
    return np.isfinite(d).reshape(size, size)
