"""Training data and precision: the generated stream (seed rule, schedule, reproducibility, resume), the measured
bf16 decision, and the capacity settings' round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sdvae_addon.errors import CheckpointError, InputFileError, ShapeError  # noqa: E402
from sdvae_addon.model import checkpoint, precision  # noqa: E402
from sdvae_addon.model.net import SDVAE, ModelConfig  # noqa: E402
from sdvae_addon.model.stream import (  # noqa: E402
    GeneratorSettings,
    IdentityStream,
    StreamSchedule,
    stream_seed,
)
from sdvae_addon.model.train import TrainConfig, train  # noqa: E402

TINY = ModelConfig(size=32, latent=8)
CORPUS_SEED = 3


@pytest.fixture(scope="module")
def corpus_path(ict_model, tmp_path_factory):
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("stream") / "corpus"
    synthesize(out, SynthConfig(identities=8, seed=CORPUS_SEED, size=32, workers=1, misalign_px=0.0))
    return out


@pytest.fixture(scope="module")
def corpus(corpus_path):
    from sdvae_addon.corpus.store import Corpus

    return Corpus(corpus_path)


def test_stream_seed_rule(corpus):
    assert stream_seed(corpus, None) == CORPUS_SEED + 1000
    assert stream_seed(corpus, 77) == 77
    with pytest.raises(InputFileError, match=f"stream seed {CORPUS_SEED} is a generator seed of the corpus"):
        stream_seed(corpus, CORPUS_SEED)

    class Scanned:  # a FaceScape corpus: no generator to stream from
        meta = {"source": "facescape"}
        path = "scans"
        seed = np.zeros(3, np.int64)

    with pytest.raises(InputFileError, match="not written by `synth`"):
        stream_seed(Scanned(), None)


def test_stream_never_yields_a_corpus_identity(corpus):
    neutral = corpus.maps(corpus.indices(expression=0))  # (N, H, W) every corpus identity's neutral map
    ids = corpus.identity[corpus.indices(expression=0)]
    settings = GeneratorSettings.of_corpus(corpus, stream_seed(corpus, None))
    stream = IdentityStream(settings, workers=0)
    for i in range(len(ids)):
        m = stream.get(i)["maps"][0].astype(np.float32)
        assert np.abs(neutral - m).reshape(len(ids), -1).max(1).min() > 1e-3, i
    # The comparison can see a collision: the corpus' own seed reproduces its identity exactly (float16-rounded).
    same = IdentityStream(GeneratorSettings.of_corpus(corpus, CORPUS_SEED), workers=0)
    k = int(ids[2])
    np.testing.assert_array_equal(same.get(k)["maps"][0].astype(np.float32), neutral[2])
    # And train refuses a stream on the corpus' seed before it trains a step.
    with pytest.raises(InputFileError, match="generator seed of the corpus"):
        next(train(corpus.path, corpus.path.parent / "run", TINY, TrainConfig(stream=True, stream_seed=CORPUS_SEED)))


def test_schedule_uses_each_map_reuse_times_and_is_a_function_of_the_step():
    s = StreamSchedule(seed=1, batch=6, maps_per_identity=5, window=3, reuse=2)
    steps = 3 * s.items_per_window // s.batch  # three whole windows (30 items each)
    items = [s.batch_items(k) for k in range(steps)]
    again = StreamSchedule(seed=1, batch=6, maps_per_identity=5, window=3, reuse=2)
    for k in (0, 4, steps - 1):
        np.testing.assert_array_equal(np.stack(items[k]), np.stack(again.batch_items(k)))
    ident = np.concatenate([i for i, _ in items])
    expr = np.concatenate([e for _, e in items])
    pairs, counts = np.unique(ident * 5 + expr, return_counts=True)
    assert len(pairs) == 9 * 5 and set(counts) == {2}  # 9 identities x 5 maps, each used exactly twice
    for k in range(steps):  # identities leave in order: a batch draws from at most two consecutive windows
        first, last = s.windows_of(k)
        assert set(items[k][0]) <= set(np.concatenate([s.identities_of_window(w) for w in range(first, last + 1)]))
    for k in (1, 5, 7, steps):  # seen() against a naive count
        drawn = ident[: k * s.batch] * 5 + expr[: k * s.batch]
        seen = s.seen(k)
        assert seen["stream_identities"] == len(np.unique(ident[: k * s.batch]))
        assert seen["stream_uses_per_map"] == pytest.approx(k * s.batch / len(np.unique(drawn)))
    r0 = StreamSchedule(seed=1, batch=6, maps_per_identity=5, window=3, reuse=2, world=2, rank=0)
    r1 = StreamSchedule(seed=1, batch=6, maps_per_identity=5, window=3, reuse=2, world=2, rank=1)
    a = np.concatenate([r0.batch_items(k)[0] for k in range(steps)])
    b = np.concatenate([r1.batch_items(k)[0] for k in range(steps)])
    assert not set(a) & set(b) and set(a % 2) == {0} and set(b % 2) == {1}  # ranks never share an identity
    with pytest.raises(ShapeError, match="must be positive"):
        StreamSchedule(seed=1, batch=6, maps_per_identity=5, reuse=0)


def test_identity_k_is_the_same_in_two_runs_and_processes(corpus):
    settings = GeneratorSettings.of_corpus(corpus, 1234)
    here = IdentityStream(settings, workers=0).get(5)
    with IdentityStream(settings, workers=1) as pooled:
        pooled.request([5, 6])
        there = pooled.get(5)
        other = pooled.get(6)
    np.testing.assert_array_equal(here["maps"], there["maps"])
    np.testing.assert_array_equal(here["ages"], there["ages"])
    assert here["maps"].dtype == np.float16 and here["maps"].shape == (20, 32, 32)
    assert np.abs(other["maps"].astype(np.float32) - here["maps"]).max() > 1e-3


def test_stream_training_resumes_at_the_same_stream_index(corpus_path, tmp_path):
    # window of 1 identity used once: 5 steps of 4 maps per identity, so 8 steps cross into the second identity.
    cfg = TrainConfig(
        steps=8,
        batch=4,
        val_every=8,
        ckpt_every=4,
        bf16="off",
        val_identities=2,
        stream=True,
        stream_reuse=1,
        stream_window=1,
        stream_workers=0,
    )
    straight = list(train(corpus_path, tmp_path / "a", TINY, cfg))
    assert [r["stream_identities"] for r in straight] == [1, 1, 1, 1, 1, 2, 2, 2]
    assert straight[-1]["stream_uses_per_map"] == pytest.approx(32 / 32)
    assert straight[-1]["train_rmse_mm"] > 0 and "gap_mm" in straight[-1]
    first = []
    for row in train(corpus_path, tmp_path / "b", TINY, cfg):
        first.append(row)
        if row["step"] == 4:
            break  # killed right after the step-4 checkpoint
    resumed = list(train(corpus_path, tmp_path / "b", TINY, cfg, resume=True))
    assert resumed[0]["step"] == 5 and resumed[0]["stream_identities"] == 1
    assert [r["loss"] for r in first + resumed] == [r["loss"] for r in straight]
    assert [r["stream_identities"] for r in first + resumed] == [r["stream_identities"] for r in straight]
    written = json.loads((tmp_path / "a" / "config.json").read_text())
    assert written["data_source"]["source"] == "stream" and written["data_source"]["seed"] == CORPUS_SEED + 1000
    assert written["bf16"] == {"setting": "off", "enabled": False, "reason": "asked for (--bf16 off)"}
    history = json.loads((tmp_path / "a" / "history.json").read_text())
    assert history[-1]["val_rmse_mm"] > 0 and history[-1]["train_rmse_mm"] > 0
    # Resuming with other data settings would not continue the same run.
    with pytest.raises(CheckpointError, match="data settings"):
        next(train(corpus_path, tmp_path / "b", TINY, TrainConfig(**{**cfg.to_dict(), "stream_reuse": 2}), True))


def test_bf16_auto_follows_the_probe(monkeypatch, corpus_path, tmp_path):
    def fake(fp32_ms, bf16_ms):
        return lambda device_type="cpu": precision.Bf16Probe(fp32_ms, bf16_ms, (1,))

    monkeypatch.setattr(precision, "probe_bf16", fake(30.0, 3200.0))  # emulated: 100x slower
    d = precision.decide_bf16("auto")
    assert not d.enabled and "computing in fp32" in d.reason and d.to_dict()["probe"]["speedup"] < 0.01
    monkeypatch.setattr(precision, "probe_bf16", fake(30.0, 29.0))  # no real gain: fp32
    assert not precision.decide_bf16("auto").enabled
    monkeypatch.setattr(precision, "probe_bf16", fake(30.0, 15.0))  # AMX-like: 2x faster
    assert precision.decide_bf16("auto").enabled
    assert precision.decide_bf16("off").enabled is False and precision.decide_bf16(True).enabled is True
    with pytest.raises(ShapeError, match="bf16 must be one of auto, on, off"):
        TrainConfig(bf16="fast")
    # The run records the decision, and trains in fp32 when the probe says bf16 is slower.
    monkeypatch.setattr(precision, "probe_bf16", fake(30.0, 3200.0))
    cfg = TrainConfig(steps=2, batch=4, val_every=2, ckpt_every=2, val_identities=2)
    assert cfg.bf16 == "auto"
    list(train(corpus_path, tmp_path / "run", TINY, cfg))
    written = json.loads((tmp_path / "run" / "config.json").read_text())
    assert written["bf16"]["setting"] == "auto" and written["bf16"]["enabled"] is False
    assert written["cpu"]["torch_capability"]
    assert checkpoint.load(tmp_path / "run").train_state["bf16"]["enabled"] is False


def test_parse_cpuinfo():
    text = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\n\nprocessor\t: 1\n"
    model, flags = precision.parse_cpuinfo(text)
    assert model == "Intel Xeon"
    assert flags == {"avx2": True, "avx512f": True, "avx512_bf16": False, "amx_bf16": True, "amx_tile": True}
    assert precision.parse_cpuinfo("") == ("", {})


def test_capacity_settings_round_trip(tmp_path):
    default = ModelConfig()
    assert "decoder_channels" not in default.to_dict()  # the shipped checkpoint's configuration is unchanged
    assert ModelConfig.from_dict(default.to_dict()) == default
    wide = default.with_fine_channels(24)
    assert wide.decoder_widths == (24, 24, 32, 64, 128, 256) and wide.channels == default.channels
    assert ModelConfig.from_dict(json.loads(json.dumps(wide.to_dict()))) == wide
    net = SDVAE(wide)
    assert net.decoder.out.in_channels == 24 and net.encoder.features[0][0].out_channels == 8
    small = ModelConfig(size=32, latent=8, decoder_channels=(16, 16, 32, 64, 128, 256))
    assert small.decoder_widths == (16, 16, 32)  # fewer levels for small maps, like `channels`
    net = SDVAE(small)
    assert net.decode(torch.zeros(2, 8), torch.zeros(2, 53), torch.zeros(2)).shape == (2, 1, 32, 32)
    path = checkpoint.save(tmp_path / "c.safetensors", net)
    assert checkpoint.load(path).config == small
    with pytest.raises(ShapeError, match="decoder channels must be positive"):
        ModelConfig(decoder_channels=(0, 8))
    cfg = TrainConfig(kl_weight=0.05, lambda_max=3.0, bf16=True, stream=True, stream_seed=9, stream_reuse=2)
    assert cfg.bf16 == "on" and TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert TrainConfig.from_dict({"bf16": False, "unknown_future_field": 1}).bf16 == "off"


def test_train_cli_builds_the_configs():
    from sdvae_addon.cli import build_parser

    args = build_parser().parse_args(
        "train --data d --out o --fine-channels 16 --kl-weight 0.02 --lambda-max 5 --bf16 off --stream "
        "--stream-seed 7 --stream-reuse 3".split()
    )
    assert (args.fine_channels, args.kl_weight, args.lambda_max, args.bf16) == (16, 0.02, 5.0, "off")
    assert (args.stream, args.stream_seed, args.stream_reuse, args.stream_workers) == (True, 7, 3, 1)
    assert build_parser().parse_args("train --data d --out o --no-bf16".split()).bf16 == "off"
    assert build_parser().parse_args("train --data d --out o".split()).bf16 == "auto"
    with pytest.raises(SystemExit):
        build_parser().parse_args("train --data d --out o --fine-channels 16 --decoder-channels 8 8".split())
