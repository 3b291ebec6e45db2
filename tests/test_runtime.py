"""The interactive runtime: torch-free checkpoint info, ONNX files tied to their checkpoint by SHA-256, the decode
cache, both backends agreeing, and the wrinkle-map set's algebra."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.errors import CheckpointError, ShapeError

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from sdvae_addon import runtime  # noqa: E402
from sdvae_addon.detail import wrinkle_set  # noqa: E402
from sdvae_addon.model import checkpoint  # noqa: E402
from sdvae_addon.model.net import SDVAE, ModelConfig  # noqa: E402
from sdvae_addon.model.prior import fit_gmm  # noqa: E402

CFG = ModelConfig(size=32, latent=8)
NAMES = tuple(f"k{i}" for i in range(CFG.expressions))


@pytest.fixture
def ckpt(tmp_path):
    torch.manual_seed(1)
    m = SDVAE(CFG).eval()
    with torch.no_grad():
        m.decoder.mean.normal_(0, 0.5)  # a visible mean map, so decodes differ from zero
    z = np.random.default_rng(0).standard_normal((200, CFG.latent)).astype(np.float32)
    prior = fit_gmm(z, components=2, seed=0)
    path = checkpoint.save(tmp_path / "m.safetensors", m, prior=prior, meta={"code_names": list(NAMES)})
    return path, m


def test_info_reads_without_the_networks(ckpt):
    path, _ = ckpt
    info = runtime.read_info(path)
    assert info.latent == 8 and info.size == 32 and info.expression_names == NAMES
    assert info.prior is not None and info.prior.latent == 8


def test_backends_agree_and_cache(ckpt):
    path, m = ckpt
    ort = runtime.load_runtime(path, backend="onnxruntime")
    assert runtime.onnx_path(path, "decoder").is_file()  # exported beside the checkpoint on first use
    pt = runtime.load_runtime(path, backend="torch")
    z = ort.sample(4)
    np.testing.assert_array_equal(z, pt.sample(4))
    code = np.linspace(0, 1, CFG.expressions, dtype=np.float32)
    a = ort.decode(z, code, 50.0)
    b = pt.decode(z, code, 50.0)
    assert a.shape == (32, 32) and np.abs(a).max() > 1e-3
    assert np.abs(a - b).max() < 1e-4
    with torch.no_grad():
        ref = m.decode(
            torch.from_numpy(z[None]), torch.from_numpy(code[None]), torch.tensor([(50.0 - 16) / 52 * 2 - 1])
        )
    assert np.abs(a - ref[0, 0].numpy()).max() < 1e-4
    n = ort.decodes
    assert ort.decode(z, code, 50.0) is a and ort.decodes == n  # cached
    assert not np.array_equal(ort.decode(z, code, 51.0), a) and ort.decodes == n + 1
    x = a.copy()
    np.testing.assert_allclose(ort.encode(x), pt.encode(x), atol=1e-4)
    with pytest.raises(ShapeError):
        ort.decode(z[:3], code, 30.0)
    with pytest.raises(ShapeError):
        ort.decode(z, code, float("nan"))


def test_stale_onnx_is_reexported(ckpt, tmp_path):
    path, m = ckpt
    runtime.load_runtime(path)
    onnx = runtime.onnx_path(path, "decoder")
    first = onnx.read_bytes()
    with torch.no_grad():  # new weights in the same file: the recorded SHA-256 no longer matches
        m.decoder.mean.add_(1.0)
    checkpoint.save(path, m)
    rt = runtime.load_runtime(path)
    assert onnx.read_bytes() != first
    z = np.zeros(CFG.latent, np.float32)
    code = np.zeros(CFG.expressions, np.float32)
    assert (
        np.abs(rt.decode(z, code, 30.0) - runtime.load_runtime(path, backend="torch").decode(z, code, 30.0)).max()
        < 1e-4
    )


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        runtime.read_info(bad)


def test_resize_map():
    m = np.arange(64 * 64, dtype=np.float32).reshape(64, 64)
    r = runtime.resize_map(m, 32)
    assert r.shape == (32, 32) and r[0, 0] == pytest.approx(m[:2, :2].mean())
    with pytest.raises(ShapeError, match="whole multiple"):
        runtime.resize_map(np.zeros((48, 48), np.float32), 32)


def test_wrinkle_set_exact_at_key_poses_and_linear_between():
    names = ("a_L", "b_L", "c", "d")
    groups = {"g1": ("a_L", "b_L"), "g2": ("c",)}
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((5, 8, 8)).astype(np.float32)

    def decode(code, age):  # a deliberately non-linear toy decoder
        return basis[0] + np.tanh(code[0] + code[1]) * basis[1] + code[2] ** 2 * basis[2] + (age / 50) * basis[3]

    ws = wrinkle_set.build(decode, names, age_neutral=30.0, age_key=70.0, groups=groups)
    for code, age in (((0, 0, 0, 0), 30.0), ((1, 1, 0, 0), 30.0), ((0, 0, 1, 0), 30.0), ((0, 0, 0, 0), 70.0)):
        code = np.array(code, np.float32)
        np.testing.assert_allclose(ws.blend(ws.weights(code, names, age)), decode(code, age), atol=1e-5)
    w = ws.weights(np.array([0.3, 0.6, 0.5, 1.0], np.float32), names, 50.0)
    assert w == pytest.approx({"g1": 0.6, "g2": 0.5, "age": 0.5})  # max of the group, linear age
    err = wrinkle_set.blend_error(ws, decode, np.array([[0.5, 0.5, 0.5, 0]], np.float32), np.array([30.0]), names)
    assert err["rmse_mm"] > 0.01  # the toy decoder is non-linear between poses, and the error says so
