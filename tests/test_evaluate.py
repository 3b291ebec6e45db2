"""`eval` on tiny runs: the report's structure and figures that must hold whatever the training."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")


def test_eval_report(ict_model, tmp_path):
    from sdvae_addon.cli import main
    from sdvae_addon.corpus.synth import SynthConfig, synthesize

    synthesize(tmp_path / "corpus", SynthConfig(identities=10, seed=4, size=32, workers=1, misalign_px=0.0))
    common = [
        "--data",
        str(tmp_path / "corpus"),
        "--size",
        "32",
        "--steps",
        "8",
        "--batch",
        "4",
        "--val-every",
        "8",
        "--ckpt-every",
        "8",
    ]
    assert main(["train", "--out", str(tmp_path / "with"), "--latent", "8", *common]) == 0
    assert main(["train", "--out", str(tmp_path / "without"), "--latent", "8", "--no-disentangle", *common]) == 0
    assert main(["train", "--out", str(tmp_path / "z4"), "--latent", "4", *common]) == 0
    assert (
        main(
            [
                "eval",
                "--run",
                str(tmp_path / "with"),
                "--data",
                str(tmp_path / "corpus"),
                "--out",
                str(tmp_path / "report"),
                "--sweep",
                str(tmp_path / "z4"),
                "--without",
                str(tmp_path / "without"),
            ]
        )
        == 0
    )
    r = json.loads((tmp_path / "report" / "eval.json").read_text())
    assert set(r["rmse_test_mm"]) == {"sdvae", "pca", "bilinear", "zero", "mean map"}
    # The predictors that read no input: the same at every latent size and noise level, and the zero predictor's
    # RMSE is the test maps' own RMS.
    from sdvae_addon.corpus.store import Corpus

    corpus = Corpus(tmp_path / "corpus")
    x = corpus.maps(corpus.indices("test"))
    mask = np.abs(corpus.maps(corpus.indices("train")[:64])).sum(0) > 0
    assert (
        r["rmse_test_mm"]["zero"]["4"]
        == r["rmse_test_mm"]["zero"]["8"]
        == pytest.approx(float(np.sqrt(np.mean(np.square(x[:, mask].astype(np.float64))))), rel=1e-5)
    )
    assert set(r["noise_rmse_mm"]["mean map"].values()) == {r["rmse_test_mm"]["mean map"]["8"]}
    # The ceiling: the expected map is closer to each capture than the structure alone, which is closer than zero
    # (misalign 0: what is left is the capture's noise and re-recorded texture), on the same test maps.
    ceil = r["ceiling_rmse_mm"]
    assert ceil["identities"] == 1 and ceil["zero"] == pytest.approx(r["rmse_test_mm"]["zero"]["8"], rel=1e-5)
    assert 0.0 < ceil["expected"] < ceil["structure"] < ceil["zero"]
    assert "Ceiling on these captures" in (tmp_path / "report" / "eval.md").read_text()
    assert r["age"]["with"]["zero_rmse_mm"] > 0 and r["age"]["with"]["mean_map_rmse_mm"] > 0
    # Editing: the corpus' neutral capture is the source (it equals the generator's render of that capture within
    # float16); the residual edit at the source state is the source itself, so it scores exactly as unchanged
    # against the expected map (the capture's noise), and unchanged = the true change.
    c = r["edits_from_capture"]
    assert c["identities"] == 1 and c["source"]["corpus"] == 1 and c["source_kind"] == "capture"
    neutral = c["per_expression_rmse_mm"]["neutral"]
    assert neutral["residual"] == pytest.approx(neutral["unchanged"], rel=1e-4, abs=1e-6)
    assert 0.003 < neutral["unchanged"] < 0.05  # the capture's own noise: a capture is not the expected map
    # From the expected map, the residual edit at the source state is the truth itself.
    e = r["edits"]
    assert e["source_kind"] == "expected" and e["per_expression_rmse_mm"]["neutral"]["residual"] < 1e-5
    for k in e["kinds"].values():
        assert k["methods"]["unchanged"]["rmse_mm"] == pytest.approx(k["rms_true_change_mm"], rel=1e-6)
    assert r["disentangle"]["with"]["normalised"] is None  # one test identity: no spread across identities
    assert not r["disentangle"]["with"]["decoder_ignores_identity"]
    md = (tmp_path / "report" / "eval.md").read_text()
    assert "## Editing from the expected map (1 test identities" in md and "## Editing from the capture (1" in md
    assert set(r["rmse_test_mm"]["pca"]) == {"4", "8"} == set(r["rmse_test_mm"]["sdvae"])
    assert set(r["noise_rmse_mm"]) == {"sdvae", "pca", "bilinear", "zero", "mean map"}
    assert len(r["noise_rmse_mm"]["pca"]) == 3
    assert set(r["disentangle"]) == {"with", "without"} and r["disentangle"]["with"]["mean_std_mm"] >= 0
    assert r["age"]["with"]["spread_mm"] >= 0 and r["age"]["with"]["unchanged_rmse_mm"] > 0
    assert r["budget"]["sdvae_8"]["samples"] == 32 and r["test_identities"] == 1
    # PCA with more components explains the test maps at least as well; noise never helps.
    assert r["rmse_test_mm"]["pca"]["8"] <= r["rmse_test_mm"]["pca"]["4"] + 1e-9
    noise = r["noise_rmse_mm"]["pca"]
    values = [noise[k] for k in sorted(noise, key=float)]
    assert values == sorted(values)
    assert (tmp_path / "report" / "eval.md").read_text().startswith("| test RMSE (mm) |")
    assert (tmp_path / "report" / "eval.png").stat().st_size > 1000
    assert np.isfinite(r["rmse_test_mm"]["bilinear"]["8"])
    # --only edits: the editing section alone, for the main run, without the baselines' fits.
    out = tmp_path / "edits"
    args = ["eval", "--run", str(tmp_path / "with"), "--data", str(tmp_path / "corpus"), "--out", str(out)]
    assert main([*args, "--only", "edits"]) == 0
    only = json.loads((out / "eval.json").read_text())
    assert "rmse_test_mm" not in only and only["edits"]["kinds"] == e["kinds"]
    assert only["disentangle"]["with"]["mean_std_mm"] == pytest.approx(r["disentangle"]["with"]["mean_std_mm"])
    assert (out / "eval.md").read_text().startswith("| disentanglement") and not (out / "eval.png").exists()
