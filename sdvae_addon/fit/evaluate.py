"""`eval-fit scan`: scan fitting end to end on synthetic scans with ground truth (issue 18, item 6).

Per case: detail-map RMSE against the truth in the visible and in the missing region for the large-scale fit
alone (zero map), the extracted map and the scan denoiser's (visible only), the same energy with a PCA-128 basis
(fitted on generator maps of the training seed) and SDVAE; the large-scale errors (similarity, surface); and the
edit test: the fitted identity decoded at other expressions and ages against the generator's truth, beside leaving
the map unchanged.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from ..paths import atomic_path, atomic_write_text
from .synthetic import HOLES, make_synthetic_scan

TRAIN_SEED = 0  # the corpus seed the shipped checkpoint was trained on
EDIT_EXPRESSIONS = (1, 3, 11)  # FaceScape table rows: smile, anger, lip puckerer
EDIT_AGE_SHIFT_YEARS = 25.0


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    cases: int = 4
    seed: int = 0
    levels: int = 2  # subdivision of the synthetic scans (2: ~170k vertices before decimation)
    pca_latent: int = 128
    pca_identities: int = 16  # x 20 expressions of the training seed (when pca_corpus is None)
    # The stored corpus the checkpoint was trained on: PCA-128 is then fitted on its training maps (up to
    # baselines.CORPUS_PCA_MAPS), the data the SDVAE saw; None: on pca_identities generator identities (fast,
    # for tests).
    pca_corpus: str | None = None
    known_age: bool = False  # give each fit the true age (`fit-scan --age`) instead of fitting it


def _rmse(a, b, mask) -> float | None:
    return float(np.sqrt(np.mean((a - b)[mask] ** 2))) if mask.any() else None


def train_pca(model, gen, cfg: EvalConfig):
    """PCA-128 of the corpus' training maps (cfg.pca_corpus) or of generator maps of the training seed (each
    expression its own capture, as the corpus). Returns (PCA, number of maps, where they came from)."""
    from ..corpus.expressions import expression_table
    from ..model.baselines import PCABaseline, corpus_pca

    mask = gen.anatomy.face_mask > 0
    if cfg.pca_corpus is not None:
        from ..corpus.store import Corpus

        corpus = Corpus(cfg.pca_corpus)
        pca, n = corpus_pca(corpus, corpus.indices("train"), cfg.pca_latent, mask)
        return pca, n, f"{n} training maps of {corpus.path}"
    table = expression_table(model.expression_names)
    maps = []
    for i in range(cfg.pca_identities):
        person = gen.identity(TRAIN_SEED, i)
        maps += [gen.render(person, code, capture=e) for e, code in enumerate(table)]
    maps = np.stack(maps)
    source = f"{len(maps)} generator maps of seed {TRAIN_SEED}"
    return PCABaseline.fit(maps, cfg.pca_latent, mask=mask), len(maps), source


def evaluate_scan_fits(cfg: EvalConfig = EvalConfig(), checkpoint="default", progress=None) -> dict:
    from ..api import DetailModel
    from ..corpus.expressions import expression_table
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict
    from .detail_fit import fit_pca
    from .scan import fit_scan
    from .shape import limit_vertices

    say = progress or (lambda text: None)
    model = load_ict()
    gen = DetailGenerator(model)
    dm = DetailModel.load(checkpoint)
    face = gen.anatomy.face_mask > 0.5
    t = time.perf_counter()
    pca, n_train, pca_source = train_pca(model, gen, cfg)
    say(f"PCA-{cfg.pca_latent} on {pca_source}: {time.perf_counter() - t:.0f} s")
    table = expression_table(model.expression_names)
    cases, pictures = [], []
    for k in range(cfg.cases):
        rng = np.random.default_rng([cfg.seed, k])
        hole = HOLES[k % len(HOLES)]
        syn = make_synthetic_scan(
            model, gen, seed=cfg.seed * 1000 + k, levels=cfg.levels, hole=hole,
            decimate_mm=float(rng.uniform(0.5, 0.9)) if k % 2 else None,
        )  # fmt: skip
        fit = fit_scan(syn.scan, landmarks=syn.landmarks, face_model=model, detail_model=dm,
                       age_years=syn.age_years if cfg.known_age else None)  # fmt: skip
        truth = syn.map_mm
        visible = fit.mask & face & ~syn.missing
        missing = face & syn.missing
        pca_map = fit_pca(pca, fit.extracted_map_mm, fit.mask, n_train) * gen.anatomy.face_mask
        rows = {
            "zero": {"visible": _rmse(0 * truth, truth, visible), "missing": _rmse(0 * truth, truth, missing)},
            "extracted": {"visible": _rmse(fit.extracted_map_mm, truth, visible), "missing": None},
            "pca128": {"visible": _rmse(pca_map, truth, visible), "missing": _rmse(pca_map, truth, missing)},
            "sdvae": {
                "visible": _rmse(fit.fitted_map_mm, truth, visible),
                "missing": _rmse(fit.fitted_map_mm, truth, missing),
            },  # fmt: skip
        }
        if fit.denoised_map_mm is not None:  # the scan denoiser's map (what the completed map holds where measured)
            rows["extracted_denoised"] = {"visible": _rmse(fit.denoised_map_mm, truth, visible), "missing": None}
        completed = fit.completed_map_mm
        # The edit source's state as Fit to Scan sets it: the large-scale fit's expression and the fitted age.
        state = (fit.z_id, fit.expression, fit.age_years)
        if dm.edit_head is not None:  # what Fit to Scan gives with Denoise Source: the scan's noise taken out
            clean = dm.edit(completed, *state, fit.expression, fit.age_years, denoise=True)
            clean = clean * gen.anatomy.face_mask
            rows["completed_denoised"] = {
                "visible": _rmse(clean, truth, visible),
                "missing": _rmse(clean, truth, missing),
            }  # fmt: skip
        # The edit test: other expressions and ages of the same person, against the generator's truth.
        source = dm.decode(*state) * gen.anatomy.face_mask
        edits = {"unchanged": [], "unchanged_completed": [], "direct": [], "residual": []}
        if dm.edit_head is not None:
            edits |= {"residual_head": [], "residual_head_denoised": []}
        # Each edit as a user makes it: from the source state (expression and age) to a preset expression at
        # the fitted age, or the fitted expression 25 years older or younger; the truth is the same edit of the
        # true state. (truth code, truth age, model code, model age)
        ages = [min(syn.age_years + EDIT_AGE_SHIFT_YEARS, 68.0), max(syn.age_years - EDIT_AGE_SHIFT_YEARS, 16.0)]
        targets = [(table[e], syn.age_years, table[e], fit.age_years) for e in EDIT_EXPRESSIONS]
        shifted = [float(np.clip(fit.age_years + a - syn.age_years, 16, 80)) for a in ages]
        targets += [(syn.expression, a, fit.expression, b) for a, b in zip(ages, shifted, strict=True)]
        for code, age, fit_code, fit_age in targets:
            want = gen.render(syn.person, code, age=age)
            direct = dm.decode(fit.z_id, fit_code, fit_age) * gen.anatomy.face_mask
            edits["unchanged"].append(_rmse(fit.fitted_map_mm, want, face))
            edits["unchanged_completed"].append(_rmse(completed, want, face))
            edits["direct"].append(_rmse(direct, want, face))
            edits["residual"].append(_rmse(completed + direct - source, want, face))
            if dm.edit_head is not None:  # the product's residual edit: G's change and the head's local part
                for key, den in (("residual_head", False), ("residual_head_denoised", True)):
                    moved = dm.edit(completed, *state, fit_code, fit_age, denoise=den) * gen.anatomy.face_mask
                    edits[key].append(_rmse(moved, want, face))
        true_v = syn.similarity.apply(limit_vertices(model, syn.identity, syn.expression))
        fit_v = fit.similarity.apply(limit_vertices(model, fit.identity, fit.expression))
        rel = fit.similarity.rotation.T @ syn.similarity.rotation
        case = {
            "case": k,
            "hole": hole,
            "units": syn.units,
            "noise_mm": syn.noise_mm,
            "scan_vertices": int(len(syn.scan.vertices)),
            "age_years": syn.age_years,
            "fitted_age_years": fit.age_years,
            "age_source": fit.report["age_source"],
            "age_estimate": fit.report["age_estimate"],
            "rotation_error_deg": float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))),
            "scale_error": float(fit.similarity.scale / syn.similarity.scale - 1),
            "surface_rms_mm": float(np.sqrt(((true_v - fit_v) ** 2).sum(1).mean()) * 10 / syn.similarity.scale),
            "coverage": fit.report["coverage"],
            "rmse_mm": rows,
            "edit_rmse_mm": {k2: float(np.mean(v)) for k2, v in edits.items()},
            "scan_to_surface_mm": fit.report["scan_to_surface_mm"],
            "time_s": fit.report["time_s"],
        }
        cases.append(case)
        # what Fit to Scan's Scan detail shows (Denoise Source off)
        pictures.append(
            (truth, fit.extracted_map_mm, pca_map, fit.fitted_map_mm, completed, fit.mask, syn.missing, hole)
        )
        shown = [m for m in ("zero", "extracted", "extracted_denoised", "pca128", "sdvae") if m in rows]
        say(f"case {k} ({hole}, {syn.units}, {len(syn.scan.vertices):,} vertices): visible {'/'.join(shown)} "
            + "/".join(f"{rows[m]['visible']:.4f}" for m in shown)
            + " mm, missing zero/PCA/SDVAE "
            + "/".join(f"{rows[m]['missing']:.4f}" for m in ("zero", "pca128", "sdvae"))
            + " mm; edit unchanged/direct/residual " + "/".join(f"{case['edit_rmse_mm'][m]:.4f}"
                                                                for m in ("unchanged", "direct", "residual"))
            + f"; {fit.report['time_s']['total']:.0f} s")  # fmt: skip
    return {"config": dataclasses.asdict(cfg), "checkpoint": str(dm.source), "pca_fitted_on": pca_source,
            "cases": cases, "summary": _summary(cases), "_pictures": pictures}  # fmt: skip


def _summary(cases: list[dict]) -> dict:
    def mean(method, region):
        vals = [c["rmse_mm"][method][region] for c in cases if c["rmse_mm"][method][region] is not None]
        return float(np.mean(vals)) if vals else None

    methods = [m for m in cases[0]["rmse_mm"]]
    out = {f"{m}_{r}_mm": mean(m, r) for m in methods for r in ("visible", "missing")}
    out.pop("extracted_missing_mm")
    out.pop("extracted_denoised_missing_mm", None)
    for k in cases[0]["edit_rmse_mm"]:
        out[f"edit_{k}_mm"] = float(np.mean([c["edit_rmse_mm"][k] for c in cases]))
    out["surface_rms_mm"] = float(np.mean([c["surface_rms_mm"] for c in cases]))
    out["rotation_error_deg"] = float(np.mean([c["rotation_error_deg"] for c in cases]))
    out["targets"] = {
        "visible_sdvae_le_half_zero": out["sdvae_visible_mm"] <= 0.5 * out["zero_visible_mm"],
        "missing_sdvae_below_pca": out["sdvae_missing_mm"] < out["pca128_missing_mm"],
        "missing_sdvae_below_zero": out["sdvae_missing_mm"] < out["zero_missing_mm"],
        "edit_direct_below_unchanged": out["edit_direct_mm"] < out["edit_unchanged_mm"],
        # what Fit to Scan's Scan detail shows where the scan was measured
        "visible_extracted_le_half_zero": out["extracted_visible_mm"] <= 0.5 * out["zero_visible_mm"],
    }
    if "extracted_denoised_visible_mm" in out:  # the scan's detail as Fit to Scan keeps it (Denoise Scan on)
        out["targets"]["visible_extracted_denoised_le_half_zero"] = (
            out["extracted_denoised_visible_mm"] <= 0.5 * out["zero_visible_mm"]
        )
    if "completed_denoised_visible_mm" in out:
        t = out["targets"]
        t["visible_denoised_le_half_zero"] = out["completed_denoised_visible_mm"] <= 0.5 * out["zero_visible_mm"]
        t["edit_head_below_unchanged_completed"] = out["edit_residual_head_mm"] < out["edit_unchanged_completed_mm"]
    return out


def write_report(report: dict, out: Path) -> list[Path]:
    """REPORT.json and REPORT.png (one case per row: truth, extracted, PCA-128 fit, SDVAE fit, the completed map,
    mask), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    data = {k: v for k, v in report.items() if not k.startswith("_")}
    atomic_write_text(out, json.dumps(data, indent=1) + "\n")
    pics = report["_pictures"]
    fig, axes = plt.subplots(len(pics), 6, figsize=(12, 2.1 * len(pics)), squeeze=False)
    titles = ("truth", "extracted", "PCA-128 fit", "SDVAE fit", "Scan detail (denoised)", "valid / hole")
    for row, (truth, ex, pca_map, fitted, shown, mask, missing, hole) in zip(axes, pics, strict=True):
        for ax, img, title in zip(row[:5], (truth, ex, pca_map, fitted, shown), titles[:5], strict=True):
            ax.imshow(img, origin="lower", cmap="RdBu_r", vmin=-0.12, vmax=0.12)
            ax.set_title(title, fontsize=8)
        row[5].imshow(mask * 1.0 + missing * 0.4, origin="lower", cmap="gray", vmin=0, vmax=1.4)
        row[5].set_title(f"{titles[5]}: {hole}", fontsize=8)
        for ax in row:
            ax.set_axis_off()
    fig.suptitle("eval-fit scan: detail maps (mm, ±0.12), forehead up; Scan detail: the denoised extraction where "
                 "measured, the SDVAE fit in the holes", fontsize=9)  # fmt: skip
    fig.tight_layout()
    png = out.with_suffix(".png")
    buf = io.BytesIO()
    fig.savefig(buf, dpi=80)
    plt.close(fig)
    from PIL import Image

    with atomic_path(png) as tmp:  # 64 colours: a quarter of the size, the maps read the same
        Image.open(buf).convert("RGB").quantize(colors=64).save(tmp, optimize=True)
    return [out, png]
