"""The detail fit (the paper's E_DR): identity code z, expression code and age of a detail model that explain an
extracted map where it is valid, under the model's latent prior.

    E = Σ_valid (M(z, c, a) − x)² / (2σ²) − log p(z) + |c − c₀|² / (2σ_c²) + box(c ∈ [0, 1], a ∈ trained range)

M is what the product shows of a code: G(z, c, a) plus, with an edit head beside the checkpoint, the head's change
of the reference decode G(z, neutral, 42) to c₀ and a (`runtime.DetailRuntime.generate`; `torch_generator`).

divided by the number of valid texels, minimised by LBFGS from the encoder's code of the masked map and the best
of a few starting ages; c₀ is the large-scale fit's expression. With a decoder that has a local output stage
(`model.refine`), the code is fitted on the decoding without it, and the stage then corrects what was measured,
not what the fit guesses: the fitted map is the staged decoding where the map was measured and the unstaged one in the
holes, blended over `FEATHER_TEXELS` (fitting through the stage, or staging the holes too, filled them worse:
README, "The local output stage"). The same energy with a PCA basis and its Gaussian
prior (`fit_pca`) has a closed form: the baseline the evaluation compares with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ..model import AGE_MAX, AGE_MIN, check_age, normalise_age

FEATHER_TEXELS = 2.0  # σ of the blend between the staged map (measured texels) and the unstaged one (holes)


@dataclasses.dataclass(frozen=True)
class DetailConfig:
    iterations: int = 8  # LBFGS iterations of the first round (a decoder pass and its gradient ~1 s on 2 cores)
    refine_iterations: int = 2  # LBFGS iterations of later rounds (warm-started)
    noise_mm: float = 0.03  # σ: extraction noise of one texel
    code_sigma: float = 0.3  # σ_c: how far the detail's expression may move from the large-scale expression
    start_ages_years: tuple[float, ...] = (22.0, 38.0, 55.0)
    age_years: float | None = None  # the person's age when known: held there, not fitted (None: fitted)


@dataclasses.dataclass(frozen=True)
class DetailFit:
    z_id: np.ndarray  # (Z,) float32
    expression: np.ndarray  # (E,) float32 in [0, 1]
    age_years: float
    map_mm: np.ndarray  # (H, W) float32: the generated map at (z, c, a) (`model.edit_head.torch_generator`)
    stats: dict


def _unnormalise(a: float) -> float:
    return float((a + 1.0) / 2.0 * (AGE_MAX - AGE_MIN) + AGE_MIN)


def fit_sdvae(
    detail_model,
    target_mm: np.ndarray,
    mask: np.ndarray,
    expression0: np.ndarray,
    config: DetailConfig = DetailConfig(),
    start: DetailFit | None = None,
    step: Callable[[float], None] | None = None,
) -> DetailFit:
    """Fit a `DetailModel` (api.DetailModel) to target_mm (H, W) mm where mask (H, W) bool holds; expression0
    (E,) is the large-scale expression (the code's prior mean). `start` warm-starts from an earlier round."""
    import torch

    from ..model.edit_head import torch_generator

    net, prior = detail_model.net, detail_model.prior
    # what the product shows of a code (`DetailRuntime.generate`): with an edit head, the reference decode moved to
    # the state by the head (its expression part at the large-scale expression), so that is what is fitted
    head = getattr(detail_model, "edit_head", None)
    staged = bool(getattr(net.config, "refine_radius", 0))
    # the code is fitted without the decoder's output stage (fitted through it, the code reads the measured
    # texture and fills holes worse: README "The local output stage"); the stage then corrects the measured part
    generate = torch_generator(net, head, np.clip(expression0, 0, 1), refine=False)
    x = torch.as_tensor(np.where(mask, target_mm, 0.0), dtype=torch.float32)[None, None]
    m = torch.as_tensor(mask, dtype=torch.float32)[None, None]
    count = max(float(m.sum()), 1.0)
    c0 = torch.as_tensor(np.clip(expression0, 0, 1), dtype=torch.float32)[None]
    inv2s2 = 1.0 / (2 * config.noise_mm**2)

    def energy(z, c, a):
        g = generate(z, c, a)
        data = (((g - x) ** 2) * m).sum() * inv2s2
        prior_term = -prior.log_prob(z).sum() if prior is not None else 0.5 * (z**2).sum()
        code = ((c - c0) ** 2).sum() / (2 * config.code_sigma**2)
        box = (torch.relu(-c) ** 2 + torch.relu(c - 1) ** 2).sum() + (torch.relu(a.abs() - 1.0) ** 2).sum()
        return (data + prior_term + code + 1e3 * box) / count, g

    with torch.no_grad():
        if start is not None:
            z = torch.as_tensor(start.z_id, dtype=torch.float32)[None]
            c = torch.as_tensor(start.expression, dtype=torch.float32)[None]
            ages = [float(normalise_age(start.age_years))]
        else:
            z, _ = net.encode(x)
            c = c0.clone()
            ages = [float(normalise_age(a)) for a in config.start_ages_years]
        if config.age_years is not None:
            ages = [float(normalise_age(check_age(config.age_years)))]
        best = min(ages, key=lambda a: float(energy(z, c, torch.tensor([a]))[0]))
    z = z.clone().requires_grad_(True)
    c = c.clone().requires_grad_(True)
    fit_age = config.age_years is None
    a = torch.tensor([best], requires_grad=fit_age)
    iters = config.iterations if start is None else config.refine_iterations
    opt = torch.optim.LBFGS([z, c, a] if fit_age else [z, c], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")
    calls = [0]

    def closure():
        opt.zero_grad()
        e, _ = energy(z, c, a)
        e.backward()
        calls[0] += 1
        if step is not None:
            step(min(calls[0] / (1.25 * iters), 1.0))
        return e

    opt.step(closure)
    with torch.no_grad():
        c.clamp_(0.0, 1.0)
        a.clamp_(-1.0, 1.0)
        e, g = energy(z, c, a)
        fitted = g[0, 0].numpy().astype(np.float32)
        if staged:
            with_stage = torch_generator(net, head, c0[0].numpy())(z, c, a)[0, 0].numpy()
            fitted = blend_measured(with_stage, fitted, mask)
    rmse = float(np.sqrt(np.mean((fitted - target_mm)[mask] ** 2))) if mask.any() else float("nan")
    stats = {"energy": float(e), "rmse_valid_mm": rmse, "evaluations": calls[0]}
    age = _unnormalise(float(a.detach())) if fit_age else float(config.age_years)
    return DetailFit(z[0].detach().numpy().copy(), c[0].detach().numpy().copy(), age, fitted, stats)


def blend_measured(staged: np.ndarray, raw: np.ndarray, mask: np.ndarray, sigma: float = FEATHER_TEXELS):
    """The staged map where `mask` (measured) holds, the unstaged one elsewhere, feathered over σ texels."""
    import cv2

    w = cv2.GaussianBlur(np.asarray(mask, np.float32), (0, 0), sigma)
    w = np.where(mask, np.maximum(w, 0.5), np.minimum(w, 0.5))  # at least half staged on every measured texel
    return (raw + w * (staged - raw)).astype(np.float32)


def fit_pca(
    pca, target_mm: np.ndarray, mask: np.ndarray, train_maps: int, noise_mm: float = DetailConfig.noise_mm
) -> np.ndarray:
    """The same data term with a PCA basis (`model.baselines.PCABaseline`) and its Gaussian prior on the codes
    (variance s_k² / (N − 1) per component, N = train_maps): a ridge solve. Returns the (H, W) map in mm (0
    outside its mask)."""
    pix = np.flatnonzero(pca.mask.ravel()) if pca.mask is not None else np.arange(target_mm.size)
    sel = mask.ravel()[pix]
    comps = pca.components[:, sel].astype(np.float64)  # (Z, P_valid)
    resid = target_mm.ravel()[pix][sel] - pca.mean_mm[sel]
    var = (pca.singular_values_mm**2) / max(train_maps - 1, 1)
    lhs = comps @ comps.T / noise_mm**2 + np.diag(1.0 / np.maximum(var, 1e-12))
    code = np.linalg.solve(lhs, comps @ resid / noise_mm**2)
    return pca.decode(code[None].astype(np.float32))[0]
