"""The decoder's local output stage (`model.refine`): identity until fitted, the per-block least squares recovers a
known stage, the fit lowers the reconstruction error it is fitted on, files keep it in full precision, and ONNX
decodes it as torch does."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.errors import ShapeError

torch = pytest.importorskip("torch")

from sdvae_addon.model import checkpoint  # noqa: E402
from sdvae_addon.model import refine as rf  # noqa: E402
from sdvae_addon.model.edit_head import upsample  # noqa: E402
from sdvae_addon.model.net import (  # noqa: E402
    SDVAE,
    ModelConfig,
    refine_apply,
    refine_feature_count,
    refine_features,
    refine_weight_map,
)

TINY = ModelConfig(size=32, latent=8)


def _net(cfg=TINY, seed=0):
    torch.manual_seed(seed)
    net = SDVAE(cfg).eval()
    with torch.no_grad():  # a decoder whose output varies across the map (the default init is nearly flat)
        net.decoder.out.weight.normal_(0, 0.5)
    return net


def _codes(b, rng, cfg=TINY):
    return (
        torch.from_numpy(rng.standard_normal((b, cfg.latent)).astype(np.float32)),
        torch.from_numpy(rng.uniform(0, 1, (b, cfg.expressions)).astype(np.float32)),
        torch.from_numpy(rng.uniform(-1, 1, b).astype(np.float32)),
    )


def test_config_round_trip_and_checks():
    assert "refine_radius" not in TINY.to_dict()  # earlier files' configurations unchanged
    cfg = ModelConfig(size=32, latent=8, refine_radius=2, refine_blocks=4)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ShapeError, match="divide"):
        ModelConfig(size=32, refine_radius=1, refine_blocks=5)
    with pytest.raises(ShapeError, match="radius"):
        ModelConfig(size=32, refine_radius=7)


def test_unfitted_stage_is_the_identity():
    net = _net()
    staged = rf.with_stage(net, radius=2, blocks=4)
    z, c, a = _codes(3, np.random.default_rng(1))
    with torch.no_grad():
        want, got = net.decode(z, c, a), staged.decode(z, c, a)
        raw = staged.decoder(z, c, a, refine=False)
    assert float(want.abs().max()) > 1e-3
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-7)
    np.testing.assert_array_equal(raw.numpy(), want.numpy())


def test_features_and_weight_interpolation():
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.standard_normal((2, 1, 16, 16)).astype(np.float32))
    f = refine_features(x, 1)
    assert f.shape == (2, refine_feature_count(1), 16, 16)
    # tap (dy, dx) = (0, 2) of radius 1 reads x one row up and one column right; zero past the border
    np.testing.assert_array_equal(f[:, 2, 1:, :-1].numpy(), x[:, 0, :-1, 1:].numpy())
    assert float(f[:, 2, 0].abs().max()) == 0.0
    np.testing.assert_array_equal(f[:, 4].numpy(), x[:, 0].numpy())  # the centre
    np.testing.assert_allclose(f[:, 9].numpy(), (x * x.abs())[:, 0].numpy())
    # weights bilinear between block centres, as the edit head's `upsample`
    w = rng.standard_normal((refine_feature_count(1), 4, 4)).astype(np.float32)
    want = np.einsum("bfhw,hwf->bhw", f.numpy(), upsample(w.transpose(1, 2, 0), 4))
    got = refine_apply(x, torch.from_numpy(w), 1)[:, 0].numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    stacked = (f * refine_weight_map(torch.from_numpy(w), 16)).sum(1)  # the accumulation = the stacked sum
    np.testing.assert_allclose(got, stacked.numpy(), atol=1e-5)


def test_block_least_squares_recovers_a_known_stage():
    rng = np.random.default_rng(3)
    r, n, size = 1, 4, 32
    nf = refine_feature_count(r)
    true = rng.normal(0, 0.3, (nf, n, n)).astype(np.float32)
    x = torch.from_numpy(rng.normal(0, 0.1, (12, 1, size, size)).astype(np.float32))
    f = refine_features(x, r).numpy()
    per_texel = np.repeat(np.repeat(true, size // n, 1), size // n, 2)  # the weights nearest-block, as fitted
    y = np.einsum("bfhw,fhw->bhw", f, per_texel)
    mask = np.ones((size, size), bool)
    mask[:3] = False  # texels outside the mask do not count
    y_out = y.copy()
    y_out[:, :3] += 5.0
    system = rf.BlockSystem.empty(nf, n)
    system.add(f, y_out, mask)
    np.testing.assert_allclose(system.solve(ridge=1e-9), true, atol=2e-4)
    # a strong ridge pulls every block to the pooled solution
    strong = system.solve(ridge=1e9)
    assert np.abs(strong - strong[:, :1, :1]).max() < 1e-3


def test_fit_lowers_the_error_it_is_fitted_on_and_survives_a_file(tmp_path):
    rng = np.random.default_rng(4)
    net = rf.with_stage(_net(), radius=1, blocks=4)
    z, c, a = _codes(24, rng)
    with torch.no_grad():
        raw = net.decoder(z, c, a, refine=False)[:, 0].numpy()
    # maps the decoder reconstructs blurred and too shallow: the truth is 1.6x its sharpened reconstruction
    sharp = raw + 0.8 * (raw - np.stack([np.pad(m, 1, mode="edge")[1:-1, 2:] for m in raw]))
    maps = (1.6 * sharp).astype(np.float32)
    codes, ages = c.numpy(), (a.numpy() + 1) / 2 * 64 + 16
    mask = np.ones((32, 32), bool)
    before = rf.score(net, [(maps, codes, ages)], mask)
    assert before["ratio"] == pytest.approx(1.0, abs=1e-6)  # the identity until fitted
    weights, stats = rf.fit_refine(net, [(maps, codes, ages)], mask)
    assert stats["maps"] == 24 and weights.shape == (refine_feature_count(1), 4, 4)
    after = rf.score(net, [(maps, codes, ages)], mask)
    assert after["rmse_without_mm"] == pytest.approx(stats["fit_rmse_before_mm"], rel=1e-5)
    assert after["ratio"] < 0.9  # (the maps' own codes decode to other maps than those they were made from)
    # with one block the stage applied is the one fitted: least squares, so any other weights do worse
    one = rf.with_stage(net, radius=1, blocks=1)
    w1, _ = rf.fit_refine(one, [(maps, codes, ages)], mask, ridge=0.0)
    best = rf.score(one, [(maps, codes, ages)], mask)["rmse_with_mm"]
    for k in range(0, refine_feature_count(1), 3):
        for step in (-1e-2, 1e-2):
            with torch.no_grad():
                one.decoder.refine_weights.copy_(torch.from_numpy(w1))
                one.decoder.refine_weights[k] += step
            assert rf.score(one, [(maps, codes, ages)], mask)["rmse_with_mm"] > best
    path = checkpoint.save(tmp_path / "r.safetensors", net, half=True)
    back = checkpoint.load(path)
    assert back.config.refine_radius == 1
    np.testing.assert_array_equal(back.model.decoder.refine_weights.numpy(), weights)  # float32 in a half file
    with pytest.raises(ShapeError, match="no output stage"):
        rf.fit_refine(_net(), [(maps, codes, ages)], mask)


def test_onnx_decodes_the_stage_as_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    from sdvae_addon.model.onnx_decode import OrtDecoder, export_onnx

    rng = np.random.default_rng(5)
    net = rf.with_stage(_net(), radius=2, blocks=4)
    with torch.no_grad():
        net.decoder.refine_weights.add_(torch.from_numpy(rng.normal(0, 0.2, (refine_feature_count(2), 4, 4))))
    z, c, a = _codes(2, rng)
    with torch.no_grad():
        want = net.decode(z, c, a)[:, 0].numpy()
    dec = OrtDecoder(export_onnx(net, tmp_path / "d.onnx"))
    got = dec.decode(z.numpy(), c.numpy(), a.numpy())
    assert float(np.abs(want - np.asarray(got).reshape(want.shape)).max()) < 1e-5


def test_fitted_map_has_the_stage_where_measured_only():
    from sdvae_addon.fit.detail_fit import blend_measured

    staged, raw = np.full((32, 32), 2.0, np.float32), np.zeros((32, 32), np.float32)
    mask = np.zeros((32, 32), bool)
    mask[:, :16] = True
    out = blend_measured(staged, raw, mask)
    np.testing.assert_allclose(out[:, :9], 2.0, atol=1e-3)  # measured, away from the border: the staged map
    np.testing.assert_allclose(out[:, 23:], 0.0, atol=1e-3)  # the hole, away from the border: the unstaged one
    assert np.all(out[:, 15] >= 1.0) and np.all(out[:, 16] <= 1.0) and np.all(np.diff(out[0]) <= 0)
