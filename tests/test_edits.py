"""Edits that keep the person (runtime, API) and the editing evaluation, on tiny models and a linear stand-in for
the generator whose every answer is known by hand."""

from __future__ import annotations

import types

import numpy as np
import pytest

from sdvae_addon.errors import InputFileError, ShapeError
from sdvae_addon.model import evaluate_edits as ev
from sdvae_addon.runtime import residual_edit

# --- a linear generator and a corpus made from it: truth by hand ---------------------------------------------------

SIZE, CODES, EXPR, SEED = 16, 5, 20, 7
NAMES = ("neutral", *(f"x{e}" for e in range(1, EXPR)))


class LinearGen:
    """render = base_identity + code · W + age · v (additive: every identity's expression delta is the same)."""

    def __init__(self):
        rng = np.random.default_rng(0)
        self.W = (rng.normal(size=(CODES, SIZE, SIZE)) * 0.02).astype(np.float32)
        self.v = (rng.normal(size=(SIZE, SIZE)) * 1e-3).astype(np.float32)

    def identity(self, seed, index):
        rng = np.random.default_rng([seed, index])
        return types.SimpleNamespace(
            index=index, age=float(np.float32(rng.uniform(16, 68))), base=rng.normal(size=(SIZE, SIZE)) * 0.05
        )

    def render(self, person, code, age=None, capture=None):
        age = person.age if age is None else age
        return (person.base + np.tensordot(code, self.W, axes=1) + age * self.v).astype(np.float32)


class FakeCorpus:
    """The parts of corpus.store.Corpus the evaluation reads."""

    def __init__(self, gen, n_ids=10, test=(7, 8, 9), drop=None):
        table = np.abs(np.random.default_rng(1).normal(size=(EXPR, CODES))).astype(np.float32)
        table[0] = 0
        maps, ident, expr, age, code = [], [], [], [], []
        for i in range(n_ids):
            person = gen.identity(SEED, i)
            for e in range(EXPR):
                if drop == (i, e):
                    continue
                maps.append(gen.render(person, table[e]))
                ident.append(i)
                expr.append(e)
                age.append(person.age)
                code.append(table[e])
        self._maps = np.stack(maps)
        self.identity, self.expression = np.array(ident), np.array(expr)
        self.age, self.code = np.array(age, np.float32), np.stack(code)
        self.size, self.expression_names, self.path = SIZE, NAMES, "fake"
        self.meta = {"seed": SEED, "generator": "sdvae synthetic (test)"}
        self.split = np.where(np.isin(self.identity, test), "test", "train")
        self.table = table

    def indices(self, split=None, identity=None, expression=None):
        keep = np.ones(len(self.identity), bool)
        if split is not None:
            keep &= self.split == split
        if identity is not None:
            keep &= np.isin(self.identity, np.atleast_1d(identity))
        if expression is not None:
            keep &= np.isin(self.expression, np.atleast_1d(expression))
        return np.flatnonzero(keep)

    def maps(self, idx):
        return self._maps[np.asarray(idx, np.int64)].copy()

    def map(self, i):
        return self._maps[int(i)].copy()


class Oracle:
    """Encodes a map (any expression) to its identity's index and decodes with the generator: the truth itself."""

    def __init__(self, gen, corpus):
        self.gen = gen
        rows = corpus.indices()
        self.lookup = {corpus.map(r).tobytes(): int(corpus.identity[r]) for r in rows}

    def encode(self, maps):
        return np.array([[self.lookup[m.tobytes()]] for m in maps], np.float32)

    def decode(self, z, codes, ages):
        return np.stack(
            [self.gen.render(self.gen.identity(SEED, int(i[0])), c, a) for i, c, a in zip(z, codes, ages, strict=True)]
        )


class IgnoresIdentity:
    """A decoder that ignores its identity code (the mean map + the expression's change)."""

    def __init__(self, gen, corpus):
        self.gen, self.mean = gen, corpus.maps(corpus.indices("train")).mean(0)

    def encode(self, maps):
        return np.asarray(maps, np.float32).reshape(len(maps), -1)[:, :4]

    def decode(self, z, codes, ages):
        return np.stack([self.mean + np.tensordot(c, self.gen.W, axes=1) for c in codes]).astype(np.float32)


class Copies:
    """z = the map, G = scale · z: an identity code that keeps all of the expression (scale: a shallow decoder)."""

    def __init__(self, scale):
        self.scale = scale

    def encode(self, maps):
        return np.asarray(maps, np.float32).reshape(len(maps), -1)

    def decode(self, z, codes, ages):
        return (self.scale * z).reshape(len(z), SIZE, SIZE).astype(np.float32)


@pytest.fixture(scope="module")
def setup():
    gen = LinearGen()
    corpus = FakeCorpus(gen)
    mask = np.ones((SIZE, SIZE), bool)
    return gen, corpus, mask, ev.training_baselines(corpus)


# --- the residual edit itself -----------------------------------------------------------------------------------


def test_residual_edit_is_the_source_at_the_source_state_and_adds_the_change():
    rng = np.random.default_rng(3)
    x = (rng.normal(size=(8, 8)) * 1e-3).astype(np.float32)  # small values: x + a - a would round them away
    g = (rng.normal(size=(8, 8)) * 10).astype(np.float32)
    np.testing.assert_array_equal(residual_edit(x, g, g), x)
    assert not np.array_equal((x + g) - g, x)  # why the change is taken first
    t = (rng.normal(size=(8, 8))).astype(np.float32)
    np.testing.assert_allclose(residual_edit(x, t, g), x + (t - g), rtol=0, atol=0)
    batch = residual_edit(x[None], np.stack([g, t]), g)  # broadcasts over a batch
    np.testing.assert_array_equal(batch[0], x)


def _tiny_sdvae():
    torch = pytest.importorskip("torch")
    from sdvae_addon.model.net import SDVAE, ModelConfig

    torch.manual_seed(2)
    net = SDVAE(ModelConfig(size=32, latent=8)).eval()
    with torch.no_grad():
        net.decoder.mean.normal_(0, 0.5)
    return net


def test_runtime_edit_residual_direct_and_cache(tmp_path):
    pytest.importorskip("torch")
    from sdvae_addon import runtime
    from sdvae_addon.model import checkpoint

    net = _tiny_sdvae()
    path = checkpoint.save(tmp_path / "m.safetensors", net)
    rt = runtime.load_runtime(path, backend="torch")
    e = len(rt.expression_names)
    x = np.random.default_rng(0).normal(0, 0.1, (32, 32)).astype(np.float32)
    z = rt.encode(x)
    s, t = np.zeros(e, np.float32), np.linspace(0, 1, e, dtype=np.float32)
    np.testing.assert_array_equal(rt.edit(x, z, s, 40.0, s, 40.0), x)  # the source state: the map itself
    n = rt.decodes
    out = rt.edit(x, z, s, 40.0, t, 65.0)
    assert rt.decodes == n + 1  # G(z, source) came from the cache
    np.testing.assert_array_equal(out, x + (rt.decode(z, t, 65.0) - rt.decode(z, s, 40.0)))
    assert np.abs(out - rt.decode(z, t, 65.0)).max() > 0.05  # residual keeps the map's own detail
    np.testing.assert_array_equal(rt.edit(x, z, s, 40.0, t, 65.0, mode="direct"), rt.decode(z, t, 65.0))
    np.testing.assert_array_equal(rt.edit(x, None, s, 40.0, t, 65.0), out)  # z None: the map's own code
    with pytest.raises(ShapeError, match="edit mode must be one of"):
        rt.edit(x, z, s, 40.0, t, 65.0, mode="blend")
    with pytest.raises(ShapeError, match="resample it"):
        rt.edit(x[:16, :16], z, s, 40.0, t, 65.0)


def test_api_edit_batches_and_is_exact_at_the_source_state():
    from sdvae_addon.api import DetailModel

    net = _tiny_sdvae()
    names = tuple(f"k{i}" for i in range(net.config.expressions))
    model = DetailModel(net, names, None, "tiny")
    x = np.random.default_rng(1).normal(0, 0.1, (3, 32, 32)).astype(np.float32)
    z = model.encode(x)
    ages = np.array([30.0, 50.0, 30.0], np.float32)
    out = model.edit(x, z, None, 30.0, "k3=0.5", ages)
    np.testing.assert_array_equal(model.edit(x, z, "k3=0.5", 30.0, "k3=0.5", 30.0), x)
    expected = x + (model.decode(z, "k3=0.5", ages) - model.decode(z, None, 30.0))
    np.testing.assert_allclose(out, expected, atol=1e-6)
    same = model.edit(x, z, "k3=0.5", ages, "k3=0.5", 30.0)  # rows 0 and 2 are at their source state
    np.testing.assert_array_equal(same[[0, 2]], x[[0, 2]])
    np.testing.assert_allclose(model.edit(x[1], None, None, 30.0, "k3=0.5", 50.0), out[1], atol=1e-5)
    np.testing.assert_array_equal(
        model.edit(x, z, None, 30.0, "k3=0.5", ages, mode="direct"), model.decode(z, "k3=0.5", ages)
    )
    with pytest.raises(ShapeError, match="one code per map"):
        model.edit(x, z[:2])


# --- the evaluation ---------------------------------------------------------------------------------------------


def test_training_baselines_equal_hand_computation():
    gen = LinearGen()
    corpus = FakeCorpus(gen, drop=(2, 5))  # identity 2 lacks an expression: out of the deltas, in the mean map
    b = ev.training_baselines(corpus, chunk=7)
    train = corpus.indices("train")
    np.testing.assert_allclose(b.mean_map_mm, corpus.maps(train).mean(0), atol=1e-7)
    complete = [i for i in range(7) if i != 2]
    e = 13
    hand = np.mean(
        [
            corpus.map(corpus.indices(identity=i, expression=e)[0])
            - corpus.map(corpus.indices(identity=i, expression=0)[0])
            for i in complete
        ],
        axis=0,
    )
    np.testing.assert_allclose(b.expression_delta_mm[e], hand, atol=1e-7)
    np.testing.assert_allclose(b.expression_delta_mm[e], np.tensordot(corpus.table[e], gen.W, axes=1), atol=1e-6)
    assert b.identities == 6 and b.maps == len(train) and not b.expression_delta_mm[0].any()
    rows = corpus.indices("train", expression=0)
    slope = np.polyfit(corpus.age[rows].astype(np.float64), corpus.maps(rows).reshape(len(rows), -1), 1)[0]
    np.testing.assert_allclose(b.age_slope_mm_per_year.ravel(), slope, rtol=1e-5, atol=1e-9)
    corpus.identity[:] = 0  # one "identity" with every map: none has each expression once
    with pytest.raises(InputFileError, match="no training identity has all 20 expressions"):
        ev.training_baselines(corpus)


def test_band_power_counts_only_wavelengths_in_the_band():
    w = ev.band_weights(32, (2.0, 8.0))
    mask = np.ones((32, 32), bool)
    j = np.arange(32)
    inside = np.sin(2 * np.pi * j / 4.0)[None, :] * np.ones((32, 1))  # wavelength 4 texels
    outside = np.sin(2 * np.pi * j / 16.0)[:, None] * np.ones((1, 32))  # 16 texels
    p_in, p_out = ev.band_power(np.stack([inside, outside]), mask, w)
    assert p_in == pytest.approx(np.square(inside).sum(), rel=1e-5)  # Parseval: all of its power
    assert p_out == pytest.approx(0.0, abs=1e-6)


def test_oracle_scores_zero_error_and_captures_all_change(setup):
    gen, corpus, mask, base = setup
    r = ev.edit_scores(Oracle(gen, corpus), corpus, mask, gen, base)
    assert r["identities"] == 3 and r["source"]["corpus"] == 3 and r["source"]["render"] == 0
    assert r["reconstruction_rmse_mm"] < 1e-7
    for kind, k in r["kinds"].items():
        m = k["methods"]
        for name in ("direct", "residual"):
            assert m[name]["rmse_mm"] < 1e-6, (kind, name)
            assert m[name]["change_captured"] == pytest.approx(1.0, abs=1e-5)
            assert m[name]["change_r2"] == pytest.approx(1.0, abs=1e-5)
            assert m[name]["rms_ratio"] == pytest.approx(1.0, abs=1e-6)
            assert m[name]["band_power_ratio"] == pytest.approx(1.0, abs=1e-5)
            assert m[name]["beats_unchanged"] == k["edits"]
        # Leaving the map unchanged misses exactly the true change; zero misses the whole truth.
        assert m["unchanged"]["rmse_mm"] == pytest.approx(k["rms_true_change_mm"], rel=1e-6)
        assert m["unchanged"]["change_captured"] == 0 and m["unchanged"]["change_r2"] == pytest.approx(0, abs=1e-9)
        assert m["zero"]["rmse_mm"] == pytest.approx(k["rms_truth_mm"], rel=1e-6)
    assert r["kinds"]["expression"]["edits"] == 3 * 19 and r["kinds"]["older"]["edits"] == 3
    assert r["kinds"]["from expression"]["edits"] == 3 * 19  # a preset source to the 18 others and neutral
    # Additive expressions: the training mean delta is every identity's exact change, from neutral or a preset.
    for kind in ("expression", "from expression"):
        assert r["kinds"][kind]["methods"]["mean delta"]["rmse_mm"] < 1e-6
    # The mean map's RMSE at expression 1, by hand over the three test identities.
    truth = corpus.maps(corpus.indices(identity=[7, 8, 9], expression=1))
    hand = np.sqrt(np.mean(np.square(base.mean_map_mm.astype(np.float64) - truth)))
    assert r["per_expression_rmse_mm"]["x1"]["mean map"] == pytest.approx(hand, rel=1e-6)
    ages = [corpus.age[corpus.indices(identity=i)[0]] for i in (7, 8, 9)]
    assert r["kinds"]["older"]["mean_abs_delta_age_years"] == pytest.approx(
        np.mean([min(a + 20, 80) - a for a in ages]), rel=1e-5
    )
    s = r["code_swap"]
    assert s["pairs"] == 2 and s["own_rmse_mm"] < 1e-7
    assert s["swapped_rmse_mm"] == pytest.approx(s["perfect_model_swapped_rmse_mm"], rel=1e-6)
    assert s["identity_signal"] == pytest.approx(1.0, rel=1e-6)
    md = ev.markdown(r)
    assert "| residual | 0.0000 | 57/57 |" in md and "Code swap (2 pairs" in md


def test_a_decoder_that_ignores_its_code_scores_no_disentanglement_and_no_swap_cost(setup):
    gen, corpus, mask, base = setup
    test_ids = [7, 8, 9]
    blind = IgnoresIdentity(gen, corpus)
    d = ev.disentanglement_scores(blind, corpus, test_ids, mask)
    assert d["mean_std_mm"] == 0.0  # the raw Table 2 spread: a "perfect" 0
    assert d["normalised"] is None and d["decoder_ignores_identity"]  # normalised: undefined, not 0
    s = ev.edit_scores(blind, corpus, mask, gen, base)["code_swap"]
    assert s["cost_mm"] == 0.0 and s["cost_ratio"] == pytest.approx(1.0) and s["identity_signal"] == 0.0
    assert s["perfect_model_swapped_rmse_mm"] > 0.05
    # A code that keeps all of the expression scores the maps' own ratio, at any decoder depth.
    full = ev.disentanglement_scores(Copies(1.0), corpus, test_ids, mask)
    shallow = ev.disentanglement_scores(Copies(1e-3), corpus, test_ids, mask)
    assert shallow["mean_std_mm"] == pytest.approx(full["mean_std_mm"] * 1e-3, rel=1e-4)
    assert shallow["normalised"] == pytest.approx(full["normalised"], rel=1e-4)
    assert full["normalised"] == pytest.approx(full["truth_normalised"], rel=1e-5) and full["normalised"] > 0.1
    maps = [corpus.maps(corpus.indices(identity=i)) for i in test_ids]
    within = np.mean([m.std(0).mean() for m in maps])
    across = np.stack([m[0] for m in maps]).std(0).mean()
    assert full["truth_normalised"] == pytest.approx(within / across, rel=1e-5)
