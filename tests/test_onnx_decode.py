"""ONNX export and onnxruntime decoding/encoding agree with torch, work without torch, and fail with typed errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sdvae_addon.errors import CheckpointError, ShapeError

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from sdvae_addon.bench.decode import time_path  # noqa: E402
from sdvae_addon.model.net import SDVAE, ModelConfig  # noqa: E402
from sdvae_addon.model.onnx_decode import OrtDecoder, OrtEncoder, export_onnx, metadata_props_bytes  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CFG = ModelConfig(size=32, latent=8)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = SDVAE(CFG)
    with torch.no_grad():  # non-trivial norms so a dropped affine or bias would show
        for mod in m.modules():
            if isinstance(mod, torch.nn.InstanceNorm2d):
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.3, 0.3)
    return m.train()  # export must switch to eval on its own copy


@pytest.fixture(scope="module")
def ref(model):
    """The same weights in eval mode: the torch reference."""
    import copy

    return copy.deepcopy(model).eval()


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    return export_onnx(model, d / "decoder.onnx"), export_onnx(model, d / "encoder.onnx", part="encoder")


def _codes(b: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    return (
        rng.standard_normal((b, CFG.latent)).astype(np.float32),
        rng.uniform(0, 1, (b, CFG.expressions)).astype(np.float32),
        rng.uniform(-1, 1, b).astype(np.float32),
    )


def test_export_leaves_model_in_training_mode(model, exported):
    assert model.training and model.decoder.training
    assert all(p.dtype == torch.float32 for p in model.parameters())


@pytest.mark.parametrize("b", [1, 3])
def test_decoder_matches_torch(ref, exported, b):
    dec = OrtDecoder(exported[0], threads=1)
    z, e, a = _codes(b, seed=b)
    got = dec.decode(z, e, a)
    with torch.no_grad():
        want = ref.decoder(*map(torch.from_numpy, (z, e, a))).numpy()[:, 0]
    assert got.shape == (b, CFG.size, CFG.size) and got.dtype == np.float32
    assert np.abs(want).max() > 1e-3  # a real map, not zeros
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("b", [1, 3])
def test_encoder_matches_torch(ref, exported, b):
    enc = OrtEncoder(exported[1])
    maps = np.random.default_rng(b).normal(0, 0.1, (b, CFG.size, CFG.size)).astype(np.float32)
    got = enc.encode(maps)
    with torch.no_grad():
        mu, logvar = ref.encoder(torch.from_numpy(maps[:, None]))
    assert got.mu.shape == (b, CFG.latent) and got.logvar.shape == (b, CFG.latent)
    np.testing.assert_allclose(got.mu, mu.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(got.logvar, logvar.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(enc.encode(maps[:, None]).mu, got.mu, atol=0, rtol=0)  # (B, 1, H, W) too


def test_metadata_holds_config(exported):
    dec = OrtDecoder(exported[0])
    assert dec.metadata["format"] == "sdvae-onnx" and dec.metadata["part"] == "decoder"
    assert ModelConfig.from_dict(json.loads(dec.metadata["config"])) == CFG
    assert (dec.size, dec.latent, dec.expressions) == (32, 8, 53)


def test_metadata_props_encoding():
    # field 14, length 7: entry (key field 1 "k", value field 2 "v1")
    assert metadata_props_bytes({"k": "v1"}) == bytes([0x72, 7, 0x0A, 1, ord("k"), 0x12, 2, ord("v"), ord("1")])


def test_decode_without_torch(exported):
    dec_path, enc_path = exported
    z, e, a = _codes(2)
    np.save(dec_path.parent / "codes.npy", np.concatenate([z, e, a[:, None]], axis=1))
    code = f"""
import sys
sys.modules["torch"] = None
import numpy as np
from sdvae_addon.model.onnx_decode import OrtDecoder, OrtEncoder
c = np.load({str(dec_path.parent / "codes.npy")!r})
m = OrtDecoder({str(dec_path)!r}).decode(c[:, :8].copy(), c[:, 8:61].copy(), c[:, 61].copy())
p = OrtEncoder({str(enc_path)!r}).encode(m)
np.save({str(dec_path.parent / "out.npy")!r}, m)
assert not any(k == "torch" or k.startswith("torch.") for k, v in sys.modules.items() if v is not None)
print(m.shape, p.mu.shape)
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(2, 32, 32) (2, 8)"
    np.testing.assert_allclose(np.load(dec_path.parent / "out.npy"), OrtDecoder(dec_path).decode(z, e, a), atol=0)


@pytest.mark.parametrize(
    "z_shape, dtype, e_len, a_shape, match",
    [
        ((1, 7), np.float32, 53, (1,), r"z_id must have shape \(B, 8\)"),
        ((1, 8), np.float64, 53, (1,), "z_id must be float32"),
        ((8,), np.float32, 53, (1,), "z_id must have 2 dimensions"),
        ((1, 8), np.float32, 52, (1,), r"expression must have shape \(B, 53\)"),
        ((1, 8), np.float32, 53, (1, 1), "age_norm must have 1 dimension "),
        ((2, 8), np.float32, 53, (2,), "share the batch size"),
    ],
)
def test_bad_decoder_inputs(exported, z_shape, dtype, e_len, a_shape, match):
    dec = OrtDecoder(exported[0])
    b_e = 1
    with pytest.raises(ShapeError, match=match):
        dec.decode(np.zeros(z_shape, dtype), np.zeros((b_e, e_len), np.float32), np.zeros(a_shape, np.float32))


def test_bad_values_and_types(exported):
    dec, enc = OrtDecoder(exported[0]), OrtEncoder(exported[1])
    z, e, a = _codes(1)
    z[0, 0] = np.nan
    with pytest.raises(ShapeError, match="z_id holds NaN"):
        dec.decode(z, e, a)
    with pytest.raises(ShapeError, match="must be a numpy array"):
        dec.decode([[0.0] * 8], e, a)
    with pytest.raises(ShapeError, match=r"map_mm must have shape \(B, 32, 32\) or \(B, 1, 32, 32\)"):
        enc.encode(np.zeros((1, 16, 16), np.float32))


def test_corrupt_and_wrong_files(exported, tmp_path):
    data = exported[0].read_bytes()
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt: re-export"):
        OrtDecoder(truncated)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx model" * 10)
    with pytest.raises(CheckpointError, match="re-export"):
        OrtDecoder(garbage)
    with pytest.raises(CheckpointError, match="not found"):
        OrtDecoder(tmp_path / "missing.onnx")
    with pytest.raises(CheckpointError, match="holds the SDVAE's 'encoder', not its decoder"):
        OrtDecoder(exported[1])


def test_export_is_atomic_on_failure(model, tmp_path, monkeypatch):
    from sdvae_addon.model import onnx_decode

    target = tmp_path / "d.onnx"
    target.write_bytes(b"old")
    with pytest.raises(ShapeError, match="part must be one of"):
        export_onnx(model, target, part="discriminator")

    def fail(props):
        raise OSError("disk full")

    monkeypatch.setattr(onnx_decode, "metadata_props_bytes", fail)  # fails while the temporary file is open
    with pytest.raises(OSError, match="disk full"):
        export_onnx(model, target)
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["d.onnx"]


def test_time_path_median():
    calls = []
    ms = time_path(lambda: calls.append(sum(range(20000))), repeat=5, warmup=2)
    assert len(calls) == 7
    assert 0 < ms < 1000


def test_a_basis_is_stored_in_float16_and_decodes_as_torch_with_that_basis(tmp_path):
    """The linear path's basis (K maps of H × W: most of a basis model's bytes) goes into the ONNX files as float16,
    cast in the graph; both parts then compute what torch computes with the basis rounded to float16."""
    cfg = ModelConfig(size=64, latent=16, basis=16)
    torch.manual_seed(1)
    net = SDVAE(cfg).eval()
    with torch.no_grad():
        net.decoder.basis.normal_(0.0, 0.02)  # tied: the encoder reads the same tensor
        net.decoder.basis_mean.normal_(0.0, 0.05)
    rounded = SDVAE(cfg).eval()
    rounded.load_state_dict(net.state_dict())
    with torch.no_grad():
        rounded.decoder.basis.copy_(net.decoder.basis.half().float())
    assert rounded.encoder.basis is rounded.decoder.basis
    sizes = {}
    for half in (False, True):
        for part in ("decoder", "encoder"):
            sizes[half, part] = export_onnx(net, tmp_path / f"{part}{half}.onnx", part, half_basis=half).stat().st_size
    basis_bytes = cfg.basis * cfg.size**2 * 2  # what float16 saves
    for part in ("decoder", "encoder"):
        assert abs(sizes[False, part] - sizes[True, part] - basis_bytes) < 0.02 * basis_bytes, sizes
    rng = np.random.default_rng(2)
    z = rng.standard_normal((3, cfg.latent)).astype(np.float32)
    e = rng.uniform(0, 1, (3, cfg.expressions)).astype(np.float32)
    a = rng.uniform(-1, 1, 3).astype(np.float32)
    x = rng.normal(0, 0.1, (3, cfg.size, cfg.size)).astype(np.float32)
    with torch.no_grad():
        want = rounded.decode(torch.from_numpy(z), torch.from_numpy(e), torch.from_numpy(a))[:, 0].numpy()
        want_mu = rounded.encode(torch.from_numpy(x)[:, None])[0].numpy()
        full = net.decode(torch.from_numpy(z), torch.from_numpy(e), torch.from_numpy(a))[:, 0].numpy()
    got = OrtDecoder(tmp_path / "decoderTrue.onnx").decode(z, e, a)
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert np.abs(got - full).max() > 1e-6  # the rounding is real: the file does not hold float32 weights
    np.testing.assert_allclose(OrtEncoder(tmp_path / "encoderTrue.onnx").encode(x).mu, want_mu, atol=2e-5)
