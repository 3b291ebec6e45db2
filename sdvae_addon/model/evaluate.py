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
- every RMSE table also carries the zero predictor and the mean map (the mean of every training map), which read
  no input: a model must beat them to carry anything about the map.
- editing, Table 2's normalisation and the code swap: `evaluate_edits` (`eval --only edits` runs just those).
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
from .evaluate_edits import spread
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
    """Table 2, with its normalisation by the spread across identities (`evaluate_edits.disentanglement_scores`)."""
    from .evaluate_edits import NetCodec, disentanglement_scores

    return disentanglement_scores(NetCodec(net), corpus, test_ids, mask)


def age_scores(
    net, corpus, test_ids, mask, model_path=None, ages=AGES, fixed_age=40.0, mean_map_mm=None
) -> dict | None:
    """Needs the synthetic generator (ground truth at any age): skipped for other corpora."""
    meta = corpus.meta or {}
    if "seed" not in meta or not str(meta.get("generator", "")).startswith("sdvae synthetic"):
        return None
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict

    gen = DetailGenerator(load_ict(model_path), corpus.size)
    code0 = np.zeros(corpus.code.shape[1], np.float32)
    spreads, reage, nothing, zero, mean = [], [], [], [], []
    for ident in test_ids:
        person = gen.identity(int(meta["seed"]), int(ident))
        truth = np.stack([gen.render(person, code0, a) for a in ages])  # (A, H, W)
        z = _encode(net, truth)
        at_fixed = _decode(net, z, np.repeat(code0[None], len(ages), 0), np.full(len(ages), fixed_age, np.float32))
        spreads.append(spread(at_fixed, mask))
        # Re-age the youngest rendering to every other age.
        young = np.repeat(z[:1], len(ages), 0)
        reaged = _decode(net, young, np.repeat(code0[None], len(ages), 0), np.asarray(ages, np.float32))
        reage.append(rmse_mm(reaged[1:], truth[1:], mask))
        nothing.append(rmse_mm(np.repeat(truth[:1], len(ages) - 1, 0), truth[1:], mask))
        zero.append(rmse_mm(np.zeros_like(truth[1:]), truth[1:], mask))
        if mean_map_mm is not None:
            mean.append(rmse_mm(np.broadcast_to(mean_map_mm, truth[1:].shape), truth[1:], mask))
    return {
        "ages": list(ages),
        "fixed_age": fixed_age,
        "spread_mm": float(np.mean(spreads)),
        "spread_median_mm": float(np.median(spreads)),
        "reaging_rmse_mm": float(np.mean(reage)),
        "unchanged_rmse_mm": float(np.mean(nothing)),
        "zero_rmse_mm": float(np.mean(zero)),
        "mean_map_rmse_mm": float(np.mean(mean)) if mean else None,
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


CEILING_IDENTITIES = 20  # test identities the ceiling is measured on (two renders per map)


def ceiling_scores(corpus, gen, test_ids, mask, max_identities: int = CEILING_IDENTITIES) -> dict:
    """How low a reconstruction RMSE can go on captured test maps: the generator's expected map for the map's own
    person, expression and age (a predictor that knows the person exactly but not the capture's noise,
    re-recorded texture and misregistration), and the same without the person's pores and moles (what a code of a
    few hundred numbers could at best carry: the structure, not the position of every pore). RMSE against the
    stored captures, over the first `max_identities` test identities, beside the zero predictor on those maps."""
    import dataclasses

    seed = int(corpus.meta["seed"])
    sse = {"expected": 0.0, "structure": 0.0, "zero": 0.0}
    texels = 0
    for ident in np.asarray(test_ids)[:max_identities]:
        person = gen.identity(seed, int(ident))
        smooth = dataclasses.replace(person, pores=np.zeros_like(person.pores), moles=np.zeros_like(person.moles))
        for row in corpus.indices(identity=int(ident)):
            y = corpus.map(int(row)).astype(np.float64)[mask]
            code, age = corpus.code[row].astype(np.float32), float(corpus.age[row])
            sse["expected"] += float(np.square(gen.render(person, code, age)[mask] - y).sum())
            sse["structure"] += float(np.square(gen.render(smooth, code, age)[mask] - y).sum())
            sse["zero"] += float(np.square(y).sum())
            texels += y.size
    out = {k: float(np.sqrt(v / max(texels, 1))) for k, v in sse.items()}
    out["identities"] = int(min(len(test_ids), max_identities))
    return out


def _generator(corpus, face_model):
    """The synthetic corpus' generator (ground truth at any state), or None for other corpora."""
    meta = corpus.meta or {}
    if "seed" not in meta or not str(meta.get("generator", "")).startswith("sdvae synthetic"):
        return None
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict

    return DetailGenerator(load_ict(face_model), corpus.size)


def evaluate(
    run,
    data,
    out_dir,
    sweep=(),
    without=None,
    latent_sizes=None,
    face_model=None,
    only: str = "all",
    max_identities: int | None = None,
    edit_head=None,
) -> dict:
    """Evaluate the run (and sweep / ablation runs) on the corpus' test identities; write the report.

    `only="edits"`: the editing scores, Table 2 normalised and the code swap of the main run, without the
    baselines' fits, the sweep and the noise tables. `max_identities`: the first N test identities only.
    `edit_head`: an edit head file to score as "residual + head" (default: the one beside the checkpoint)."""
    from ..corpus.store import Corpus
    from ..errors import ShapeError
    from . import checkpoint
    from . import evaluate_edits as edits

    if only not in ("all", "edits"):
        raise ShapeError(f"--only must be 'all' or 'edits', got {only!r}")
    corpus = Corpus(data)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    main = checkpoint.load(run)
    mask_path = Path(run) / "face_mask.npy" if Path(run).is_dir() else None
    mask = (
        np.load(mask_path)
        if mask_path and mask_path.exists()
        else np.abs(corpus.maps(corpus.indices("train")[:64])).sum(0) > 0
    )
    test_ids = np.unique(corpus.identity[corpus.indices("test")])
    if max_identities:
        test_ids = test_ids[: int(max_identities)]
    test_rows = corpus.indices("test", identity=test_ids)
    t0 = time.perf_counter()
    baselines = edits.training_baselines(corpus)
    gen = _generator(corpus, face_model)
    report: dict = {"test_identities": len(test_ids), "test_maps": len(test_rows), "budget": {}}
    if only == "all":
        report.update(
            {"rmse_test_mm": {"sdvae": {}, "pca": {}, "bilinear": {}}, "noise_rmse_mm": {}, "disentangle": {}}
        )
        report["age"] = {}
        runs = {main.config.latent: main}
        for r in sweep:
            loaded = checkpoint.load(r)
            runs[loaded.config.latent] = loaded
        latent_sizes = sorted(set(latent_sizes or runs))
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
        # Predictors that read no input: the same at every latent size and noise level.
        x = corpus.maps(test_rows)
        for name, pred in (("zero", np.zeros_like(x)), ("mean map", np.broadcast_to(baselines.mean_map_mm, x.shape))):
            value = rmse_mm(pred, x, mask)
            report["rmse_test_mm"][name] = dict.fromkeys(latent_sizes, value)
            report["noise_rmse_mm"][name] = dict.fromkeys(NOISE_SIGMAS_MM, value)
        del x
        report["budget"]["baselines_fit_s"] = base["seconds"]
        report["disentangle"]["with"] = disentanglement(main.model, corpus, test_ids, mask)
        if without is not None:
            ablation = checkpoint.load(without)
            report["disentangle"]["without"] = disentanglement(ablation.model, corpus, test_ids, mask)
            report["budget"]["sdvae_without_dis"] = _budget(ablation)
            report["age"]["without"] = age_scores(
                ablation.model, corpus, test_ids, mask, face_model, mean_map_mm=baselines.mean_map_mm
            )
        report["age"]["with"] = age_scores(
            main.model, corpus, test_ids, mask, face_model, mean_map_mm=baselines.mean_map_mm
        )
        if gen is not None:
            report["ceiling_rmse_mm"] = ceiling_scores(corpus, gen, test_ids, mask)
    else:
        report["disentangle"] = {"with": disentanglement(main.model, corpus, test_ids, mask)}
        report["budget"]["sdvae"] = _budget(main)
    # The edit alone (from the expected map), and a raw capture's situation (its noise kept by the edit).
    from . import edit_head as eh

    head = eh.EditHead.load(edit_head) if edit_head else eh.load_beside(checkpoint.resolve(run))
    if head is not None:
        report["edit_head"] = {"path": str(edit_head or eh.head_path(checkpoint.resolve(run))), **head.meta}
    codec = edits.NetCodec(main.model, head=head)
    for key, kind in (("edits", "expected"), ("edits_from_capture", "capture")):
        report[key] = (
            None if gen is None else edits.edit_scores(codec, corpus, mask, gen, baselines, test_ids, source_kind=kind)
        )
    report["budget"]["eval_s"] = round(time.perf_counter() - t0, 1)
    atomic_write_text(out_dir / "eval.json", json.dumps(report, indent=2))
    atomic_write_text(out_dir / "eval.md", markdown(report))
    if only == "all":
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
    from .evaluate_edits import markdown as edits_markdown

    lines: list[str] = []
    if "rmse_test_mm" in r:
        sizes = sorted({int(z) for m in r["rmse_test_mm"].values() for z in m})
        lines += ["| test RMSE (mm) | " + " | ".join(f"Z = {z}" for z in sizes) + " |", "|---|" + "---|" * len(sizes)]
        for model, vals in r["rmse_test_mm"].items():
            vals = {int(z): v for z, v in vals.items()}
            cells = [f"{vals[z]:.4f}" if z in vals else "–" for z in sizes]
            lines.append(f"| {model} | " + " | ".join(cells) + " |")
        c = r.get("ceiling_rmse_mm")
        if c:
            lines += [
                "",
                f"Ceiling on these captures ({c['identities']} test identities, zero predictor {c['zero']:.4f} mm): "
                f"the generator's expected map of the map's own person, expression and age scores "
                f"{c['expected']:.4f} mm (capture noise, re-recorded texture and misregistration are left), and "
                f"without the person's pores and moles {c['structure']:.4f} mm (all a compact code could carry).",
            ]
        sig = sorted({float(s) for m in r["noise_rmse_mm"].values() for s in m})
        lines += [
            "",
            "| RMSE under noise (mm) | " + " | ".join(f"σ = {s:g} mm" for s in sig) + " |",
            "|---|" + "---|" * len(sig),
        ]
        for model, vals in r["noise_rmse_mm"].items():
            vals = {float(s): v for s, v in vals.items()}
            lines.append(f"| {model} | " + " | ".join(f"{vals[s]:.4f}" if s in vals else "–" for s in sig) + " |")
    if r.get("disentangle"):
        lines += [
            "",
            "| disentanglement (std of decodings at neutral, mm) | mean | median | normalised |",
            "|---|---|---|---|",
        ]
        for k, v in r["disentangle"].items():
            norm = "undefined" if v.get("normalised") is None else f"{v['normalised']:.3f}"
            lines.append(f"| {k} L_dis | {v['mean_std_mm']:.4f} | {v['median_std_mm']:.4f} | {norm} |")
    for k, v in r.get("age", {}).items():
        if v:
            mean = "–" if v.get("mean_map_rmse_mm") is None else f"{v['mean_map_rmse_mm']:.4f}"
            lines += [
                "",
                f"Age ({k} L_dis): spread at a fixed age {v['spread_mm']:.4f} mm; re-ageing RMSE "
                f"{v['reaging_rmse_mm']:.4f} mm (unchanged map: {v['unchanged_rmse_mm']:.4f} mm, zero: "
                f"{v['zero_rmse_mm']:.4f} mm, mean map: {mean} mm).",
            ]
    section = edits_markdown(r.get("edits"), r.get("disentangle"))
    if section:
        lines += ["", section.rstrip("\n")]
    if r.get("edits_from_capture"):
        lines += ["", edits_markdown(r["edits_from_capture"]).rstrip("\n")]
    lines += ["", "Budget: " + "; ".join(f"{k}: {v}" for k, v in r["budget"].items())]
    return "\n".join(lines).lstrip("\n") + "\n"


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
