"""The latent prior: fitting recovers a known mixture, log_prob matches sklearn (numpy and torch, gradients
included), sampling reproduces the mixture's moments, and the prior survives a safetensors round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from scipy.optimize import linear_sum_assignment
from sklearn.mixture import GaussianMixture

from sdvae_addon.errors import CheckpointError, ShapeError
from sdvae_addon.model.prior import GaussianMixturePrior, fit_gmm

Z = 6
TRUE_WEIGHTS = np.array([0.5, 0.3, 0.2])
TRUE_MEANS = np.array(
    [
        [3.0, 0.0, 0.0, 1.0, -1.0, 0.0],
        [-2.0, 2.5, 0.0, 0.0, 1.0, 0.5],
        [0.0, -2.5, 2.5, -1.0, 0.0, -0.5],
    ]
)


def _spd(rng: np.random.Generator, z: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(z, z))
    return scale * (a @ a.T / z + 0.5 * np.eye(z))


@pytest.fixture(scope="module")
def truth() -> GaussianMixturePrior:
    rng = np.random.default_rng(1)
    covs = np.stack([_spd(rng, Z, 0.3) for _ in range(3)])
    return GaussianMixturePrior.from_parameters(TRUE_WEIGHTS, TRUE_MEANS, covs)


@pytest.fixture(scope="module")
def codes(truth) -> np.ndarray:
    return truth.sample(3000, seed=2).astype(np.float64)


@pytest.fixture(scope="module")
def fitted(codes) -> GaussianMixturePrior:
    return fit_gmm(codes, components=3, seed=0)


def _match(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Index of the estimated component matched to each true one (Hungarian on mean distances)."""
    cost = np.linalg.norm(true[:, None, :] - estimated[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    return cols[np.argsort(rows)]


# ------------------------------------------------------------------------------------------------------ fitting
def test_fit_recovers_the_mixture(fitted):
    order = _match(fitted.means, TRUE_MEANS)
    err = np.linalg.norm(fitted.means[order] - TRUE_MEANS, axis=1)
    assert err.max() < 0.15, err
    np.testing.assert_allclose(fitted.weights[order], TRUE_WEIGHTS, atol=0.03)
    assert fitted.covariances.shape == (3, Z, Z) and fitted.precision_cholesky.shape == (3, Z, Z)
    assert fitted.components == 3 and fitted.latent == Z


def test_fit_is_deterministic_for_a_seed(codes, fitted):
    again = fit_gmm(codes, components=3, seed=0)
    np.testing.assert_array_equal(again.means, fitted.means)


def test_diag_fit_stores_full_diagonal_covariances(codes):
    prior = fit_gmm(codes, components=3, covariance="diag", seed=0)
    assert prior.covariances.shape == (3, Z, Z)
    off = prior.covariances * (1 - np.eye(Z))
    assert np.abs(off).max() == 0.0
    assert (np.diagonal(prior.covariances, axis1=1, axis2=2) > 0).all()


def test_full_fit_with_few_codes_per_component_is_regularised(caplog):
    codes = np.random.default_rng(3).normal(size=(10, 8))  # 5 codes per component in 8-D: singular
    with caplog.at_level("WARNING", logger="sdvae_addon.model.prior"):
        prior = fit_gmm(codes, components=2, seed=0, reg_covar=1e-3)
    assert "reg_covar" in caplog.text
    assert np.linalg.eigvalsh(prior.covariances).min() >= 1e-3 * 0.999
    assert np.isfinite(prior.log_prob(codes)).all()


# ------------------------------------------------------------------------------------------------------ density
@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_log_prob_matches_sklearn(codes, covariance):
    prior = fit_gmm(codes, components=3, covariance=covariance, seed=0)
    gm = GaussianMixture(3, covariance_type=covariance, reg_covar=1e-4, random_state=0).fit(codes)
    np.testing.assert_allclose(prior.means, gm.means_, rtol=0, atol=0)
    # Inliers, and far-away points where the log-sum-exp must not underflow.
    x = np.concatenate([codes[:200], 10.0 * codes[:50]])
    expected = gm.score_samples(x)
    np.testing.assert_allclose(prior.log_prob(x), expected, rtol=1e-6)
    got = prior.log_prob(torch.from_numpy(x))
    assert got.dtype == torch.float64
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)


def test_log_prob_keeps_batch_shape(fitted, codes):
    x = codes[:24].reshape(2, 3, 4, Z)
    flat = fitted.log_prob(codes[:24])
    assert fitted.log_prob(x).shape == (2, 3, 4)
    np.testing.assert_array_equal(fitted.log_prob(x).reshape(-1), flat)
    single = fitted.log_prob(codes[0])
    assert np.shape(single) == () and single == pytest.approx(flat[0], rel=1e-12)
    assert fitted.log_prob(torch.from_numpy(x)).shape == (2, 3, 4)


def test_single_gaussian_matches_closed_form_and_analytic_gradient():
    rng = np.random.default_rng(4)
    mu, cov = rng.normal(size=(1, Z)), _spd(rng, Z, 0.7)[None]
    prior = GaussianMixturePrior.from_parameters([1.0], mu, cov)
    z = rng.normal(size=(5, Z))
    diff = z - mu[0]
    sol = np.linalg.solve(cov[0], diff.T).T  # cov^-1 (z - mu)
    logdet = np.linalg.slogdet(cov[0])[1]
    expected = -0.5 * (Z * np.log(2 * np.pi) + logdet + (diff * sol).sum(axis=1))
    np.testing.assert_allclose(prior.log_prob(z), expected, rtol=1e-12)

    zt = torch.tensor(z, requires_grad=True)
    prior.log_prob(zt).sum().backward()
    torch.testing.assert_close(zt.grad, torch.from_numpy(-sol), rtol=1e-10, atol=1e-12)


def test_mixture_gradient_passes_gradcheck(truth):
    z = torch.randn(4, Z, dtype=torch.float64, generator=torch.Generator().manual_seed(5)) + 1.0
    z.requires_grad_(True)
    assert torch.autograd.gradcheck(truth.log_prob, (z,))


def test_torch_path_keeps_dtype_and_caches_buffers_per_dtype(codes):
    prior = fit_gmm(codes[:600], components=3, seed=0)
    x64 = torch.from_numpy(codes[:32])
    x32 = x64.float()
    out32 = prior.log_prob(x32)
    assert out32.dtype == torch.float32 and out32.device == x32.device
    torch.testing.assert_close(out32.double(), prior.log_prob(x64), rtol=1e-5, atol=1e-4)
    prior.log_prob(x32)
    assert set(prior._torch_cache) == {(x32.device, torch.float32), (x64.device, torch.float64)}


# ----------------------------------------------------------------------------------------------------- sampling
def test_sample_is_deterministic_and_matches_the_moments(truth):
    a = truth.sample(20000, seed=7)
    assert a.shape == (20000, Z) and a.dtype == np.float32
    np.testing.assert_array_equal(a, truth.sample(20000, seed=7))
    assert not np.array_equal(a[:10], truth.sample(10, seed=8))

    w, mu, cov = truth.weights, truth.means, truth.covariances
    mean = w @ mu
    second = np.einsum("k,kij->ij", w, cov + mu[:, :, None] * mu[:, None, :])
    mix_cov = second - np.outer(mean, mean)
    # Standard errors at n = 20000: about 0.015 for the mean, 0.05 for covariance entries (variances up to ~5).
    np.testing.assert_allclose(a.mean(axis=0), mean, atol=0.05)
    np.testing.assert_allclose(np.cov(a.astype(np.float64), rowvar=False), mix_cov, atol=0.15)
    assert truth.sample(0, seed=0).shape == (0, Z)


# ------------------------------------------------------------------------------------------------------ storage
def test_safetensors_round_trip(fitted, codes, tmp_path):
    path = tmp_path / "ckpt.safetensors"
    tensors = {"model.w": np.ones((2, 2), np.float32), **fitted.to_tensors()}
    assert {k: v.dtype for k, v in fitted.to_tensors().items()} == {
        "prior.weights": np.float32,
        "prior.means": np.float32,
        "prior.covariances": np.float32,
    }
    save_file(tensors, str(path))
    loaded = GaussianMixturePrior.from_tensors(load_file(str(path)))
    x = codes[:100]
    np.testing.assert_allclose(loaded.log_prob(x), fitted.log_prob(x), rtol=1e-5)  # float32 storage
    # The loaded prior is exactly float32-representable: saving it again changes nothing.
    save_file(loaded.to_tensors(prefix="p2."), str(tmp_path / "again.safetensors"))
    again = GaussianMixturePrior.from_tensors(load_file(str(tmp_path / "again.safetensors")), prefix="p2.")
    np.testing.assert_array_equal(again.log_prob(x), loaded.log_prob(x))
    # float64 storage is exact.
    save_file(fitted.to_tensors(dtype=np.float64), str(tmp_path / "f64.safetensors"))
    exact = GaussianMixturePrior.from_tensors(load_file(str(tmp_path / "f64.safetensors")))
    np.testing.assert_array_equal(exact.log_prob(x), fitted.log_prob(x))


def test_prior_arrays_are_read_only(fitted):
    with pytest.raises(ValueError, match="read-only"):
        fitted.means[0, 0] = 1.0


# ------------------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("codes", "kwargs", "match"),
    [
        (np.zeros(10), {}, "expected 2-D"),
        (np.zeros((5, 3)), {"components": 8}, "need at least N >= components"),
        (np.full((20, 3), np.nan), {"components": 2}, "NaN or inf"),
        (np.zeros((20, 3)), {"covariance": "spherical"}, "not supported"),
        (np.zeros((20, 3)), {"components": 0}, "positive integer"),
    ],
)
def test_fit_rejects_bad_input(codes, kwargs, match):
    with pytest.raises(ShapeError, match=match):
        fit_gmm(codes, **kwargs)


def test_log_prob_and_sample_reject_bad_input(truth):
    with pytest.raises(ShapeError, match=r"expected \(\.\.\., 6\)"):
        truth.log_prob(np.zeros((3, 5)))
    with pytest.raises(ShapeError, match=r"expected \(\.\.\., 6\)"):
        truth.log_prob(torch.zeros(3, 5))
    with pytest.raises(ShapeError, match="non-finite"):
        truth.log_prob(np.full(Z, np.nan))
    with pytest.raises(ShapeError, match="floating tensor"):
        truth.log_prob(torch.zeros(3, Z, dtype=torch.int64))
    with pytest.raises(ShapeError, match="non-negative integer"):
        truth.sample(-1, seed=0)


def _corrupt(truth, **changes) -> dict:
    t = truth.to_tensors()
    for k, v in changes.items():
        if v is None:
            del t["prior." + k]
        else:
            t["prior." + k] = v
    return t


def test_from_tensors_rejects_bad_checkpoints(truth):
    cov = truth.covariances.astype(np.float32)
    not_pd = cov.copy()
    not_pd[1] = -np.eye(Z)
    asym = cov.copy()
    asym[0, 0, 1] += 1.0
    nan = cov.copy()
    nan[2, 3, 3] = np.nan
    cases = [
        ({"covariances": None}, r"missing \['prior.covariances'\]"),
        ({"means": truth.means[:2].astype(np.float32)}, r"means have shape \(2, 6\), expected \(K, Z\) = \(3, Z\)"),
        ({"covariances": cov[:2]}, r"covariances have shape \(2, 6, 6\), expected"),
        ({"weights": np.array([0.5, 0.3, 0.1], np.float32)}, "sum to 0.9, expected 1 within 0.0001"),
        ({"weights": np.array([1.2, -0.2, 0.0], np.float32)}, "must be positive"),
        ({"covariances": not_pd}, "not positive definite"),
        ({"covariances": asym}, "not symmetric"),
        ({"covariances": nan}, "non-finite"),
    ]
    for changes, match in cases:
        with pytest.raises(CheckpointError, match=match):
            GaussianMixturePrior.from_tensors(_corrupt(truth, **changes))
    with pytest.raises(CheckpointError, match="refit the prior with fit_gmm"):
        GaussianMixturePrior.from_tensors(truth.to_tensors(), prefix="other.")


def test_from_parameters_rejects_a_non_mixture():
    with pytest.raises(ShapeError, match="not positive definite"):
        GaussianMixturePrior.from_parameters([1.0], np.zeros((1, 2)), np.zeros((1, 2, 2)))
