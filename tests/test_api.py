"""The headless Python API and the encode / generate / prior commands, on a tiny trained checkpoint."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sdvae_addon.errors import ShapeError  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(ict_model, tmp_path_factory):
    from sdvae_addon.cli import main
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("api")
    synthesize(root / "corpus", SynthConfig(identities=8, seed=2, size=32, workers=1, misalign_px=0.0))
    assert (
        main(
            [
                "train",
                "--data",
                str(root / "corpus"),
                "--out",
                str(root / "run"),
                "--size",
                "32",
                "--latent",
                "8",
                "--steps",
                "10",
                "--batch",
                "4",
                "--val-every",
                "10",
                "--ckpt-every",
                "10",
            ]
        )
        == 0
    )
    assert main(["prior", "--run", str(root / "run"), "--data", str(root / "corpus"), "--components", "2"]) == 0
    return root


def test_api_round_trip(tiny_run, ict_model):
    from sdvae_addon.api import DetailModel
    from sdvae_addon.corpus.store import Corpus

    model = DetailModel.load(tiny_run / "run")
    assert model.expression_names == ict_model.expression_names and model.prior is not None
    corpus = Corpus(tiny_run / "corpus")
    maps = corpus.maps([0, 1, 2])
    z = model.encode(maps)
    assert z.shape == (3, 8) and np.allclose(model.encode(maps[1]), z[1], atol=1e-6)
    out = model.decode(z[0], {"jawOpen": 0.5}, age_years=70)
    assert out.shape == (32, 32)
    batch = model.decode(z, "jawOpen=0.5", age_years=np.array([70, 70, 70]))
    np.testing.assert_allclose(batch[0], out, atol=1e-6)
    assert not np.allclose(model.decode(z[0], None, 20), model.decode(z[0], None, 70))  # age matters
    s1, s2 = model.sample(5, seed=1), model.sample(5, seed=1)
    assert s1.shape == (5, 8) and np.array_equal(s1, s2)
    assert np.isfinite(model.prior.log_prob(s1)).all()
    with pytest.raises(ShapeError, match="identity codes must have 8 entries"):
        model.decode(np.zeros(5))
    with pytest.raises(ShapeError, match="maps must be"):
        model.encode(np.zeros((16, 16)))
    with pytest.raises(ShapeError, match="unknown expression name"):
        model.decode(z[0], {"smile": 1.0})


def test_encode_and_generate_commands(tiny_run, tmp_path):
    from sdvae_addon.api import DetailModel
    from sdvae_addon.cli import main
    from sdvae_addon.detail import mapio

    run = str(tiny_run / "run")
    assert (
        main(
            [
                "generate",
                "--run",
                run,
                "--seed",
                "4",
                "--age",
                "85",
                "--expression",
                "mouthSmile_LR=0.9",
                "--out",
                str(tmp_path / "a.exr"),
            ]
        )
        == 0
    )
    model = DetailModel.load(run)
    want = model.decode(model.sample(1, 4)[0], "mouthSmile_LR=0.9", 85)
    np.testing.assert_allclose(mapio.read_map(tmp_path / "a.exr"), want, atol=1e-6)
    assert main(["encode", str(tmp_path / "a.exr"), "--run", run, "--out", str(tmp_path / "c.json")]) == 0
    codes = json.loads((tmp_path / "c.json").read_text())
    np.testing.assert_allclose(codes["identity"], model.encode(want), atol=1e-5)
    assert main(["generate", "--run", run, "--codes", str(tmp_path / "c.json"), "--out", str(tmp_path / "b.png")]) == 0
    assert (
        main(["generate", "--run", run, "--codes", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x.exr")])
        == 2
    )
