"""The paper's linear baselines: PCA and the bilinear (HOSVD) identity × expression model, against naive
references and on synthetic bilinear maps with known ranks; RMSE pooling and masks; typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.errors import ShapeError
from sdvae_addon.model.baselines import BilinearBaseline, PCABaseline, per_map_rmse, rmse_mm

H = W = 16
IDS, EXPS, K_ID, L_EXP = 30, 6, 3, 2  # identities, expressions, identity factors, expression factors
NOISE_MM = 0.005
TRAIN = 25  # identities fitted; the other 5 are held out


@pytest.fixture(scope="module")
def bilinear_maps() -> np.ndarray:
    """(30, 6, 16, 16) mm: mean + Σ a_ik·A_k + Σ b_el·B_l + Σ a_ik·b_el·C_kl + noise.

    Ranks: the map set spans 3 + 2 + 6 = 11 directions (PCA); the centred tensor has identity rank 3 + 1 and
    expression rank 2 + 1 (the +1: identity-independent expression offsets and vice versa).
    """
    rng = np.random.default_rng(0)
    p = H * W
    mean = rng.normal(0, 0.2, p)
    a_maps, b_maps, c_maps = (
        rng.normal(0, 0.1, (K_ID, p)),
        rng.normal(0, 0.1, (L_EXP, p)),
        rng.normal(0, 0.1, (K_ID, L_EXP, p)),
    )
    a, b = rng.normal(size=(IDS, K_ID)), rng.normal(size=(EXPS, L_EXP))
    x = (
        mean
        + (a @ a_maps)[:, None]
        + (b @ b_maps)[None]
        + np.einsum("ik,el,klp->iep", a, b, c_maps)
        + rng.normal(0, NOISE_MM, (IDS, EXPS, p))
    )
    return x.reshape(IDS, EXPS, H, W).astype(np.float32)


def projector(rows: np.ndarray) -> np.ndarray:
    """Orthogonal projector onto the span of orthonormal rows."""
    return rows.T @ rows


# ------------------------------------------------------------------------------------------------------------ PCA


def test_pca_true_rank_reconstructs_held_out_identities_to_noise(bilinear_maps):
    train, test = bilinear_maps[:TRAIN].reshape(-1, H, W), bilinear_maps[TRAIN:].reshape(-1, H, W)
    full = PCABaseline.fit(train, 11)
    one = PCABaseline.fit(train, 1)
    err_full, err_one = rmse_mm(full.reconstruct(test), test), rmse_mm(one.reconstruct(test), test)
    assert full.solver == "exact" and full.encode(test).shape == (len(test), 11)
    assert NOISE_MM * 0.9 < err_full < NOISE_MM * 1.1
    assert err_one > 20 * err_full


@pytest.mark.parametrize("n, side", [(12, 4), (40, 4)])  # Gram on the map side (N < P), on the pixel side (N > P)
def test_pca_matches_numpy_svd(n, side):
    rng = np.random.default_rng(n)
    maps = rng.normal(0, 1, (n, side, side)).astype(np.float32)
    model = PCABaseline.fit(maps, 3)
    x = maps.reshape(n, -1).astype(np.float64)
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    np.testing.assert_allclose(model.mean_mm, mean, atol=1e-6)
    np.testing.assert_allclose(model.singular_values_mm, s[:3], rtol=1e-5)
    np.testing.assert_allclose(projector(model.components.astype(np.float64)), projector(vt[:3]), atol=1e-5)
    np.testing.assert_allclose(model.components @ model.components.T, np.eye(3), atol=1e-5)
    naive = mean + (x - mean) @ vt[:3].T @ vt[:3]
    np.testing.assert_allclose(model.reconstruct(maps).reshape(n, -1), naive, atol=1e-5)
    codes = model.encode(maps)
    np.testing.assert_allclose(np.abs(codes), np.abs((x - mean) @ vt[:3].T), atol=1e-5)  # equal up to sign


def test_pca_randomized_solver_equals_exact_on_low_rank_data(bilinear_maps):
    maps = bilinear_maps.reshape(-1, H, W)
    exact = PCABaseline.fit(maps, 11, solver="exact")
    rand = PCABaseline.fit(maps, 11, solver="randomized", seed=3)
    assert rand.solver == "randomized"
    np.testing.assert_allclose(rand.singular_values_mm, exact.singular_values_mm, rtol=1e-4)
    np.testing.assert_allclose(projector(rand.components), projector(exact.components), atol=1e-4)
    again = PCABaseline.fit(maps, 11, solver="randomized", seed=3)
    np.testing.assert_array_equal(again.components, rand.components)  # seeded: reproducible


def test_pca_mask_predicts_zero_outside_and_ignores_outside_values(bilinear_maps):
    mask = np.zeros((H, W), bool)
    mask[3:13, 2:14] = True
    train, test = bilinear_maps[:TRAIN].reshape(-1, H, W).copy(), bilinear_maps[TRAIN:].reshape(-1, H, W).copy()
    clean = PCABaseline.fit(np.where(mask, train, 0), 11, mask=mask)
    train[:, ~mask] = np.nan  # outside the mask values are never read
    test[:, ~mask] = 1e3
    model = PCABaseline.fit(train, 11, mask=mask)
    assert model.components.shape == (11, mask.sum())
    np.testing.assert_array_equal(model.components, clean.components)
    pred = model.reconstruct(test)
    assert np.all(pred[:, ~mask] == 0)
    assert NOISE_MM * 0.9 < rmse_mm(pred, test, mask) < NOISE_MM * 1.1
    assert rmse_mm(pred, test) > 100  # the unmasked RMSE sees the 1e3 outside


# ------------------------------------------------------------------------------------------------------- bilinear


def test_bilinear_true_ranks_reconstruct_held_out_identities_and_beat_pca(bilinear_maps):
    train, test = bilinear_maps[:TRAIN], bilinear_maps[TRAIN:]
    model = BilinearBaseline.fit(train, K_ID + 1, L_EXP + 1)
    assert model.latent == 4 and model.core.shape == (4, 3, H * W)
    expressions = np.arange(EXPS)
    joint = rmse_mm(model.reconstruct(test, expressions), test)
    single_maps, single_exps = test.reshape(-1, H, W), np.tile(expressions, len(test))
    single = rmse_mm(model.reconstruct_each(single_maps, single_exps), single_maps)
    pca = PCABaseline.fit(train.reshape(-1, H, W), 4)  # the same identity latent size
    pca_err = rmse_mm(pca.reconstruct(single_maps), single_maps)
    assert joint < 1.15 * NOISE_MM and single < 1.15 * NOISE_MM
    assert pca_err > 20 * single
    one_less = BilinearBaseline.fit(train, K_ID, L_EXP + 1)  # one identity direction short
    assert rmse_mm(one_less.reconstruct(test, expressions), test) > 20 * joint
    # expression_rank defaults to min(E, 20) = 6: no expression truncation, still near the noise
    assert BilinearBaseline.fit(train, 4).core.shape[1] == EXPS


def test_bilinear_hosvd_matches_numpy_svd_of_unfoldings(bilinear_maps):
    x = bilinear_maps[:TRAIN].reshape(TRAIN, EXPS, -1).astype(np.float64)
    model = BilinearBaseline.fit(bilinear_maps[:TRAIN], 4, 3)
    mean = x.mean(axis=(0, 1))
    d = x - mean
    u_id = np.linalg.svd(d.reshape(TRAIN, -1), full_matrices=False)[0][:, :4]
    u_exp = np.linalg.svd(d.transpose(1, 0, 2).reshape(EXPS, -1), full_matrices=False)[0][:, :3]
    np.testing.assert_allclose(projector(model.identity_basis.T), projector(u_id.T), atol=1e-6)
    np.testing.assert_allclose(projector(model.expression_basis.T), projector(u_exp.T), atol=1e-6)
    # Tucker reconstruction D ×₁ U_id·U_idᵀ ×₂ U_exp·U_expᵀ, loop over identities and expressions
    naive = np.empty_like(x)
    p_id, p_exp = u_id @ u_id.T, u_exp @ u_exp.T
    for i in range(TRAIN):
        for e in range(EXPS):
            naive[i, e] = mean + sum(p_id[i, j] * p_exp[e, f] * d[j, f] for j in range(TRAIN) for f in range(EXPS))
    w_id = np.repeat(model.identity_basis, EXPS, axis=0)
    w_exp = np.tile(model.expression_basis, (TRAIN, 1))
    np.testing.assert_allclose(model.decode(w_id, w_exp).reshape(x.shape), naive, atol=2e-5)


def test_fit_identity_matches_naive_least_squares(bilinear_maps):
    model = BilinearBaseline.fit(bilinear_maps[:TRAIN], 4, 3)
    exps = np.array([0, 2, 5])
    maps = bilinear_maps[TRAIN, exps]
    # Naive: stack per-map design matrices M_eᵀ (P, R_id) built by loops, solve with lstsq.
    core = model.core.astype(np.float64)
    rows, rhs = [], []
    for m, e in zip(maps, exps, strict=True):
        design = np.zeros((H * W, 4))
        for a in range(4):
            for b in range(3):
                design[:, a] += model.expression_basis[e, b] * core[a, b]
        rows.append(design)
        rhs.append(m.ravel() - model.mean_mm)
    naive = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    np.testing.assert_allclose(model.fit_identity(maps, exps), naive, rtol=1e-4, atol=1e-6)
    # one map alone: reconstruct_single = decode of the one-map least-squares weights
    w1 = np.linalg.lstsq(rows[1], rhs[1], rcond=None)[0]
    expected = model.decode(w1[None], model.expression_weights([2]))[0]
    np.testing.assert_allclose(model.reconstruct_single(maps[1], 2), expected, atol=1e-5)
    # reconstruct with per-identity expression indices equals the shared (K,) form
    held = bilinear_maps[TRAIN:, exps]
    np.testing.assert_allclose(
        model.reconstruct(held, np.tile(exps, (len(held), 1))), model.reconstruct(held, exps), atol=1e-6
    )


def test_bilinear_mask_predicts_zero_outside(bilinear_maps):
    mask = np.zeros((H, W), bool)
    mask[2:12, 4:15] = True
    train = bilinear_maps[:TRAIN].copy()
    train[..., ~mask] = np.nan
    model = BilinearBaseline.fit(train, 4, 3, mask=mask)
    test = bilinear_maps[TRAIN:]
    pred = model.reconstruct(test, np.arange(EXPS))
    assert np.all(pred[..., ~mask] == 0)
    assert rmse_mm(pred, test, mask) < 1.15 * NOISE_MM


# ------------------------------------------------------------------------------------------------------------ RMSE


def test_rmse_pools_pixels_of_all_maps():
    target = np.zeros((2, 4, 4), np.float32)
    target[0] = 2.0
    pred = np.zeros_like(target)
    np.testing.assert_allclose(per_map_rmse(pred, target), [2.0, 0.0])
    assert rmse_mm(pred, target) == pytest.approx(np.sqrt(2.0))  # sqrt((4 + 0) / 2), not mean(2, 0) = 1
    mask = np.zeros((4, 4), bool)
    mask[:, :2] = True
    target[1, :, 2:] = np.nan  # outside the mask: ignored
    target[1, :, :2] = 1.0
    assert rmse_mm(pred, target, mask) == pytest.approx(np.sqrt((4 + 1) / 2))
    assert per_map_rmse(pred[0], target[0]).shape == ()


# ---------------------------------------------------------------------------------------------------------- errors


def test_errors_are_typed_and_say_what_to_do(bilinear_maps):
    maps = bilinear_maps[:TRAIN].reshape(-1, H, W)
    with pytest.raises(ShapeError, match=r"must be \(N, H, W\) in mm, got shape \(16, 16\)"):
        PCABaseline.fit(maps[0], 2)
    bad = maps.copy()
    bad[7, 3, 3] = np.nan
    with pytest.raises(ShapeError, match="map 7 has NaN or infinite pixels"):
        PCABaseline.fit(bad, 2)
    with pytest.raises(ShapeError, match=r"latent 150 is outside 1..149: 150 maps of 256 pixels allow at most"):
        PCABaseline.fit(maps, 150)
    with pytest.raises(ShapeError, match="latent must be an integer"):
        PCABaseline.fit(maps, 2.5)
    with pytest.raises(ShapeError, match=r"mask must be an \(H, W\) = \(16, 16\) bool array"):
        PCABaseline.fit(maps, 2, mask=np.ones((8, 8), bool))
    with pytest.raises(ShapeError, match="mask selects no pixel"):
        PCABaseline.fit(maps, 2, mask=np.zeros((H, W), bool))
    pca = PCABaseline.fit(maps, 2)
    with pytest.raises(ShapeError, match="maps are 8x8 .HxW., the model was fitted on 16x16"):
        pca.encode(np.zeros((1, 8, 8), np.float32))
    with pytest.raises(ShapeError, match=r"codes must be \(N, Z\) = \(N, 2\)"):
        pca.decode(np.zeros((1, 3)))

    with pytest.raises(ShapeError, match=r"must be \(I, E, H, W\)"):
        BilinearBaseline.fit(maps, 2)
    with pytest.raises(ShapeError, match="identity_rank 26 is outside 1..25: 25 identities"):
        BilinearBaseline.fit(bilinear_maps[:TRAIN], 26)
    with pytest.raises(ShapeError, match="expression_rank 7 is outside 1..6"):
        BilinearBaseline.fit(bilinear_maps[:TRAIN], 4, 7)
    bad4 = bilinear_maps[:TRAIN].copy()
    bad4[3, 4, 0, 0] = np.inf
    with pytest.raises(ShapeError, match="identity 3, expression 4 has NaN or infinite"):
        BilinearBaseline.fit(bad4, 4)
    model = BilinearBaseline.fit(bilinear_maps[:TRAIN], 4, 3)
    held = bilinear_maps[TRAIN]
    with pytest.raises(ShapeError, match="expression index 6 is outside 0..5"):
        model.fit_identity(held[:2], [0, 6])
    with pytest.raises(ShapeError, match=r"expression_indices must be 2 integers .one per map., got float64"):
        model.fit_identity(held[:2], [0.0, 1.0])
    with pytest.raises(ShapeError, match=r"expression_indices must be \(K,\) = \(6,\) or \(I', K\)"):
        model.reconstruct(bilinear_maps[TRAIN:], np.arange(3))
    with pytest.raises(ShapeError, match=r"decode needs identity_weights \(N, 4\) and expression_weights \(N, 3\)"):
        model.decode(np.zeros((2, 4)), np.zeros((2, 2)))
    with pytest.raises(ShapeError, match=r"pred and target must be real \(\.\.\., H, W\) maps of the same shape"):
        rmse_mm(np.zeros((2, 4, 4)), np.zeros((2, 4, 5)))
    with pytest.raises(ShapeError, match="NaN or infinite"):
        rmse_mm(np.zeros((2, 4, 4)), np.full((2, 4, 4), np.nan))
