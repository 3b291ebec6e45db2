"""The SDVAE networks and training on tiny configurations: learning, gradient reversal, discriminators,
checkpoints (round trip, resume, bad files) and two-process DistributedDataParallel."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sdvae_addon.errors import CheckpointError, ShapeError  # noqa: E402
from sdvae_addon.model import checkpoint  # noqa: E402
from sdvae_addon.model.net import SDVAE, Discriminator, ModelConfig, grad_reverse, normalise_age  # noqa: E402
from sdvae_addon.model.train import TrainConfig, batch_indices, train  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TINY = ModelConfig(size=32, latent=8)


@pytest.fixture(scope="module")
def tiny_corpus(ict_model, tmp_path_factory):
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("tiny") / "corpus"
    synthesize(out, SynthConfig(identities=10, seed=3, size=32, workers=1, misalign_px=0.0))
    return out


def test_config_and_parameter_count():
    net = SDVAE(ModelConfig())
    assert 4e6 < net.parameter_count() < 9e6  # the paper's network has 7.7 M
    assert ModelConfig(size=32).channels == (8, 16, 32)  # fewer levels for small maps
    cfg = ModelConfig(size=64, latent=16)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ShapeError, match="power of two"):
        ModelConfig(size=100)
    with pytest.raises(ShapeError, match="unknown model settings"):
        ModelConfig.from_dict({"size": 32, "wings": 2})
    assert normalise_age(16.0) == -1.0 and normalise_age(68.0) == 1.0 and normalise_age(94.0) == 2.0


def test_shapes_and_bad_input():
    net = SDVAE(TINY)
    mu, logvar = net.encode(torch.zeros(2, 32, 32))
    assert mu.shape == logvar.shape == (2, 8)
    out = net.decode(mu, torch.zeros(2, 53), torch.zeros(2))
    assert out.shape == (2, 1, 32, 32)
    with pytest.raises(ShapeError, match="maps must be 32x32"):
        net.encode(torch.zeros(1, 1, 64, 64))
    with pytest.raises(ShapeError, match="53 entries"):
        net.decode(mu, torch.zeros(2, 52), torch.zeros(2))


def test_gradient_reversal_flips_gradients_numerically():
    torch.manual_seed(0)
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    w = torch.randn(5, 3, dtype=torch.float64)

    def f(t):
        return (torch.sin(t) * w).sum()

    y = grad_reverse(x, 0.7)
    torch.testing.assert_close(y, x)  # identity forward
    f(y).backward()
    # Finite differences of the forward pass, element by element: the reversed gradient is -λ times them.
    eps = 1e-6
    fd = torch.zeros_like(x)
    with torch.no_grad():
        for i in range(5):
            for j in range(3):
                d = torch.zeros_like(x)
                d[i, j] = eps
                fd[i, j] = (f(x + d) - f(x - d)) / (2 * eps)
    torch.testing.assert_close(x.grad, -0.7 * fd, rtol=1e-6, atol=1e-8)


def _train_discriminator(z, code, steps=300):
    disc = Discriminator(z.shape[1], code.shape[1], 64)
    opt = torch.optim.Adam(disc.parameters(), 1e-2)
    n = len(z)
    for _ in range(steps):
        perm = torch.randperm(n)
        logits = torch.cat([disc(z, code), disc(z, code[perm])])
        labels = torch.cat([torch.ones(n), torch.zeros(n)])
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return disc


def _accuracy(disc, z, code):
    with torch.no_grad():
        coupled = (disc(z, code) > 0).float().mean()
        independent = (disc(z, code[torch.randperm(len(z))]) < 0).float().mean()
    return float((coupled + independent) / 2)


def test_discriminator_tells_coupled_from_permuted():
    torch.manual_seed(0)
    mix = torch.randn(3, 5)
    z = torch.randn(512, 8)
    disc = _train_discriminator(z, torch.tanh(z[:, :3] @ mix))  # codes that depend on z: coupled data
    z_test = torch.randn(512, 8)
    assert _accuracy(disc, z_test, torch.tanh(z_test[:, :3] @ mix)) > 0.85
    # When codes do not depend on z, nothing can be learnt: held-out accuracy stays at chance.
    disc = _train_discriminator(z, torch.tanh(torch.randn(512, 3) @ mix))
    assert abs(_accuracy(disc, z_test, torch.tanh(torch.randn(512, 3) @ mix)) - 0.5) < 0.1


def test_batches_are_a_function_of_the_step():
    a = batch_indices(7, 100, 12, 1, 0, seed=3)
    np.testing.assert_array_equal(a, batch_indices(7, 100, 12, 1, 0, seed=3))
    whole = np.concatenate([batch_indices(s, 100, 10, 1, 0, 3) for s in range(10)])
    assert sorted(whole) == list(range(100))  # one epoch visits every map once
    r0, r1 = batch_indices(2, 100, 5, 2, 0, 3), batch_indices(2, 100, 5, 2, 1, 3)
    assert not set(r0) & set(r1)  # ranks share out a global batch


def test_training_lowers_the_loss(tiny_corpus, tmp_path):
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.model.train import losses

    corpus = Corpus(tiny_corpus)
    rows = corpus.indices("train")[:8]
    maps = torch.from_numpy(corpus.maps(rows)).float()[:, None]
    codes = torch.from_numpy(corpus.code[rows]).float()
    ages = torch.from_numpy(normalise_age(corpus.age[rows].astype(np.float32)))
    torch.manual_seed(0)
    net = SDVAE(TINY)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    cfg = TrainConfig(bf16=False)

    def batch_loss(step):
        return losses(net, maps, codes, ages, step, cfg, torch.Generator().manual_seed(0))

    before = float(batch_loss(0)[1]["rec"])
    for step in range(40):
        loss, _ = batch_loss(step)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = float(batch_loss(0)[1]["rec"])
    assert after < 0.5 * before, (before, after)

    # The training loop runs end to end: statistics, annealed reversal factor, checkpoint and curves.
    cfg = TrainConfig(steps=12, batch=4, val_every=12, ckpt_every=12, bf16=True, anneal_steps=6)
    out = list(train(tiny_corpus, tmp_path / "run", TINY, cfg))
    assert len(out) == 12 and out[-1]["lambda"] > 8.5 and {"d_exp", "d_age", "kl"} <= set(out[-1])
    assert out[-1]["val_rmse_mm"] > 0 and (tmp_path / "run" / "curves.png").stat().st_size > 1000


def test_validation_identities_and_best_checkpoint(tiny_corpus, tmp_path):
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.model import checkpoint
    from sdvae_addon.model.train import split_validation

    corpus = Corpus(tiny_corpus)
    rows = corpus.indices("train")
    fit, val = split_validation(corpus, rows, 2, seed=0)
    assert len(np.unique(corpus.identity[val])) == 2 and len(fit) + len(val) == len(rows)
    assert not set(corpus.identity[val]) & set(corpus.identity[fit])  # whole identities held out
    assert not set(corpus.identity[val]) & set(corpus.identity[corpus.indices("test")])  # test stays unseen
    cfg = TrainConfig(steps=12, batch=4, val_every=3, ckpt_every=12, bf16=False, val_identities=2)
    hist = list(train(tiny_corpus, tmp_path / "run", TINY, cfg))
    vals = [(h["step"], h["val_rmse_mm"]) for h in hist if "val_rmse_mm" in h]
    best_step, best_val = min(vals, key=lambda sv: sv[1])
    best = checkpoint.load(tmp_path / "run")  # a run folder means its best checkpoint
    assert best.path.name == "best.safetensors"
    assert best.train_state["step"] == best_step and best.train_state["val_rmse_mm"] == pytest.approx(best_val)
    assert checkpoint.load(tmp_path / "run" / "checkpoint.safetensors").train_state["step"] == 12


def test_basis_run_validates_pca_first_and_keeps_its_weights(tiny_corpus, tmp_path):
    """A run with a linear path validates the untrained model (PCA-K) at step 0, so the best checkpoint is never
    worse than PCA on validation, and training leaves the frozen PCA weights exactly as initialised."""
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.model.train import _init_basis, face_mask, split_validation

    mcfg = ModelConfig(size=32, latent=8, basis=8)
    cfg = TrainConfig(steps=6, batch=4, val_every=3, ckpt_every=6, bf16=False, val_identities=2)
    list(train(tiny_corpus, tmp_path / "run", mcfg, cfg))
    history = json.loads((tmp_path / "run" / "history.json").read_text())
    assert history[0]["step"] == 0 and "val_rmse_mm" in history[0]
    vals = {h["step"]: h["val_rmse_mm"] for h in history if "val_rmse_mm" in h}
    assert set(vals) == {0, 3, 6}
    best = checkpoint.load(tmp_path / "run")
    assert best.train_state["val_rmse_mm"] == pytest.approx(min(vals.values()))
    corpus = Corpus(tiny_corpus)
    rows, _ = split_validation(corpus, corpus.indices("train"), 2, 0)
    torch.manual_seed(0)
    fresh = SDVAE(mcfg)
    _init_basis(fresh, corpus, rows, face_mask(corpus, rows), 0)
    trained = checkpoint.load(tmp_path / "run" / "checkpoint.safetensors").model
    assert torch.equal(trained.encoder.project.weight, fresh.encoder.project.weight)
    assert torch.equal(trained.decoder.coef.weight[:, :8], fresh.decoder.coef.weight[:, :8])
    assert not torch.equal(trained.decoder.out.weight, fresh.decoder.out.weight)


def test_resume_continues_at_the_same_step_with_the_same_result(tiny_corpus, tmp_path):
    cfg = TrainConfig(steps=8, batch=4, val_every=100, ckpt_every=4, bf16=False)
    straight = list(train(tiny_corpus, tmp_path / "a", TINY, cfg))
    first = []
    for row in train(tiny_corpus, tmp_path / "b", TINY, cfg):
        first.append(row)
        if row["step"] == 4:
            break  # killed right after the step-4 checkpoint
    resumed = list(train(tiny_corpus, tmp_path / "b", TINY, cfg, resume=True))
    assert resumed[0]["step"] == 5
    assert [r["loss"] for r in first + resumed] == [r["loss"] for r in straight]
    a = checkpoint.load(tmp_path / "a")
    b = checkpoint.load(tmp_path / "b")
    for (ka, va), (kb, vb) in zip(a.model.state_dict().items(), b.model.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    with pytest.raises(Exception, match="already holds a training run"):
        next(train(tiny_corpus, tmp_path / "a", TINY, cfg))


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    torch.manual_seed(1)
    net = SDVAE(TINY)
    path = checkpoint.save(tmp_path / "c.safetensors", net, train_state={"step": 3}, meta={"note": "x"})
    loaded = checkpoint.load(path)
    assert loaded.config == TINY and loaded.train_state == {"step": 3} and loaded.meta == {"note": "x"}
    for (k, v), (k2, v2) in zip(net.state_dict().items(), loaded.model.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2), k
    x = torch.randn(2, 1, 32, 32) * 0.1
    with torch.no_grad():
        net.eval()
        torch.testing.assert_close(net.encode(x)[0], loaded.model.encode(x)[0], rtol=0, atol=0)


def test_bad_checkpoints(tmp_path):
    net = SDVAE(TINY)
    good = checkpoint.save(tmp_path / "good.safetensors", net)
    data = good.read_bytes()
    (tmp_path / "trunc.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        checkpoint.load(tmp_path / "trunc.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        checkpoint.load(tmp_path / "junk.safetensors")
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="not an SDVAE checkpoint"):
        checkpoint.load(tmp_path / "other.safetensors")
    sd = {f"model.{k}": v for k, v in net.state_dict().items()}
    sd["model.decoder.out.weight"] = torch.zeros(3, 3)
    meta = {"format": "sdvae-checkpoint", "format_version": "1", "config": json.dumps(TINY.to_dict())}
    save_file(sd, str(tmp_path / "mismatch.safetensors"), metadata=meta)
    with pytest.raises(CheckpointError, match="does not match its own configuration"):
        checkpoint.load(tmp_path / "mismatch.safetensors")
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        checkpoint.load(tmp_path / "missing.safetensors")
    with pytest.raises(CheckpointError, match="no checkpoint named 'nonexistent'"):
        checkpoint.load("nonexistent")
    with pytest.raises(CheckpointError, match="holds no optimizer state"):
        checkpoint.load(good, with_optimizer=True)


def test_two_process_ddp(tiny_corpus, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29533",
        "-m",
        "sdvae_addon",
        "train",
        "--data",
        str(tiny_corpus),
        "--out",
        str(tmp_path / "ddp"),
        "--size",
        "32",
        "--latent",
        "8",
        "--steps",
        "6",
        "--batch",
        "4",
        "--val-every",
        "6",
        "--ckpt-every",
        "6",
        "--no-bf16",
        "--json",
    ]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    loaded = checkpoint.load(tmp_path / "ddp")
    assert loaded.train_state["world_size"] == 2 and loaded.train_state["samples"] == 6 * 4 * 2


def test_linear_path_starts_as_pca_and_survives_checkpoints(tmp_path):
    """With a PCA-initialised basis the untrained SDVAE reconstructs exactly as PCA-K, its code is the whitened
    PCA coordinates, and the basis (stored once, read by the encoder too) survives a checkpoint round trip."""
    from sdvae_addon.model.baselines import PCABaseline
    from sdvae_addon.model.net import init_from_pca

    rng = np.random.default_rng(0)
    n, k, size = 200, 6, 32
    mask = np.zeros((size, size), bool)
    mask[2:30, 3:29] = True
    # Maps with a 6-dimensional structure plus a little noise.
    basis_true = rng.normal(size=(k, size, size)) * mask
    coords = rng.normal(size=(n, k)) * np.linspace(3, 1, k)
    maps = (0.01 * np.einsum("nk,khw->nhw", coords, basis_true) + 0.001 * rng.normal(size=(n, size, size))) * mask
    maps = maps.astype(np.float32)
    pca = PCABaseline.fit(maps[:150], k, mask, solver="exact")
    std = pca.singular_values_mm / np.sqrt(150 - 1)
    cfg = ModelConfig(size=size, latent=k, basis=k)
    torch.manual_seed(0)
    net = SDVAE(cfg).eval()
    init_from_pca(net, pca.mean_mm, pca.components, std, mask)
    held = torch.from_numpy(maps[150:])
    codes, ages = torch.zeros(50, cfg.expressions), torch.zeros(50)
    with torch.no_grad():
        mu, logvar = net.encode(held)
        recon = net.decode(mu, codes, ages)[:, 0].numpy()
    want = pca.reconstruct(maps[150:])
    np.testing.assert_allclose(recon[:, mask], want[:, mask], atol=2e-5)
    assert np.allclose(recon[:, ~mask], 0.0, atol=1e-6)
    # Whitened: unit variance per coordinate on held-out maps (within sampling error), small posterior variance.
    assert np.allclose(mu.numpy().std(0), 1.0, atol=0.25) and float(logvar.mean()) == pytest.approx(-4.0)
    # 0.001 mm of noise is what is left: far below the maps' own RMS.
    err = float(np.sqrt(np.mean((recon - maps[150:])[:, mask] ** 2)))
    assert err < 0.0015 < 0.01 < float(np.sqrt(np.mean(maps[150:][:, mask] ** 2)))

    path = checkpoint.save(tmp_path / "b.safetensors", net, train_state={"step": 0})
    loaded = checkpoint.load(path).model.eval()
    assert loaded.config.basis == k and loaded.encoder.basis is loaded.decoder.basis
    with torch.no_grad():
        torch.testing.assert_close(loaded.encode(held)[0], mu, rtol=0, atol=1e-6)
    # Configurations without a basis keep their old files: no "basis" key, and old dicts load as 0.
    assert "basis" not in ModelConfig().to_dict() and ModelConfig.from_dict(ModelConfig().to_dict()).basis == 0
    with pytest.raises(ShapeError, match="basis"):
        ModelConfig(basis=-1)
    with pytest.raises(ShapeError, match="components"):
        init_from_pca(SDVAE(ModelConfig(size=size, latent=k, basis=k + 1)), pca.mean_mm, pca.components, std, mask)


def test_a_shipped_checkpoint_stores_its_basis_as_int8_rows(tmp_path, monkeypatch):
    """`half` checkpoints store the basis as int8 rows with power-of-two scales: half the float16 bytes, values
    within about 1 % and every one exactly a float16 (so the ONNX files' float16 basis equals torch's)."""
    from safetensors import safe_open

    cfg = ModelConfig(size=64, latent=16, basis=16)
    torch.manual_seed(1)
    net = SDVAE(cfg).eval()
    with torch.no_grad():
        rows = torch.randn(16, 64, 64) * torch.logspace(-4, -1, 64)[None, :, None]  # rows of very different scales
        net.decoder.basis.copy_(rows)
        net.decoder.basis_mean.normal_(0.0, 0.05)
    half = checkpoint.save(tmp_path / "h.safetensors", net, half=True)
    full = checkpoint.save(tmp_path / "f.safetensors", net)
    with safe_open(str(half), "pt") as f:
        assert f.get_tensor("model.decoder.basis").dtype == torch.int8
        assert tuple(f.get_tensor("q8scale.model.decoder.basis").shape) == (16, 64, 1)
    loaded = checkpoint.load(half).model
    basis = loaded.decoder.basis
    assert loaded.encoder.basis is basis and basis.dtype == torch.float32
    assert torch.equal(basis.half().float(), basis)  # exactly float16 values
    err = (basis - rows).square().mean((0, 2)).sqrt() / rows.square().mean((0, 2)).sqrt()
    assert float(err.max()) < 0.02 and float(err.min()) > 1e-4  # every row scale keeps ~1 %, and it is not exact
    exact_model = checkpoint.load(full).model
    assert torch.equal(exact_model.decoder.basis, rows)  # training checkpoints stay exact
    with safe_open(str(half), "pt") as f:
        ints = f.get_tensor("model.decoder.basis")
    assert int(ints.abs().amax(-1).min()) >= 64  # each row's power-of-two scale uses at least half the int8 range
    z = torch.randn(2, cfg.latent)
    e, a = torch.zeros(2, cfg.expressions), torch.zeros(2)
    with torch.no_grad():
        exact = exact_model.decode(z, e, a)
        gap = float((loaded.decode(z, e, a) - exact).abs().max())
    assert 0 < gap < 0.02 * float(exact.abs().max())
    # A file from a newer format version is refused with a message that says what to do.
    monkeypatch.setattr(checkpoint, "FORMAT_VERSION", "9")
    newer = checkpoint.save(tmp_path / "n.safetensors", net)
    monkeypatch.undo()
    with pytest.raises(CheckpointError, match="newer version"):
        checkpoint.load(newer)


def test_frozen_linear_path_stays_pca_while_the_rest_trains():
    """freeze_linear_path: Adam steps leave the encoder's projection and the decoder's z_id columns of the
    coefficients exactly as PCA set them, while the conditions' columns, the convolutions and the encoder's own
    head move; unfrozen, the PCA weights move too."""
    from sdvae_addon.model.net import init_from_pca
    from sdvae_addon.model.train import freeze_linear_path

    rng = np.random.default_rng(1)
    size, k = 32, 4
    mask = np.ones((size, size), bool)
    comps = np.linalg.qr(rng.normal(size=(size * size, k)))[0].T.astype(np.float32)
    maps = torch.from_numpy(rng.normal(0, 0.05, (8, 1, size, size)).astype(np.float32))
    codes, ages = torch.from_numpy(rng.uniform(0, 1, (8, 53)).astype(np.float32)), torch.zeros(8)
    moved = {}
    for frozen in (True, False):
        torch.manual_seed(0)
        net = SDVAE(ModelConfig(size=size, latent=k, basis=k))
        init_from_pca(net, np.zeros(size * size), comps, np.full(k, 0.5), mask)
        if frozen:
            freeze_linear_path(net)
        before = {n: p.detach().clone() for n, p in net.named_parameters()}
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        for _ in range(3):
            opt.zero_grad()
            mu, _ = net.encode(maps)
            ((net.decode(mu, codes, ages) - maps) ** 2).sum().backward()
            opt.step()
        after = dict(net.named_parameters())

        def change(name, cols=slice(None), after=after, before=before):
            return float((after[name].detach() - before[name])[..., cols].abs().max())

        moved[frozen] = (change("encoder.project.weight"), change("decoder.coef.weight", slice(0, k)))
        assert change("decoder.coef.weight", slice(k, None)) > 1e-4  # the conditions still shape the coefficients
        assert change("decoder.out.weight") > 1e-4 and change("encoder.fc.weight") > 1e-4
    assert moved[True] == (0.0, 0.0)
    assert min(moved[False]) > 1e-4
