"""The age-from-detail estimator (`fit/age_estimate.py`): features, fitting, files, and the shipped one on held-out
generator identities."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.errors import CheckpointError, ShapeError
from sdvae_addon.fit import age_estimate as ae


def _textured(rng, gain: float, size: int = 64) -> np.ndarray:
    return (rng.normal(0, 1, (size, size)) * gain).astype(np.float32)


def test_fit_reads_a_known_energy_law_and_survives_holes(tmp_path):
    """Maps whose detail grows as exp(age / 40): the estimator recovers the age, also with half the map missing
    (unmeasured regions count as average), and comes back from its file."""
    rng = np.random.default_rng(0)
    ages = rng.uniform(16, 80, 200)
    full = np.ones((64, 64), bool)
    rows = np.stack([ae.features(_textured(rng, np.exp(a / 40)), full) for a in ages])
    est = ae.AgeEstimator.fit(rows, ages)
    test_ages = np.array([20.0, 45.0, 70.0])
    maps = [_textured(rng, np.exp(a / 40)) for a in test_ages]
    got = np.array([est(m, full) for m in maps])
    np.testing.assert_allclose(got, test_ages, atol=3.0)  # measured: within 1 year
    half = full.copy()
    half[:, 32:] = False
    got_half = np.array([est(m, half) for m in maps])
    assert np.isnan(ae.features(maps[0], half)).sum() == 2 * 4 * len(ae.BANDS)  # 8 of 16 regions unmeasured
    np.testing.assert_allclose(got_half, test_ages, atol=6.0)
    back = ae.AgeEstimator.load(est.save(tmp_path / "m.age.json"))
    np.testing.assert_allclose([back(m, full) for m in maps], got, atol=1e-9)
    with pytest.raises(ShapeError, match="no measured texel"):
        est(maps[0], np.zeros((64, 64), bool))
    (tmp_path / "bad.age.json").write_text('{"format": "something else"}')
    with pytest.raises(CheckpointError, match="not an SDVAE age estimator"):
        ae.AgeEstimator.load(tmp_path / "bad.age.json")


def test_shipped_estimator_tells_young_from_old_generator_faces(ict_model):
    """The shipped `default.age.json` on identities of a seed no corpus uses, rendered at 22 and at 62 years (as
    captured): every older rendering is estimated older, by 25 years or more on average."""
    from sdvae_addon.corpus.expressions import expression_table
    from sdvae_addon.corpus.generator import DetailGenerator
    from sdvae_addon.model.checkpoint import resolve

    est = ae.load_beside(resolve("default"))
    assert est is not None and est.meta["test_mae_years"] < 6.0
    # Fitted on the expected maps too (a scan's skin has no capture's re-recorded texture): on the TEST identities'
    # expected maps unbiased (measured -0.4 years; an estimator of captures alone read them 4.8 years younger).
    assert est.meta["expected_maps"] and abs(est.meta["test_expected_bias_years"]) < 1.5
    assert est.meta["test_expected_mae_years"] < 5.0
    gen = DetailGenerator(ict_model)
    mask = gen.anatomy.face_mask > 0.5
    table = expression_table(ict_model.expression_names)
    young, old = [], []
    for i in range(4):
        person = gen.identity(4242, i)
        young.append(est(gen.render(person, table[i], age=22.0, capture=i), mask))
        old.append(est(gen.render(person, table[i], age=62.0, capture=i), mask))
    print("young", np.round(young, 1), "old", np.round(old, 1))
    assert all(o > y for o, y in zip(old, young, strict=True)) and np.mean(old) - np.mean(young) > 25.0
    clean = [est(gen.render(gen.identity(4242, i), table[i], age=a), mask) for i in range(4) for a in (22.0, 62.0)]
    print("expected maps", np.round(clean, 1))
    assert abs(np.mean(clean) - 42.0) < 5.0 and np.mean(clean[1::2]) - np.mean(clean[::2]) > 25.0


def test_cli_without_a_corpus_says_how_to_make_one(tmp_path, capsys):
    from sdvae_addon.cli import main

    out = tmp_path / "m.age.json"
    assert main(["age-estimator", "--data", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "make corpus" in capsys.readouterr().err and not out.exists()
