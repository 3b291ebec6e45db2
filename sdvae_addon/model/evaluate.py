"""`eval`: the paper's Table 1 / Fig. 4 (test RMSE against latent size; RMSE under noise), Table 2
(disentanglement with and without L_dis), and an age-disentanglement score the paper could not measure, on
held-out identities. Writes REPORT_DIR/eval.json, plots and a markdown table.

Definitions (all RMSE in mm, pooled over the face mask's texels of every test map):
- reconstruction: SDVAE encodes a map (posterior mean) and decodes it with the map's own expression and age;
  PCA projects it on its basis; the bilinear model fits identity weights to that single map with its known
  expression (`BilinearBaseline.reconstruct_each`).
- noise: the same with Gaussian noise of σ mm added to the input, scored against the clean map.
- disentanglement (Table 2): encode every expression of a test identity, decode each code with the neutral
  expression (and the identity's age); per-texel standard deviation across the decoded maps, mean over the mask;
  mean and median over identities. Lower = identity codes that do not carry expression.
- age: render test identities with the generator at several ages (neutral), encode each, decode all at one fixed
  age: the per-texel spread (as above; lower = codes that do not carry age). Re-ageing: encode at one age, decode
  at another, RMSE against the generator's true map at that age (and, for scale, the RMSE of doing nothing).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from ..paths import atomic_write_text
from .baselines import BilinearBaseline, PCABaseline, rmse_mm
from .net import normalise_age

log = logging.getLogger(__name__)

NOISE_SIGMAS_MM = (0.02, 0.05, 0.1)
AGES = (20.0, 30.0, 40.0, 50.0, 60.0)


def _decode(net, z, codes, ages, batch=32):
    import torch

    out = []
    with torch.no_grad():
        for k in range(0, len(z), batch):
            out.append(
                net.decode(
                    torch.from_numpy(z[k : k + batch]),
                    torch.from_numpy(codes[k : k + batch]),
                    torch.from_numpy(normalise_age(ages[k : k + batch])),
                ).numpy()[:, 0]
            )
    return np.concatenate(out)


def _encode(net, maps, batch=32):
    import torch

    out = []
    with torch.no_grad():
        for k in range(0, len(maps), batch):
            out.append(net.encode(torch.from_numpy(np.ascontiguousarray(maps[k : k + batch]))[:, None])[0].numpy())
    return np.concatenate(out)


def _spread(maps: np.ndarray, mask: np.ndarray) -> float:
    """Mean over the mask of the per-texel standard deviation across maps (K, H, W)."""
    return float(maps.std(axis=0)[mask].mean())


def sdvae_scores(net, corpus, test_rows, mask, sigmas=NOISE_SIGMAS_MM, seed=0) -> dict:
    x = corpus.maps(test_rows)
    codes = corpus.code[test_rows].astype(np.float32)
    ages = corpus.age[test_rows].astype(np.float32)
    rec = _decode(net, _encode(net, x), codes, ages)
    rng = np.random.default_rng(seed)
    noise = {}
    for s in sigmas:
        noisy = (x + rng.normal(0, s, x.shape) * mask).astype(np.float32)
        noise[s] = rmse_mm(_decode(net, _encode(net, noisy), codes, ages), x, mask)
    return {"rmse": rmse_mm(rec, x, mask), "noise": noise}


def disentanglement(net, corpus, test_ids, mask) -> dict:
    neutral = corpus.expression_names.index("neutral") if "neutral" in corpus.expression_names else 0
    stds = []
    for ident in test_ids:
        rows = corpus.indices(identity=int(ident))
        z = _encode(net, corpus.maps(rows))
        n_rows = rows[corpus.expression[rows] == neutral]
        code0 = corpus.code[n_rows[0]] if len(n_rows) else np.zeros(corpus.code.shape[1], np.float32)
        dec = _decode(net, z, np.repeat(code0[None].astype(np.float32), len(z), 0), corpus.age[rows].astype(np.float32))
        stds.append(_spread(dec, mask))
    return {"mean_std_mm": float(np.mean(stds)), "median_std_mm": float(np.median(stds)), "identities": len(stds)}


def age_scores(net, corpus, test_ids, mask, model_path=None, ages=AGES, fixed_age=40.0) -> dict | None:
    """Needs the synthetic generator (ground truth at any age): skipped for other corpora."""
    meta = corpus.meta or {}
    if "seed" not in meta or not str(meta.get("generator", "")).startswith("sdvae synthetic"):
        return None
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict

    gen = DetailGenerator(load_ict(model_path), corpus.size)
    code0 = np.zeros(corpus.code.shape[1], np.float32)
    spreads, reage, nothing = [], [], []
    for ident in test_ids:
        person = gen.identity(int(meta["seed"]), int(ident))
        truth = np.stack([gen.render(person, code0, a) for a in ages])  # (A, H, W)
        z = _encode(net, truth)
        at_fixed = _decode(net, z, np.repeat(code0[None], len(ages), 0), np.full(len(ages), fixed_age, np.float32))
        spreads.append(_spread(at_fixed, mask))
        # Re-age the youngest rendering to every other age.
        young = np.repeat(z[:1], len(ages), 0)
        reaged = _decode(net, young, np.repeat(code0[None], len(ages), 0), np.asarray(ages, np.float32))
        reage.append(rmse_mm(reaged[1:], truth[1:], mask))
        nothing.append(rmse_mm(np.repeat(truth[:1], len(ages) - 1, 0), truth[1:], mask))
    return {
        "ages": list(ages),
        "fixed_age": fixed_age,
        "spread_mm": float(np.mean(spreads)),
        "spread_median_mm": float(np.median(spreads)),
        "reaging_rmse_mm": float(np.mean(reage)),
        "unchanged_rmse_mm": float(np.mean(nothing)),
        "identities": len(test_ids),
    }


def baseline_scores(
    corpus, train_rows, test_rows, mask, latent_sizes, sigmas=NOISE_SIGMAS_MM, seed=0, max_train=None
) -> dict:
    rows = train_rows if max_train is None else train_rows[:max_train]
    x_train = corpus.maps(rows)
    x = corpus.maps(test_rows)
    rng = np.random.default_rng(seed)
    noisy = {s: (x + rng.normal(0, s, x.shape) * mask).astype(np.float32) for s in sigmas}
    out: dict = {"pca": {}, "bilinear": {}, "noise_pca": {}, "noise_bilinear": {}, "seconds": {}}
    # The bilinear model needs the training set as identities x expressions.
    ids = np.unique(corpus.identity[rows])
    e_count = len(corpus.expression_names)
    complete = [i for i in ids if (corpus.identity[rows] == i).sum() == e_count]
    order = {int(i): k for k, i in enumerate(complete)}
    tensor = np.zeros((len(complete), e_count, corpus.size, corpus.size), np.float32)
    for r, m in zip(rows, x_train, strict=True):
        i = int(corpus.identity[r])
        if i in order:
            tensor[order[i], int(corpus.expression[r])] = m
    exps = corpus.expression[test_rows]
    main = max(latent_sizes) if 128 not in latent_sizes else 128
    for z in latent_sizes:
        t = time.perf_counter()
        pca = PCABaseline.fit(x_train, z, mask)
        out["pca"][z] = rmse_mm(pca.reconstruct(x), x, mask)
        if z == main:
            out["noise_pca"] = {s: rmse_mm(pca.reconstruct(n), x, mask) for s, n in noisy.items()}
        out["seconds"][f"pca_{z}"] = time.perf_counter() - t
        t = time.perf_counter()
        rank = min(z, len(complete))
        bil = BilinearBaseline.fit(tensor, rank, None, mask)
        out["bilinear"][z] = rmse_mm(bil.reconstruct_each(x, exps), x, mask)
        if z == main:
            out["noise_bilinear"] = {s: rmse_mm(bil.reconstruct_each(n, exps), x, mask) for s, n in noisy.items()}
        out["seconds"][f"bilinear_{z}"] = time.perf_counter() - t
    out["main_latent"] = main
    return out


def evaluate(run, data, out_dir, sweep=(), without=None, latent_sizes=None, face_model=None) -> dict:
    """Evaluate the run (and sweep / ablation runs) on the corpus' test identities; write the report."""
    from ..corpus.store import Corpus
    from . import checkpoint

    corpus = Corpus(data)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    main = checkpoint.load(run)
    runs = {main.config.latent: main}
    for r in sweep:
        loaded = checkpoint.load(r)
        runs[loaded.config.latent] = loaded
    latent_sizes = sorted(set(latent_sizes or runs))
    mask_path = Path(run) / "face_mask.npy" if Path(run).is_dir() else None
    mask = (
        np.load(mask_path)
        if mask_path and mask_path.exists()
        else np.abs(corpus.maps(corpus.indices("train")[:64])).sum(0) > 0
    )
    test_rows = corpus.indices("test")
    test_ids = np.unique(corpus.identity[test_rows])
    report: dict = {
        "rmse_test_mm": {"sdvae": {}, "pca": {}, "bilinear": {}},
        "noise_rmse_mm": {},
        "disentangle": {},
        "age": {},
        "budget": {},
        "test_identities": len(test_ids),
        "test_maps": len(test_rows),
    }
    for z, loaded in sorted(runs.items()):
        s = sdvae_scores(loaded.model, corpus, test_rows, mask)
        report["rmse_test_mm"]["sdvae"][z] = s["rmse"]
        if loaded is main:
            report["noise_rmse_mm"]["sdvae"] = s["noise"]
        report["budget"][f"sdvae_{z}"] = _budget(loaded)
    base = baseline_scores(corpus, corpus.indices("train"), test_rows, mask, latent_sizes)
    report["rmse_test_mm"]["pca"] = base["pca"]
    report["rmse_test_mm"]["bilinear"] = base["bilinear"]
    report["noise_rmse_mm"]["pca"] = base["noise_pca"]
    report["noise_rmse_mm"]["bilinear"] = base["noise_bilinear"]
    report["budget"]["baselines_fit_s"] = base["seconds"]
    report["disentangle"]["with"] = disentanglement(main.model, corpus, test_ids, mask)
    if without is not None:
        ablation = checkpoint.load(without)
        report["disentangle"]["without"] = disentanglement(ablation.model, corpus, test_ids, mask)
        report["budget"]["sdvae_without_dis"] = _budget(ablation)
        report["age"]["without"] = age_scores(ablation.model, corpus, test_ids, mask, face_model)
    report["age"]["with"] = age_scores(main.model, corpus, test_ids, mask, face_model)
    atomic_write_text(out_dir / "eval.json", json.dumps(report, indent=2))
    atomic_write_text(out_dir / "eval.md", markdown(report))
    try:
        plot(report, out_dir / "eval.png")
    except ImportError:
        pass
    return report


def _budget(loaded) -> dict:
    """Training budget of a run: its whole length, and for a run's best checkpoint the step that was selected."""
    from .checkpoint import BEST_FILE, CHECKPOINT_FILE

    st = loaded.train_state
    out = {
        "minutes": round(float(st.get("elapsed_s", 0)) / 60, 1),
        "samples": int(st.get("samples", 0)),
        "steps": int(st.get("step", 0)),
        "world_size": int(st.get("world_size", 1)),
    }
    last = loaded.path.with_name(CHECKPOINT_FILE)
    if loaded.path.name == BEST_FILE and last.is_file():
        from ..runtime import read_info

        whole = read_info(last).train_state
        out.update(
            selected_step=out["steps"],
            selected_val_rmse_mm=st.get("val_rmse_mm"),
            minutes=round(float(whole.get("elapsed_s", 0)) / 60, 1),
            samples=int(whole.get("samples", 0)),
            steps=int(whole.get("step", 0)),
        )
    return out


def markdown(r: dict) -> str:
    sizes = sorted({int(z) for m in r["rmse_test_mm"].values() for z in m})
    lines = ["| test RMSE (mm) | " + " | ".join(f"Z = {z}" for z in sizes) + " |", "|---|" + "---|" * len(sizes)]
    for model, vals in r["rmse_test_mm"].items():
        cells = [f"{vals[z]:.4f}" if z in vals else "–" for z in sizes]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    sig = sorted({float(s) for m in r["noise_rmse_mm"].values() for s in m})
    lines += [
        "",
        "| RMSE under noise (mm) | " + " | ".join(f"σ = {s:g} mm" for s in sig) + " |",
        "|---|" + "---|" * len(sig),
    ]
    for model, vals in r["noise_rmse_mm"].items():
        lines.append(f"| {model} | " + " | ".join(f"{vals[s]:.4f}" if s in vals else "–" for s in sig) + " |")
    lines += ["", "| disentanglement (std of decodings at neutral, mm) | mean | median |", "|---|---|---|"]
    for k, v in r["disentangle"].items():
        lines.append(f"| {k} L_dis | {v['mean_std_mm']:.4f} | {v['median_std_mm']:.4f} |")
    for k, v in r["age"].items():
        if v:
            lines += [
                "",
                f"Age ({k} L_dis): spread at a fixed age {v['spread_mm']:.4f} mm; re-ageing RMSE "
                f"{v['reaging_rmse_mm']:.4f} mm (unchanged map: {v['unchanged_rmse_mm']:.4f} mm).",
            ]
    lines += ["", "Budget: " + "; ".join(f"{k}: {v}" for k, v in r["budget"].items())]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for model, vals in r["rmse_test_mm"].items():
        zs = sorted(int(z) for z in vals)
        axes[0].plot(zs, [vals[z] for z in zs], marker="o", label=model)
    axes[0].set_xscale("log", base=2)
    axes[0].set_xlabel("latent size")
    axes[0].set_ylabel("test RMSE (mm)")
    axes[0].legend()
    for model, vals in r["noise_rmse_mm"].items():
        ss = sorted(float(s) for s in vals)
        axes[1].plot(ss, [vals[s] for s in ss], marker="o", label=model)
    axes[1].set_xlabel("input noise σ (mm)")
    axes[1].set_ylabel("RMSE to the clean map (mm)")
    axes[1].legend()
    fig.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
