"""What linear models can reach on the synthetic corpus: the measurements behind issue 17's next steps.

    python scripts/model_bounds.py generate --identities 1000 --out /tmp/bounds/stream.npy   # ~16 min, 2.6 GB
    python scripts/model_bounds.py pca --stream /tmp/bounds/stream.npy --data data/corpus     # ~10 min
    python scripts/model_bounds.py local-edit --stream /tmp/bounds/stream.npy --data data/corpus [--source capture]
    python scripts/model_bounds.py energy                          # ~1 min: what the corpus' maps are made of
    python scripts/model_bounds.py local-refine --data data/corpus  # ~2 min, 6 GB: a local stage after PCA
    python scripts/model_bounds.py spectrum --data data/corpus      # ~3 min, 4 GB: PCA-K up to K = 1024
    python scripts/model_bounds.py warp --data data/corpus          # ~8 min: PCA-K + a per-map smooth UV warp

`generate` draws fresh identities from the training stream (`train --stream`'s generator and seed, 1000 + the
corpus seed: never a corpus identity), all 20 expressions each, as the corpus stores them (captured, misregistered,
aligned; float16). `pca` scores PCA-128 on the corpus' test maps fitted on (a) the stored training maps, (b) as many
stream maps spread over all stream identities, (c) up to 16,000 stream maps, PCA-256 on those, and (d) one PCA-128
per expression (each on that expression's stream maps): (d) against (c) is what conditioning a linear basis on the
expression can buy. `local-edit` fits, texel by texel, the best linear predictor of each expression's change from
the neutral map's 3×3 neighbourhood (and its products with the normalised age) over the stream identities, and
scores it on test identities against the generator's expected map at that expression, beside leaving the map
unchanged and the training mean delta: with `--source capture` (default) the source is the corpus' neutral capture
(a raw scan's situation: the fit also learns to remove capture noise), with `--source expected` the generator's
expected neutral map (the fit, trained on captures, then removes texture that is real). `energy` renders the
generator's parts separately (dynamic wrinkle families, static lines, pores and texture, moles, anatomy, capture
noise; each high-passed and masked as a corpus map) for 10 fresh identities at 4 expressions and prints each part's
RMS and share of the maps' energy: what a model can learn and what no model can predict. `local-refine` asks
whether a local stage after PCA could carry a decoder past it: PCA-128 is fitted on half of the training
identities, and on the other half the best function of its reconstruction's 5 × 5 neighbourhood (linear, plus the
centre's signed square and magnitude; weights per 32 × 32-texel block) predicting the map; scored on the test
maps. `spectrum` scores PCA-K on the test maps for K = 16 ... 1024 from one fit on the stored training maps: no
decoder that writes into the top K components (a nonlinear one included) can beat PCA-K. `warp` is an oracle for a
decoder that moves each person's anatomy into place: per test map, its PCA-K coordinates and a smooth warp of the
reconstruction fitted to that very map, against PCA with as many numbers. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RIDGE = 1e-3  # per texel, times the number of identities


def stream_ages(seed: int, n: int) -> np.ndarray:
    """The ages the generator draws for stream identities 0..n-1."""
    from sdvae_addon.corpus.generator import identity_age

    return np.array([identity_age(seed, i) for i in range(n)], np.float32)


def cmd_generate(args) -> dict:
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.model.stream import GeneratorSettings, IdentityStream, stream_seed

    corpus = Corpus(args.data)
    seed = stream_seed(corpus, None)
    settings = GeneratorSettings.of_corpus(corpus, seed)
    out = np.lib.format.open_memmap(args.out, "w+", np.float16, (args.identities, 20, corpus.size, corpus.size))
    t = time.perf_counter()
    with IdentityStream(settings, workers=args.workers) as s:
        s.request(range(args.identities))
        for i in range(args.identities):
            out[i] = s.get(i)["maps"]
            s.keep_only([])
            if i % 50 == 0:
                print(f"{i}/{args.identities} identities, {time.perf_counter() - t:.0f} s", file=sys.stderr)
    out.flush()
    return {"identities": args.identities, "stream_seed": seed, "seconds": round(time.perf_counter() - t, 1)}


def _corpus(data):
    from sdvae_addon.corpus.store import Corpus

    c = Corpus(data)
    mask = np.abs(c.maps(c.indices("train")[:64])).sum(0) > 0
    return c, mask


def cmd_pca(args) -> dict:
    from sdvae_addon.model.baselines import PCABaseline, rmse_mm

    c, mask = _corpus(args.data)
    te = c.indices("test")
    x_test = c.maps(te).astype(np.float32)
    e_test = c.expression[te]
    s = np.load(args.stream, mmap_mode="r")
    n = s.shape[0]
    out: dict = {"test_maps": len(te), "stream_identities": n}

    def score(pca):
        return rmse_mm(pca.reconstruct(x_test), x_test, mask)

    tr = c.indices("train")
    out["pca128_stored"] = score(PCABaseline.fit(c.maps(tr), 128, mask))
    pick = np.random.default_rng(0).choice(n * 20, len(tr), replace=False)
    spread = np.stack([s[i // 20, i % 20] for i in pick])
    out[f"pca128_stream_{len(tr)}_maps"] = score(PCABaseline.fit(spread, 128, mask))
    del spread
    many = s.reshape(n * 20, *s.shape[2:])[: min(n * 20, 16000)]
    out[f"pca128_stream_{len(many)}_maps"] = score(PCABaseline.fit(many, 128, mask))
    out[f"pca256_stream_{len(many)}_maps"] = score(PCABaseline.fit(many, 256, mask))
    pred = np.zeros_like(x_test)
    for e in range(20):
        sel = e_test == e
        pred[sel] = PCABaseline.fit(np.ascontiguousarray(s[:, e]), 128, mask).reconstruct(x_test[sel])
    out["pca128_per_expression"] = rmse_mm(pred, x_test, mask)
    return out


def cmd_local_edit(args) -> dict:
    from sdvae_addon.corpus import synth
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.model.edit_head import features
    from sdvae_addon.model.stream import stream_seed

    c, mask = _corpus(args.data)
    s = np.load(args.stream, mmap_mode="r")
    n, size = s.shape[0], s.shape[2]
    synth._init_worker(None, size)
    gen, table = synth._WORKER["gen"], synth._WORKER["table"]
    ages_years = stream_ages(stream_seed(Corpus(args.data), None), n)
    test_ids = np.unique(c.identity[c.indices("test")])[: args.test_identities]
    people = [gen.identity(int(c.meta["seed"]), int(i)) for i in test_ids]
    if args.source == "capture":
        x_src = np.stack([c.maps(c.indices("test", identity=[int(i)], expression=0))[0] for i in test_ids])
    else:
        x_src = np.stack([gen.render(p, table[0]) for p in people])
    f_test = features(x_src.astype(np.float32), np.array([p.age for p in people], np.float32))
    x_n = np.asarray(s[:, 0], np.float32)
    f_train = features(x_n, ages_years)
    nf, hw, rows = f_train.shape[-1], size * size, 16
    g_inv = np.zeros((hw, nf, nf), np.float32)
    for r0 in range(0, size, rows):
        t = f_train[:, r0 : r0 + rows].reshape(n, -1, nf).transpose(1, 0, 2)
        g = np.matmul(t.transpose(0, 2, 1), t) + RIDGE * n * np.eye(nf, dtype=np.float32)
        g_inv[r0 * size : (r0 + rows) * size] = np.linalg.inv(g)
    sums = {"unchanged": 0.0, "mean delta": 0.0, "local": 0.0, "dot": 0.0}
    per: dict = {}
    m = mask
    for e in range(1, 20):
        y = np.asarray(s[:, e], np.float32) - x_n
        k = np.zeros((hw, nf), np.float32)
        for r0 in range(0, size, rows):
            t = f_train[:, r0 : r0 + rows].reshape(n, -1, nf).transpose(1, 0, 2)
            b = np.matmul(t.transpose(0, 2, 1), y[:, r0 : r0 + rows].reshape(n, -1).T[:, :, None])[..., 0]
            k[r0 * size : (r0 + rows) * size] = np.einsum("pfg,pg->pf", g_inv[r0 * size : (r0 + rows) * size], b)
        pred = np.einsum("nhwf,hwf->nhw", f_test, k.reshape(size, size, nf)) * m
        change = np.stack([gen.render(p, table[e]) for p in people]) - x_src
        mean_delta = y.mean(0) * m
        sse = {
            "unchanged": float((change[:, m] ** 2).sum()),
            "mean delta": float(((change - mean_delta)[:, m] ** 2).sum()),
            "local": float(((change - pred)[:, m] ** 2).sum()),
        }
        dot = float((change[:, m] * pred[:, m]).sum())
        for key, v in sse.items():
            sums[key] += v
        sums["dot"] += dot
        texels = m.sum() * len(people)
        per[c.expression_names[e]] = {key: float(np.sqrt(v / texels)) for key, v in sse.items()}
        per[c.expression_names[e]]["local_change_captured"] = dot / sse["unchanged"]
        print(e, per[c.expression_names[e]], file=sys.stderr)
    texels = m.sum() * len(people) * 19
    return {
        "source": args.source,
        "stream_identities": n,
        "test_identities": len(people),
        "rmse_mm": {key: float(np.sqrt(sums[key] / texels)) for key in ("unchanged", "mean delta", "local")},
        "local_change_captured": sums["dot"] / sums["unchanged"],
        "local_r2": 1.0 - sums["local"] / sums["unchanged"],
        "per_expression": per,
    }


def cmd_energy(args) -> dict:
    from sdvae_addon.corpus.expressions import expression_table
    from sdvae_addon.corpus.generator import OUTPUT_SCALE, DetailGenerator
    from sdvae_addon.corpus.preprocess import highpass
    from sdvae_addon.facemodel.ict import load_ict

    fm = load_ict()
    gen = DetailGenerator(fm)
    table = expression_table(fm.expression_names)
    m = gen.anatomy.face_mask
    face = m > 0.5
    energy: dict[str, list[float]] = {}
    for i in range(args.identities):
        person = gen.identity(args.seed, i)
        for e in (0, 1, 3, 18):  # neutral, smile, anger, brow raise
            code, age = table[e], person.age
            parts = {
                "dynamic_families": gen.dynamic_map(person, code, age),
                "static_lines": gen.static_lines(person, age),
                "pores_and_texture": gen.texture(person, age),
                "moles": person.moles,
                "anatomy": gen.anatomy_map(person, gen.flow.flow(code)),
                "capture_noise": gen.capture_noise(person, e, age),
            }
            for k, v in parts.items():
                hp = highpass(v * OUTPUT_SCALE, m) * m
                energy.setdefault(k, []).append(float(np.mean(hp[face] ** 2)))
            energy.setdefault("map", []).append(float(np.mean(gen.render(person, code, capture=e)[face] ** 2)))
    total = float(np.mean(energy["map"]))
    return {
        k: {"rms_mm": float(np.sqrt(np.mean(v))), "share_of_map_energy": float(np.mean(v)) / total}
        for k, v in energy.items()
    }


def cmd_local_refine(args) -> dict:
    from numpy.lib.stride_tricks import sliding_window_view

    from sdvae_addon.model.baselines import PCABaseline

    corpus, face = _corpus(args.data)
    ids = np.unique(corpus.identity[corpus.indices("train")])
    fit_rows = corpus.indices("train", identity=ids[: len(ids) // 2])
    refine_rows = corpus.indices("train", identity=ids[len(ids) // 2 :])[::2]
    test_rows = corpus.indices("test")
    t = time.perf_counter()
    pca = PCABaseline.fit(corpus.maps(fit_rows), 128, mask=face, solver="randomized", seed=0)
    r, blocks = 2, 8
    k = 2 * r + 1
    nf, nb = k * k + 3, corpus.size // blocks

    def features(rec):
        win = sliding_window_view(np.pad(rec, ((0, 0), (r, r), (r, r))), (k, k), axis=(1, 2))
        c = rec[..., None]
        return np.concatenate([win.reshape(*rec.shape, k * k), c**2 * np.sign(c), np.abs(c), np.ones_like(c)], -1)

    def chunks(rows, size=200):
        for s in range(0, len(rows), size):
            x = corpus.maps(rows[s : s + size])
            yield x, pca.reconstruct(x)

    def block(a, i, j):
        return a[:, i * nb : (i + 1) * nb, j * nb : (j + 1) * nb]

    gram = np.zeros((blocks, blocks, nf, nf))
    rhs = np.zeros((blocks, blocks, nf))
    for x, rec in chunks(refine_rows):
        f = features(rec) * face[None, ..., None]
        y = x * face
        for i in range(blocks):
            for j in range(blocks):
                fb = block(f, i, j).reshape(-1, nf).astype(np.float64)
                gram[i, j] += fb.T @ fb
                rhs[i, j] += fb.T @ block(y, i, j).ravel()
    g_all, r_all = gram.sum((0, 1)), rhs.sum((0, 1))
    w_all = np.linalg.solve(g_all + 1e-3 * np.eye(nf), r_all)
    lam = 1e-2 * np.trace(g_all) / nf / blocks**2  # each block's weights pulled towards the pooled ones
    w = np.array(
        [[np.linalg.solve(gram[i, j] + lam * np.eye(nf), rhs[i, j] + lam * w_all) for j in range(blocks)]
         for i in range(blocks)]
    )  # fmt: skip
    err = {"pca": 0.0, "pooled": 0.0, "per_block": 0.0}
    count = 0
    for x, rec in chunks(test_rows):
        f = features(rec)
        pred = np.empty_like(rec)
        for i in range(blocks):
            for j in range(blocks):
                block(pred, i, j)[...] = block(f, i, j) @ w[i, j]
        for key, p in (("pca", rec), ("pooled", f @ w_all), ("per_block", pred)):
            err[key] += float((((p - x) ** 2) * face).sum())
        count += int(face.sum()) * len(x)
    out = {f"{key}_test_rmse_mm": float(np.sqrt(v / count)) for key, v in err.items()}
    out.update(pca_fitted_on_maps=len(fit_rows), refine_fitted_on_maps=len(refine_rows), test_maps=len(test_rows))
    out["seconds"] = time.perf_counter() - t
    return out


def cmd_spectrum(args) -> dict:
    """Test RMSE of PCA-K for K up to `--max-latent`, all from one fit on the stored training maps (as `eval`'s
    PCA): the best any decoder that writes into the top-K principal components can do, whatever its code."""
    from sdvae_addon.model.baselines import PCABaseline

    c, mask = _corpus(args.data)
    t = time.perf_counter()
    pca = PCABaseline.fit(c.maps(c.indices("train")), args.max_latent, mask)
    fit_s = time.perf_counter() - t
    te = c.indices("test")
    energy = np.zeros(args.max_latent)
    total, count = 0.0, 0
    for s in range(0, len(te), 200):
        x = c.maps(te[s : s + 200]).astype(np.float32)[:, mask] - pca.mean_mm
        energy += ((x @ pca.components.T).astype(np.float64) ** 2).sum(0)
        total += float((x.astype(np.float64) ** 2).sum())
        count += x.size
    cum = np.cumsum(energy)
    ks = [k for k in (16, 64, 128, 256, 512, 768, 1024, 1536, 2048) if k <= args.max_latent]
    rmse = {k: float(np.sqrt((total - cum[k - 1]) / count)) for k in ks}
    return {
        "test_rmse_mm": rmse,
        "over_pca128": {k: v / rmse[128] for k, v in rmse.items()} if 128 in rmse else {},
        "mean_map_rmse_mm": float(np.sqrt(total / count)),
        "training_maps": int(len(c.indices("train"))),
        "test_maps": int(len(te)),
        "fit_seconds": round(fit_s, 1),
    }


def cmd_warp(args) -> dict:
    """An oracle for a decoder that places each person's anatomy: per test map, its PCA-K coordinates and a smooth
    UV warp (a g x g grid of offsets, bicubically upsampled) of the PCA reconstruction, fitted jointly to that map
    (Adam, `--steps`). What K numbers plus 2 g² warp numbers reach, against PCA with as many numbers."""
    import torch
    import torch.nn.functional as F

    from sdvae_addon.model.baselines import PCABaseline

    torch.manual_seed(0)
    c, mask = _corpus(args.data)
    pca = PCABaseline.fit(c.maps(c.indices("train")), max(256, max(args.latents)), mask, solver="randomized")
    rows = np.sort(np.random.default_rng(0).choice(c.indices("test"), args.maps, replace=False))
    x = torch.from_numpy(c.maps(rows).astype(np.float32))[:, None]
    m = torch.from_numpy(mask)[None, None].float()
    pix = torch.from_numpy(np.flatnonzero(mask))
    size = x.shape[-1]
    mean, comps = torch.from_numpy(pca.mean_mm), torch.from_numpy(pca.components)
    xv = x.flatten(1)[:, pix]
    lin = torch.linspace(-1, 1, size)
    gy, gx = torch.meshgrid(lin, lin, indexing="ij")
    base = torch.stack([gx, gy], -1)[None]  # grid_sample's (x, y) in [-1, 1]

    def image(vec):
        out = torch.zeros(len(vec), size * size)
        out[:, pix] = vec
        return out.view(-1, 1, size, size)

    def rmse(pred):
        return float(torch.sqrt((((pred - x) * m) ** 2).sum() / (m.sum() * len(x))))

    out: dict = {"pca": {}, "warped": {}, "maps": int(len(rows)), "steps": args.steps}
    for k in sorted({*args.latents, *(k + 2 * g * g for k in args.latents for g in args.grids)}):
        if k <= len(comps):
            out["pca"][k] = rmse(image(mean + (xv - mean) @ comps[:k].T @ comps[:k]))
    for k in args.latents:
        ck = comps[:k]
        for g in args.grids:
            z = ((xv - mean) @ ck.T).clone().requires_grad_(True)
            f = torch.zeros(len(x), 2, g, g, requires_grad=True)
            opt = torch.optim.Adam([z, f], lr=0.01)
            for _ in range(args.steps):
                flow = F.interpolate(f, size=(size, size), mode="bicubic", align_corners=True)
                warped = F.grid_sample(image(mean + z @ ck), base + flow.permute(0, 2, 3, 1) * (2.0 / size),
                                       mode="bilinear", padding_mode="border", align_corners=True)  # fmt: skip
                loss = (((warped - x) * m) ** 2).sum()
                opt.zero_grad()
                loss.backward()
                opt.step()
            out["warped"][f"{k}+{g}x{g}"] = {"numbers": k + 2 * g * g, "rmse_mm": rmse(warped.detach()),
                                             "warp_rms_texels": float(f.detach().pow(2).mean().sqrt())}  # fmt: skip
            print(f"PCA-{k} + {g}x{g} warp: {out['warped'][f'{k}+{g}x{g}']}", file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    g = sub.add_parser("generate", help="draw stream identities into one .npy (float16, (N, 20, H, W))")
    g.add_argument("--identities", type=int, default=1000)
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--out", required=True)
    e = sub.add_parser("energy", help="each generator part's share of the maps' energy")
    e.add_argument("--identities", type=int, default=10)
    e.add_argument("--seed", type=int, default=77, help="generator seed (77: not a corpus or stream seed)")
    e.set_defaults(func=cmd_energy)
    lr = sub.add_parser("local-refine", help="a local 5x5 stage after PCA-128: how far it gets")
    lr.add_argument("--data", default="data/corpus")
    lr.set_defaults(func=cmd_local_refine)
    sp = sub.add_parser("spectrum", help="PCA-K test RMSE up to K = 1024: what a decoder into a linear span reaches")
    sp.add_argument("--data", default="data/corpus")
    sp.add_argument("--max-latent", type=int, default=1024)
    sp.set_defaults(func=cmd_spectrum)
    w = sub.add_parser("warp", help="oracle: PCA-K plus a per-map smooth UV warp, against PCA")
    w.add_argument("--data", default="data/corpus")
    w.add_argument("--maps", type=int, default=80, help="test maps (each fitted on its own)")
    w.add_argument("--latents", type=int, nargs="+", default=[64, 128])
    w.add_argument("--grids", type=int, nargs="+", default=[4, 8])
    w.add_argument("--steps", type=int, default=300)
    w.set_defaults(func=cmd_warp)
    for name, fn in (("generate", cmd_generate), ("pca", cmd_pca), ("local-edit", cmd_local_edit)):
        p = g if name == "generate" else sub.add_parser(name)
        p.add_argument("--data", default="data/corpus", help="the stored corpus (test identities, split, seed)")
        if name != "generate":
            p.add_argument("--stream", required=True, help="the file `generate` wrote")
        if name == "local-edit":
            p.add_argument("--source", choices=["capture", "expected"], default="capture")
            p.add_argument("--test-identities", type=int, default=20)
        p.set_defaults(func=fn)
    args = ap.parse_args(argv)
    print(json.dumps(args.func(args), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
