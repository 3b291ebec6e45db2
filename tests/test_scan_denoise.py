"""The scan denoiser (`sdvae_addon/fit/denoise.py`): identity when untrained, trained it learns, the shipped one takes
noise out of a scan it never saw, files round-trip and bad files say what to do."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.errors import CheckpointError


def _toy_pairs(n: int, size: int = 48, seed: int = 0) -> list[dict]:
    """Maps of sparse 1-texel lines under white noise: what a CNN can denoise and a box filter cannot."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n):
        truth = np.zeros((size, size), np.float32)
        for _ in range(6):
            truth[rng.integers(0, size), :] = rng.uniform(-0.08, 0.08)
        noisy = truth + rng.normal(0, 0.03, truth.shape).astype(np.float32)
        mask = np.ones_like(truth, bool)
        mask[:, : size // 8] = False
        pairs.append({"extracted": noisy, "mask": mask, "truth": truth, "weight": mask, "noise_mm": 0.03})
    return pairs


def test_untrained_denoiser_is_the_identity():
    from sdvae_addon.fit.denoise import ScanDenoiser

    x = np.random.default_rng(1).normal(0, 0.05, (40, 40)).astype(np.float32)
    mask = np.random.default_rng(2).random((40, 40)) > 0.3
    y = ScanDenoiser().apply(x, mask)
    np.testing.assert_allclose(y[mask], x[mask], rtol=1e-6, atol=1e-9)  # scaled to units and back
    assert (y[~mask] == 0).all()
    with pytest.raises(ValueError, match="one"):
        ScanDenoiser().apply(x, mask[:10])


def test_training_learns_and_the_file_round_trips(tmp_path):
    import dataclasses

    from sdvae_addon.fit.denoise import TRAINED, DenoiserConfig, ScanDenoiser, TrainConfig, rmse, train_denoiser

    pairs = _toy_pairs(10)
    cfg = TrainConfig(steps=150, batch=8, patch=24, lr=3e-3, validation=2, mirror=False)
    den = train_denoiser(pairs, cfg, DenoiserConfig(channels=12, layers=4))
    v = den.meta["validation_rmse_mm"]
    assert v["extracted"] == pytest.approx(0.03, rel=0.1)  # the noise it was given
    assert v["denoised"] < 0.8 * v["extracted"]  # measured 0.57x after 150 steps
    path = den.save(tmp_path / "d.safetensors")
    back = ScanDenoiser.load(path)
    assert back.cfg == den.cfg and back.meta == den.meta
    p = pairs[-1]
    np.testing.assert_array_equal(back.apply(p["extracted"], p["mask"]), den.apply(p["extracted"], p["mask"]))
    assert rmse(back.apply(p["extracted"], p["mask"]), p["truth"], p["weight"]) < 0.8 * rmse(
        p["extracted"], p["truth"], p["weight"]
    )
    lo, hi = den.meta["extracted_rms_mm"]  # the training maps' RMS range: `suits` compares a scan's map with it
    assert 0.02 < lo < hi < 0.05
    assert den.suits(p["extracted"], p["mask"])[0]
    assert not den.suits(4 * p["extracted"], p["mask"])[0]  # far deeper detail than it learnt: left alone
    with pytest.raises(ValueError, match="none to train on"):
        train_denoiser(pairs[:2], cfg)
    # As `scan-denoiser` trains now: mirrored patches, the position channels and mirror averaging.
    mirrored = train_denoiser(pairs, dataclasses.replace(cfg, mirror=True),
                              dataclasses.replace(TRAINED, channels=12, layers=4))  # fmt: skip
    vm = mirrored.meta["validation_rmse_mm"]  # mirrored patches of horizontal lines are as learnable
    assert vm["denoised"] < 0.8 * vm["extracted"] and vm["denoised"] != v["denoised"]
    assert mirrored.meta["train"]["mirror"] is True and mirrored.cfg.positional and mirrored.cfg.mirror
    assert ScanDenoiser.load(mirrored.save(tmp_path / "m.safetensors")).cfg == mirrored.cfg


def test_mirror_averaging_makes_the_denoiser_mirror_equivariant_and_positions_are_inputs(tmp_path):
    """With `mirror`, denoising a mirrored map gives the mirrored result (a plain network does not); `positional`
    adds the |u - 0.5| and v channels, and both settings survive the file."""
    import dataclasses

    import torch

    from sdvae_addon.fit.denoise import DenoiserConfig, ScanDenoiser

    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.05, (32, 32)).astype(np.float32)
    mask = rng.random((32, 32)) > 0.2
    for positional in (False, True):
        den = ScanDenoiser(DenoiserConfig(channels=8, layers=3, positional=positional))
        torch.nn.init.normal_(den.net[-1].weight, std=0.3)  # a random, non-identity network
        plain = den.apply(x, mask)
        assert np.abs(den.apply(x[:, ::-1], mask[:, ::-1])[:, ::-1] - plain).max() > 1e-3  # not equivariant
        den.cfg = dataclasses.replace(den.cfg, mirror=True)
        y = den.apply(x, mask)
        np.testing.assert_allclose(den.apply(x[:, ::-1], mask[:, ::-1])[:, ::-1], y, atol=1e-6)
        assert np.abs(y - plain).max() > 1e-3
        chans = den.inputs(x, mask)
        assert chans.shape == (4 if positional else 2, 32, 32)
        if positional:  # |u - 0.5| * 2 across, v down; both the same in the mirror image
            np.testing.assert_allclose(chans[2, 0].numpy(), np.abs((np.arange(32) + 0.5) / 32 - 0.5) * 2, atol=1e-6)
            np.testing.assert_allclose(chans[3, :, 5].numpy(), (np.arange(32) + 0.5) / 32, atol=1e-6)
        back = ScanDenoiser.load(den.save(tmp_path / f"m{int(positional)}.safetensors"))
        assert back.cfg == den.cfg
        np.testing.assert_array_equal(back.apply(x, mask), y)


def test_a_file_that_is_not_a_denoiser_says_what_to_do(tmp_path):
    from sdvae_addon.fit.denoise import ScanDenoiser

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="scan-denoiser --out"):
        ScanDenoiser.load(bad)
    with pytest.raises(CheckpointError, match="not found: build it with `make scan-denoiser`"):
        ScanDenoiser.load(tmp_path / "none.safetensors")


def test_the_shipped_denoiser_takes_noise_out_of_an_unseen_scan(ict_model):
    """A synthetic scan of another seed than the denoiser's training scans (a person no training scan had),
    extracted on its true surface as fit-scan's last round does."""
    from sdvae_addon.corpus.generator import DetailGenerator
    from sdvae_addon.fit.denoise import SHIPPED, TRAINED, load_denoiser, rmse, simulate_pair

    if not SHIPPED.is_file():
        pytest.fail(f"{SHIPPED} is missing: `make scan-denoiser` builds it")
    den = load_denoiser()
    assert den.cfg == TRAINED, "the shipped denoiser is not what `make scan-denoiser` trains now: rerun it"
    gen = DetailGenerator(ict_model)
    pair = simulate_pair(ict_model, gen, index=0, seed=4242, noise_range=(0.035, 0.035))
    before = rmse(pair["extracted"], pair["truth"], pair["weight"])
    after = rmse(den.apply(pair["extracted"], pair["mask"]), pair["truth"], pair["weight"])
    zero = rmse(0 * pair["truth"], pair["truth"], pair["weight"])
    assert before < 0.7 * zero  # a real extraction
    assert after < 0.95 * before, (before, after)
