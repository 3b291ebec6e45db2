"""The latent prior (paper §3.3): a Gaussian mixture over the training identity codes, the regulariser when a face
is fitted to a scan or photo and the source of new identities.

Shapes: N codes, K mixture components, Z identity latent. Codes are unitless (the encoder's posterior means).
Precisions are stored as sklearn stores them: U_k = `precision_cholesky[k]` is upper triangular with
inv(covariance_k) = U_k U_k^T, so that log N(z | mu_k, cov_k) = -0.5 (Z log 2pi + |(z - mu_k) U_k|²) + sum log diag U_k.
numpy only at import: sklearn is needed to fit, torch only when `log_prob` is given a tensor.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import warnings

import numpy as np

from ..errors import CheckpointError, MissingDependencyError, ShapeError

log = logging.getLogger(__name__)

COVARIANCE_TYPES = ("full", "diag")
WEIGHT_SUM_TOLERANCE = 1e-4
SYMMETRY_TOLERANCE = 1e-6  # relative to the largest covariance entry; float32 storage keeps symmetry exact
_KEYS = ("weights", "means", "covariances")
_LOG_2PI = math.log(2.0 * math.pi)


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only float64 copy: the prior is immutable, so its cached torch buffers never go stale."""
    a = np.array(a, dtype=np.float64, copy=True, order="C")
    a.setflags(write=False)
    return a


def _check_parameters(weights, means, covariances, error: type[Exception], advice: str):
    """Validate mixture parameters and return them as float64 arrays with the precision Cholesky factors.

    Raises `error` (ShapeError for arrays from the caller, CheckpointError for stored ones) ending in `advice`.
    """
    try:
        w = np.asarray(weights, dtype=np.float64)
        mu = np.asarray(means, dtype=np.float64)
        cov = np.asarray(covariances, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise error(f"prior parameters are not numeric arrays ({e}); {advice}") from e
    if w.ndim != 1 or w.shape[0] < 1:
        raise error(f"prior weights have shape {w.shape}, expected (K,) with K >= 1; {advice}")
    k = w.shape[0]
    if mu.ndim != 2 or mu.shape[0] != k or mu.shape[1] < 1:
        raise error(f"prior means have shape {mu.shape}, expected (K, Z) = ({k}, Z) with Z >= 1; {advice}")
    z = mu.shape[1]
    if cov.shape != (k, z, z):
        raise error(f"prior covariances have shape {cov.shape}, expected (K, Z, Z) = {(k, z, z)}; {advice}")
    for name, a in (("weights", w), ("means", mu), ("covariances", cov)):
        if not np.isfinite(a).all():
            raise error(f"prior {name} hold {int((~np.isfinite(a)).sum())} non-finite values (NaN or inf); {advice}")
    if (w <= 0).any():
        raise error(f"prior weights must be positive, got minimum {w.min():.6g}; {advice}")
    if abs(w.sum() - 1.0) > WEIGHT_SUM_TOLERANCE:
        raise error(f"prior weights sum to {w.sum():.6g}, expected 1 within {WEIGHT_SUM_TOLERANCE:g}; {advice}")
    asym = np.abs(cov - cov.transpose(0, 2, 1)).max()
    if asym > SYMMETRY_TOLERANCE * max(np.abs(cov).max(), 1e-300):
        raise error(f"prior covariances are not symmetric (largest |C - C^T| = {asym:.3g}); {advice}")
    return w, mu, cov, _precision_cholesky(cov, error, advice)


def _precision_cholesky(cov: np.ndarray, error: type[Exception], advice: str) -> np.ndarray:
    """(K, Z, Z) covariances -> upper-triangular U with inv(cov) = U U^T (sklearn's `precisions_cholesky_`).

    A one-off O(K Z³) at construction; `log_prob` then needs no inverse. numpy only, so a stored prior loads
    where scipy and sklearn are absent (inside Blender).
    """
    try:
        lower = np.linalg.cholesky(cov)  # cov = L L^T
    except np.linalg.LinAlgError as e:
        eig = min(float(np.linalg.eigvalsh(c).min()) for c in cov)
        raise error(f"prior covariances are not positive definite (smallest eigenvalue {eig:.3g}); {advice}") from e
    eye = np.broadcast_to(np.eye(cov.shape[-1]), cov.shape)
    # inv(cov) = L^-T L^-1, so U = L^-T (upper triangular).
    return np.linalg.solve(lower, eye).transpose(0, 2, 1).copy()


@dataclasses.dataclass(frozen=True, eq=False)  # eq=False: numpy fields make `==` ambiguous; identity is enough
class GaussianMixturePrior:
    """A K-component Gaussian mixture over identity codes z in R^Z; build it with `fit_gmm`, `from_parameters`
    or `from_tensors` (which compute `precision_cholesky`). All arrays are read-only float64.
    """

    weights: np.ndarray  # (K,) mixture weights, positive, summing to 1
    means: np.ndarray  # (K, Z)
    covariances: np.ndarray  # (K, Z, Z) full covariances (a diagonal fit is stored as full)
    precision_cholesky: np.ndarray  # (K, Z, Z) upper triangular U_k, inv(covariances[k]) = U_k U_k^T
    _torch_cache: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        for f in ("weights", "means", "covariances", "precision_cholesky"):
            object.__setattr__(self, f, _frozen(getattr(self, f)))
        k, z = self.means.shape if self.means.ndim == 2 else (-1, -1)
        expected = {"weights": (k,), "means": (k, z), "covariances": (k, z, z), "precision_cholesky": (k, z, z)}
        for f, shape in expected.items():
            if getattr(self, f).shape != shape or k < 1 or z < 1:
                raise ShapeError(
                    f"GaussianMixturePrior.{f} has shape {getattr(self, f).shape}, expected {shape} "
                    f"(K components, Z latent, from means {self.means.shape}); "
                    "build the prior with fit_gmm, from_parameters or from_tensors"
                )

    @property
    def components(self) -> int:
        """K, the number of mixture components."""
        return self.weights.shape[0]

    @property
    def latent(self) -> int:
        """Z, the identity code length."""
        return self.means.shape[1]

    @classmethod
    def from_parameters(cls, weights, means, covariances) -> GaussianMixturePrior:
        """Weights (K,), means (K, Z), full covariances (K, Z, Z) -> prior; ShapeError if they are not a mixture."""
        w, mu, cov, pchol = _check_parameters(
            weights, means, covariances, ShapeError, "pass positive weights summing to 1 and SPD covariances"
        )
        return cls(w, mu, cov, pchol)

    # ----------------------------------------------------------------------------------------------------- density
    def log_prob(self, z):
        """log p(z) under the mixture: z (..., Z) -> (...).

        numpy (or anything array-like) -> float64 ndarray; a torch tensor -> a differentiable tensor on z's device
        and dtype (floating only; not checked for NaN, to keep a fitting loop free of device syncs).
        """
        torch = sys.modules.get("torch")  # a tensor implies torch is imported; never import it here
        if torch is not None and isinstance(z, torch.Tensor):
            return self._log_prob_torch(z, torch)
        x = np.asarray(z, dtype=np.float64)
        self._check_latent_shape(x.shape)
        if not np.isfinite(x).all():
            raise ShapeError(f"latent codes hold {int((~np.isfinite(x)).sum())} non-finite values; expected finite")
        # y_k = (z - mu_k) U_k = z U_k - mu_k U_k, as sklearn computes it: (..., K, Z)
        y = np.einsum("...z,kzw->...kw", x, self.precision_cholesky) - self._means_whitened()
        comp = self._log_constants() - 0.5 * np.einsum("...kw,...kw->...k", y, y)  # (..., K)
        top = comp.max(axis=-1, keepdims=True)
        top = np.where(np.isfinite(top), top, 0.0)
        return np.log(np.exp(comp - top).sum(axis=-1)) + top[..., 0]

    def _means_whitened(self) -> np.ndarray:
        return np.einsum("kz,kzw->kw", self.means, self.precision_cholesky)  # (K, Z)

    def _log_constants(self) -> np.ndarray:
        """(K,) log w_k + log det U_k - Z/2 log 2pi: everything in log N(z | k) that does not depend on z."""
        log_det = np.log(np.diagonal(self.precision_cholesky, axis1=1, axis2=2)).sum(axis=1)
        return np.log(self.weights) + log_det - 0.5 * self.latent * _LOG_2PI

    def _check_latent_shape(self, shape: tuple) -> None:
        if len(shape) < 1 or shape[-1] != self.latent:
            raise ShapeError(
                f"latent codes have shape {tuple(shape)}, expected (..., {self.latent}) for this prior's Z"
            )

    def _log_prob_torch(self, z, torch):
        self._check_latent_shape(tuple(z.shape))
        if not z.is_floating_point():
            raise ShapeError(f"latent codes are {z.dtype}, expected a floating tensor (float32 or float64)")
        key = (z.device, z.dtype)
        buffers = self._torch_cache.get(key)
        if buffers is None:
            buffers = tuple(
                torch.from_numpy(np.array(a)).to(device=z.device, dtype=z.dtype)  # np.array: a writable copy
                for a in (self.precision_cholesky, self._means_whitened(), self._log_constants())
            )
            self._torch_cache[key] = buffers
        pchol, means_w, const = buffers  # (K, Z, Z), (K, Z), (K,)
        y = torch.einsum("...z,kzw->...kw", z, pchol) - means_w  # (..., K, Z)
        return torch.logsumexp(const - 0.5 * (y * y).sum(dim=-1), dim=-1)  # (...)

    # ---------------------------------------------------------------------------------------------------- sampling
    def sample(self, n: int, seed: int) -> np.ndarray:
        """n identity codes drawn from the mixture, (n, Z) float32; the same seed gives the same codes."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ShapeError(f"sample count must be a non-negative integer, got {n!r}")
        rng = np.random.default_rng(seed)
        comp = rng.choice(self.components, size=int(n), p=self.weights / self.weights.sum())
        eps = rng.standard_normal((int(n), self.latent))
        chol = np.linalg.cholesky(self.covariances)  # (K, Z, Z) lower, cov_k = L_k L_k^T
        out = np.empty((int(n), self.latent), dtype=np.float64)
        for k in range(self.components):  # per component: never materialise an (n, Z, Z) gather
            pick = comp == k
            out[pick] = self.means[k] + eps[pick] @ chol[k].T
        return out.astype(np.float32)

    # ----------------------------------------------------------------------------------------------------- storage
    def to_tensors(self, prefix: str = "prior.", dtype=np.float32) -> dict[str, np.ndarray]:
        """The prior as contiguous arrays for a safetensors checkpoint: `{prefix}weights` (K,), `{prefix}means`
        (K, Z), `{prefix}covariances` (K, Z, Z). The Cholesky factors are recomputed on load, not stored.
        """
        return {prefix + name: np.ascontiguousarray(getattr(self, name), dtype=dtype) for name in _KEYS}

    @classmethod
    def from_tensors(cls, tensors: dict, prefix: str = "prior.") -> GaussianMixturePrior:
        """Rebuild a prior from `to_tensors` output (other keys, such as network weights, are ignored).

        Raises CheckpointError when keys are missing, shapes disagree, values are not finite, the weights do not
        sum to 1 (within 1e-4) or a covariance is not symmetric positive definite.
        """
        missing = [prefix + name for name in _KEYS if prefix + name not in tensors]
        if missing:
            present = sorted(k for k in tensors if k.startswith(prefix))
            raise CheckpointError(
                f"the checkpoint's latent prior is incomplete: missing {missing} (found {present or 'no'} keys "
                f"with prefix {prefix!r}); refit the prior with fit_gmm and save the checkpoint again"
            )
        w, mu, cov, pchol = _check_parameters(
            *(tensors[prefix + name] for name in _KEYS),
            CheckpointError,
            "the stored latent prior is corrupt: refit it with fit_gmm and save the checkpoint again",
        )
        return cls(w, mu, cov, pchol)


def fit_gmm(
    codes: np.ndarray,
    components: int = 8,
    covariance: str = "full",
    seed: int = 0,
    reg_covar: float = 1e-4,
    *,
    n_init: int = 1,
    max_iter: int = 100,
) -> GaussianMixturePrior:
    """Fit the prior to identity codes (N, Z) with sklearn's EM (k-means initialisation, seeded).

    `covariance` is "full" or "diag" (stored as full either way). `reg_covar` is added to every covariance
    diagonal: with "full" and fewer than about Z codes per component the sample covariances are singular and
    this term alone keeps them positive definite, so the prior is then mostly reg_covar in the missing
    directions (a warning is logged; "diag" or fewer components are the better choice there).
    """
    if covariance not in COVARIANCE_TYPES:
        raise ShapeError(f"covariance type {covariance!r} is not supported, expected one of {COVARIANCE_TYPES}")
    if isinstance(components, bool) or not isinstance(components, int | np.integer) or components < 1:
        raise ShapeError(f"components must be a positive integer, got {components!r}")
    if not reg_covar >= 0:
        raise ShapeError(f"reg_covar must be >= 0, got {reg_covar!r}")
    x = np.asarray(codes, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 1:
        raise ShapeError(f"identity codes have shape {x.shape}, expected 2-D (N, Z): one code per row")
    n, z = x.shape
    if n < components:
        raise ShapeError(f"{n} identity codes cannot fit {components} components: need at least N >= components")
    if not np.isfinite(x).all():
        bad = int((~np.isfinite(x).all(axis=1)).sum())
        raise ShapeError(f"{bad} of {n} identity codes hold NaN or inf; expected finite codes (check the encoder)")
    try:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture
    except ImportError as e:
        raise MissingDependencyError(
            "fitting the latent prior needs scikit-learn: `pip install scikit-learn` (loading a saved prior does not)"
        ) from e
    if covariance == "full" and n / components <= z:
        log.warning(
            "fitting %d full %d-D covariances to %d codes (%.1f per component <= Z): reg_covar=%g keeps them "
            "positive definite but dominates the unseen directions; consider covariance='diag' (CLI: prior "
            "--covariance diag) or fewer components (--components)",
            components,
            z,
            n,
            n / components,
            reg_covar,
        )
    gm = GaussianMixture(
        n_components=int(components),
        covariance_type=covariance,
        reg_covar=float(reg_covar),
        random_state=seed,
        n_init=n_init,
        max_iter=max_iter,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported once through logging below instead
        gm.fit(x)
    if not gm.converged_:
        log.warning("the latent prior's EM did not converge in %d iterations; raise max_iter", max_iter)
    cov = gm.covariances_ if covariance == "full" else np.einsum("kz,zw->kzw", gm.covariances_, np.eye(z))
    return GaussianMixturePrior.from_parameters(gm.weights_, gm.means_, cov)
