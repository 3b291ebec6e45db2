"""The synthetic corpus: determinism, where each wrinkle family lies and what drives it, ageing, realism against
real FaceScape statistics, alignment, the synth command (resume included), and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from sdvae_addon.corpus import families as fam
from sdvae_addon.corpus.expressions import EXPRESSION_NAMES, expression_code, expression_table, parse_expression_arg
from sdvae_addon.errors import InputFileError, ShapeError


@pytest.fixture(scope="module")
def gen(ict_model):
    from sdvae_addon.corpus.generator import DetailGenerator

    return DetailGenerator(ict_model, 256)


@pytest.fixture(scope="module")
def table(ict_model):
    return expression_table(ict_model.expression_names)


def test_expression_table(ict_model, table):
    names = ict_model.expression_names
    assert table.shape == (20, 53) and EXPRESSION_NAMES[0] == "neutral" and not table[0].any()
    smile = table[EXPRESSION_NAMES.index("smile")]
    assert smile[names.index("mouthSmile_L")] == smile[names.index("mouthSmile_R")] == pytest.approx(0.8)
    assert table[EXPRESSION_NAMES.index("brow_raiser")][names.index("browInnerUp_L")] > 0.5
    assert len(set(map(tuple, table))) == 20  # 20 distinct codes


def test_deterministic_for_a_seed(gen, table):
    a = gen.render(gen.identity(7, 3), table[5])
    b = gen.render(gen.identity(7, 3), table[5])
    np.testing.assert_array_equal(a, b)
    c = gen.render(gen.identity(8, 3), table[5])
    d = gen.render(gen.identity(7, 4), table[5])
    assert np.abs(a - c).mean() > 0.02 and np.abs(a - d).mean() > 0.02


# family -> its main blendshape, and where anatomy puts it (checked against the landmarks in UV)
FAMILY_CASES = {
    "forehead_R": "browInnerUp_R",
    "forehead_L": "browOuterUp_L",
    "glabella": "browDown_L",
    "crows_feet_L": "eyeSquint_L",
    "crows_feet_R": "eyeSquint_R",
    "under_eye_R": "cheekSquint_R",
    "bunny_L": "noseSneer_L",
    "nasolabial_R": "mouthSmile_R",
    "marionette_L": "mouthFrown_L",
    "perioral": "mouthPucker",
    "chin": "mouthShrugLower",
    "neck": "jawOpen",
}


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    n = mask.shape[0]
    return (cols.mean() + 0.5) / n, (rows.mean() + 0.5) / n


@pytest.mark.parametrize("family", list(FAMILY_CASES))
def test_family_energy_rises_in_its_region_only(gen, ict_model, family):
    names = ict_model.expression_names
    shape_name = FAMILY_CASES[family]
    ident = gen.identity(3, 11, age=45.0)
    f = gen.family_names.index(family)
    layer = np.abs(ident.layers[f])
    region = layer > 0.25 * layer.max()  # the furrows themselves
    driven = [i for i, fa in enumerate(gen.family_names) if shape_name in fam.FAMILY_DRIVERS[fa]]
    elsewhere = ~ndimage.binary_dilation(np.any(np.abs(ident.layers[driven]) > 1e-5, axis=0), iterations=3)
    assert region.sum() > 8 and elsewhere.sum() > 20000  # thin wrinkles (1-2 texels) cover few texels
    energy_in, change_in, change_out = [], [], []
    rest = gen.render(ident, np.zeros(len(names), np.float32), high_pass=False)
    rest_dyn = gen.dynamic_map(ident, np.zeros(len(names), np.float32), 45.0)
    whole_out = []
    for c in (0.0, 0.25, 0.5, 0.75, 1.0):
        code = expression_code({shape_name: c}, names)
        m = gen.render(ident, code, high_pass=False)
        energy_in.append(float((m[region] ** 2).mean()))
        change_in.append(float(((m - rest)[region] ** 2).mean()))
        # The wrinkle families: nothing changes outside the driven families' furrows ...
        change_out.append(float(((gen.dynamic_map(ident, code, 45.0) - rest_dyn)[elsewhere] ** 2).mean()))
        whole_out.append(float(((m - rest)[elsewhere] ** 2).mean()))
    # The family's own energy rises with its coefficient; the region's total energy can dip at a weak activation
    # (a shallow furrow partly cancels the skin texture under it) but ends higher.
    assert all(b > a for a, b in zip(change_in, change_in[1:], strict=False)), change_in
    assert energy_in[-1] > energy_in[0] and energy_in[-1] == max(energy_in), energy_in
    assert change_in[-1] > 0.1 * energy_in[0]  # the wrinkles are a visible part of the region's relief
    assert max(change_out) < 1e-6 * change_in[-1], change_out
    # ... while the whole map changes a little everywhere (anatomy shifting with the skin's motion, texture
    # bunching where it is compressed), far less per texel than where the family's furrows lie.
    assert max(whole_out) < 0.35 * change_in[-1], (whole_out, change_in)

    # Anatomy: the family sits where the landmarks say it should (UV: subject's right at low u, forehead up).
    L = gen.anatomy.landmarks_uv
    u, v = _centroid(np.abs(ident.layers[f]) > 1e-4)
    kind, side = fam.kind(family), family[-1]
    lateral = (lambda x, ref: x < ref) if side == "R" else (lambda x, ref: x > ref)
    if kind == "forehead":
        assert v > L[17:27, 1].max() and lateral(u, 0.5)
    elif kind == "glabella":
        assert L[27, 1] - 0.01 < v < L[17:27, 1].max() + 0.04 and abs(u - 0.5) < 0.03
    elif kind == "crows_feet":
        assert lateral(u, L[36 if side == "R" else 45, 0]) and abs(v - L[36, 1]) < 0.04
    elif kind == "under_eye":
        assert v < L[40:42, 1].mean() and abs(u - L[36:42, 0].mean()) < 0.05
    elif kind == "bunny":
        assert L[30, 1] < v < L[27, 1] and lateral(u, 0.5)
    elif kind == "nasolabial":
        assert L[48, 1] - 0.04 < v < L[31, 1] + 0.02 and lateral(u, L[31, 0])
    elif kind == "marionette":
        assert v < L[54, 1] and lateral(u, 0.5)
    elif kind == "perioral":
        assert np.hypot(u - L[48:60, 0].mean(), v - L[48:60, 1].mean()) < 0.05
    elif kind == "chin":
        assert L[8, 1] < v < L[57, 1]
    elif kind == "neck":
        assert v < L[8, 1]


def test_age_raises_static_wrinkle_energy_monotonically(gen, table):
    ident = gen.identity(2, 5)
    ages = [16, 24, 32, 40, 48, 56, 64, 72, 80]
    static = [float((gen.static_map(ident, a) ** 2).mean()) for a in ages]
    assert all(b > a for a, b in zip(static, static[1:], strict=False)), static
    assert static[-1] > 2 * static[0]
    neutral = [float((gen.render(ident, table[0], a) ** 2).mean()) for a in ages]
    assert all(b > a for a, b in zip(neutral, neutral[1:], strict=False)), neutral
    # Dynamic wrinkles persist at rest with age: the neutral forehead of 70 has more than at 20.
    f = gen.family_names.index("forehead_L")
    assert gen.family_depths(ident, table[0], 70)[f] > 3 * gen.family_depths(ident, table[0], 20)[f]
    # ... and dynamic depth depends on the person (two identities, same code and age, differ).
    other = gen.identity(2, 6)
    raise_code = table[EXPRESSION_NAMES.index("brow_raiser")]
    assert abs(gen.family_depths(ident, raise_code, 45)[f] / gen.family_depths(other, raise_code, 45)[f] - 1) > 0.05


def test_statistics_match_real_facescape(gen, table):
    """Captures of identities aged 22-35 (FaceScape's) against the ten real identities' figures."""
    from sdvae_addon.corpus.preprocess import highpass
    from sdvae_addon.corpus.stats import FACESCAPE_REFERENCE, corpus_stats, expression_stats, region_labels

    n = 10
    rng = np.random.default_rng(7)
    idents = [gen.identity(0, i, age=float(rng.uniform(22, 35))) for i in range(n)]
    mask = gen.anatomy.core_mask
    per_identity = [np.stack([gen.render(ident, code, capture=e) for e, code in enumerate(table)]) for ident in idents]
    maps = [m for stack in per_identity for m in stack]
    stats = corpus_stats(maps, mask, np.repeat(np.arange(n), 20), np.tile(np.arange(20), n), EXPRESSION_NAMES)
    for key in ("std_mm", "p1_mm", "p99_mm", "beyond_0.1mm"):
        lo, hi = FACESCAPE_REFERENCE[key]["range"]
        assert lo <= stats["summary"][key]["median"] <= hi, (key, stats["summary"][key])
    assert 15 <= stats["summary"]["spectrum_peak_cycles"]["median"] <= 26, stats["summary"]["spectrum_peak_cycles"]
    regions = region_labels(gen.anatomy.landmarks_uv, gen.size, mask)
    hp = [np.stack([highpass(m, mask) for m in stack]) for stack in per_identity]
    ex = expression_stats(hp, mask, regions, EXPRESSION_NAMES)
    # Most of a map changes with expression (real, aligned: 0.52-0.75); without misregistration a little less.
    assert 0.5 <= ex["residual_fraction_aligned"]["median"] <= 0.75, ex["residual_fraction_aligned"]
    # The residual is finer than the static detail (real: ~44 vs ~32 cycles per map).
    assert ex["residual_centroid_cycles"]["median"] > ex["static_centroid_cycles"]["median"] + 6
    ranking = [r for r in ex["ranking"] if r != "neutral"]
    assert {"brow_raiser", "brow_lower"} <= set(ranking[:4]), ranking
    assert abs(sum(ex["region_shares"].values()) - 1) < 1e-6


def test_alignment_reduces_misregistration_5x(ict_model):
    from sdvae_addon.corpus import synth

    synth._init_worker(None, 256)
    item = synth.make_identity(4, seed=1, misalign_px=2.0, align=True)
    before, after = item["epe"]
    assert before == pytest.approx(2.0, rel=0.1)
    assert before / after >= 5.0, (before, after)
    truth = synth.make_identity(4, seed=1, misalign_px=0.0, align=False)["maps"]
    raw = [synth._WORKER["gen"].misalign(synth._WORKER["gen"].identity(1, 4), e, 2.0, truth[e])[0][0] for e in (3, 9)]
    mask = synth._WORKER["gen"].anatomy.core_mask > 0.5
    for raw_map, e in zip(raw, (3, 9), strict=True):
        err_raw = np.sqrt(((raw_map - truth[e])[mask] ** 2).mean())
        err_aligned = np.sqrt(((item["maps"][e] - truth[e])[mask] ** 2).mean())
        assert err_aligned < err_raw / 2, (err_raw, err_aligned)


def test_synth_command_resumes_to_the_same_bytes(ict_model, tmp_path):
    from sdvae_addon.corpus.dataset import DetailMapDataset
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    config = SynthConfig(identities=3, seed=5, size=64, maps_per_shard=20, workers=1)
    full = synthesize(tmp_path / "full", config)
    assert full.maps == 60 and full.epe_after_px < full.epe_before_px / 2  # 64 texels: DIS is coarse here

    class Stop(Exception):
        pass

    def stop_after_two(done, total):
        if done == 2:
            raise Stop

    with pytest.raises(Stop):
        synthesize(tmp_path / "resumed", config, progress=stop_after_two)
    again = synthesize(tmp_path / "resumed", config)
    assert again.generated == 1
    for p in sorted((tmp_path / "full" / "shards").iterdir()):
        assert p.read_bytes() == (tmp_path / "resumed" / "shards" / p.name).read_bytes(), p.name
    corpus = Corpus(tmp_path / "resumed")
    assert len(corpus) == 60 and corpus.size == 64 and tuple(corpus.code_names) == ict_model.expression_names
    assert set(np.unique(corpus.expression)) == set(range(20))
    np.testing.assert_allclose(corpus.code[corpus.expression == 1][0], expression_table(ict_model.expression_names)[1])
    assert ((16 <= corpus.age) & (corpus.age <= 68)).all()
    item = DetailMapDataset(corpus, split=None)[0]
    assert item["map"].shape == (1, 64, 64) and item["code"].shape == (53,)
    with pytest.raises(InputFileError, match="seed"):
        synthesize(tmp_path / "resumed", SynthConfig(identities=3, seed=6, size=64, maps_per_shard=20, workers=1))
    manifest = json.loads((tmp_path / "full" / "manifest.json").read_text())
    del manifest["code_names"]  # missing metadata
    (tmp_path / "full" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputFileError, match="lacks or mangles 'code_names'"):
        Corpus(tmp_path / "full")


def test_synth_and_stats_cli(ict_model, tmp_path):
    from sdvae_addon.cli import main

    assert (
        main(["synth", "--out", str(tmp_path / "c"), "--identities", "2", "--size", "64", "--workers", "1", "--json"])
        == 0
    )
    assert main(["synth", "--stats", str(tmp_path / "c"), "--json"]) == 0
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["complete"] and manifest["count"] == 40


def test_bad_input(gen, ict_model):
    names = ict_model.expression_names
    ident = gen.identity(0, 0)
    with pytest.raises(ShapeError, match="must have 53 entries"):
        gen.render(ident, np.zeros(52))
    with pytest.raises(ShapeError, match="NaN"):
        gen.render(ident, np.full(53, np.nan))
    with pytest.raises(ShapeError, match="age must be"):
        gen.render(ident, np.zeros(53), age=float("nan"))
    with pytest.raises(ShapeError, match="unknown expression name 'smile_L'"):
        expression_code({"smile_L": 1.0}, names)
    with pytest.raises(ShapeError, match="cannot read expression value"):
        parse_expression_arg("jawOpen=lots", names)
    np.testing.assert_array_equal(
        parse_expression_arg("jawOpen=0.5, mouthSmile_LR=1", names),
        expression_code({"jawOpen": 0.5, "mouthSmile_L": 1, "mouthSmile_R": 1}, names),
    )
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    with pytest.raises(ShapeError, match="at least 1"):
        synthesize("/nonexistent/x", SynthConfig(identities=0))


def test_synth_map_renders_ground_truth_at_any_age(ict_model, tmp_path, gen):
    from sdvae_addon.cli import main
    from sdvae_addon.detail import mapio

    out = tmp_path / "old_smile.exr"
    assert (
        main(
            [
                "synth-map",
                "--identity",
                "3",
                "--seed",
                "2",
                "--age",
                "85",
                "--preset",
                "smile",
                "--expression",
                "jawOpen=0.3",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    code = expression_table(ict_model.expression_names)[1] + expression_code(
        {"jawOpen": 0.3}, ict_model.expression_names
    )
    want = gen.render(gen.identity(2, 3), code, 85.0)
    np.testing.assert_array_equal(mapio.read_map(out), want)
