"""Corpus statistics in the form measured on ten real FaceScape identities (assets README), side by side.

Per map, after the paper's 8-texel Gaussian high-pass and inside the face mask: standard deviation, 1st and 99th
percentiles, the share of texels beyond ±0.1 mm, and the power spectrum's peak (cycles per map width). Per
identity (its 20 expressions): how much of each map changes with expression (the RMS of its residual from the
identity's mean map over the expressions, divided by the map's RMS), as captured and after alignment; that
fraction per expression (the ranking); where the residual's energy lies (regions placed from landmarks); and the
power centroids of the static part (the identity's mean) and of the residual.
"""

from __future__ import annotations

import numpy as np

from .preprocess import highpass

# Ten real FaceScape identities (ages 22-35, 20 expressions each) at 256², 8-texel high-pass, face mask.
FACESCAPE_REFERENCE = {
    "std_mm": {"median": 0.050, "range": (0.038, 0.086)},
    # Only the median and the roughest identity are published for these: the range runs from 0.75x the median
    # (the smoothest identities) to the roughest identity's extreme.
    "p1_mm": {"median": -0.16, "range": (-0.31, -0.12)},
    "p99_mm": {"median": 0.15, "range": (0.11, 0.30)},
    "beyond_0.1mm": {"median": 0.055, "range": (0.03, 0.25)},
    "spectrum_peak_cycles": {"median": 20.5, "range": (19.0, 22.0)},
    "residual_fraction_captured": {"median": 0.85, "range": (0.78, 0.92)},
    "residual_fraction_aligned": {"median": 0.62, "range": (0.52, 0.75)},
    # Published as single figures ("about"): accepted within these spans.
    "flow_mean_px": {"median": 2.2, "range": (1.8, 2.6)},
    "flow_p90_px": {"median": 4.3, "range": (3.5, 5.1)},
    "residual_centroid_cycles": {"median": 44.0, "range": (38.0, 50.0)},
    "static_centroid_cycles": {"median": 32.0, "range": (26.0, 38.0)},
}
REGION_SHARES_REFERENCE = {
    "forehead": (0.19, 0.29),
    "glabella_brows": (0.13, 0.13),
    "eye_corners": (0.20, 0.20),
    "nasolabial": (0.10, 0.10),
    "mouth_chin": (0.08, 0.11),
    "cheeks_rest": (0.17, 0.19),
}
STRONGEST = ("anger", "brow_lower", "brow_raiser", "jaw_left", "jaw_right", "mouth_left", "mouth_right")
WEAKEST = ("sadness",)
RESIDUAL_FLOOR = 0.55  # every real expression keeps about this fraction after alignment


def radial_power(x: np.ndarray) -> np.ndarray:
    """(size/2,) radially averaged power spectrum of an (H, W) image, bin k = k cycles per map width."""
    h, w = x.shape
    p = np.abs(np.fft.fft2(x)) ** 2
    fy = np.fft.fftfreq(h) * h
    fx = np.fft.fftfreq(w) * w
    r = np.rint(np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)).astype(int)
    n = min(h, w) // 2
    keep = r < n
    return np.bincount(r[keep], p[keep], n) / np.maximum(np.bincount(r[keep], minlength=n), 1)


def spectrum_peak(x: np.ndarray) -> float:
    """Cycles per map width where the (lightly smoothed) radial power spectrum peaks."""
    p = radial_power(x)
    sm = np.convolve(p, np.ones(3) / 3, mode="same")
    return float(np.argmax(sm[2:]) + 2)


def spectral_centroid(x: np.ndarray) -> float:
    """Power-weighted mean frequency, cycles per map width (bins 1 .. size/2)."""
    p = radial_power(x)[1:]
    f = np.arange(1, len(p) + 1)
    return float((f * p).sum() / max(p.sum(), 1e-30))


def map_stats(map_mm: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Statistics of one map (H, W) mm inside `mask` (> 0.5), after the 8-texel high-pass."""
    hp = highpass(map_mm, mask)
    x = hp[mask > 0.5]
    p1, p99 = np.percentile(x, [1, 99])
    return {
        "std_mm": float(x.std()),
        "p1_mm": float(p1),
        "p99_mm": float(p99),
        "beyond_0.1mm": float((np.abs(x) > 0.1).mean()),
        "spectrum_peak_cycles": spectrum_peak(hp * (mask > 0.5)),
    }


def region_labels(landmarks_uv: np.ndarray, size: int, mask: np.ndarray) -> dict[str, np.ndarray]:
    """(H, W) bool per region of the assets README's residual shares, from the 68 landmarks (nearest anchor)."""
    L = np.asarray(landmarks_uv, np.float64)
    brow_top = L[17:27, 1].max()
    anchors = {
        "forehead": [np.array([u, brow_top + dv]) for u in np.linspace(L[17, 0], L[26, 0], 7) for dv in (0.06, 0.12)],
        "glabella_brows": list(L[17:27]) + [0.5 * (L[21] + L[22]) + [0, 0.01], L[27]],
        "eye_corners": [L[36] + [-0.02, 0], L[45] + [0.02, 0], L[36], L[45], L[39], L[42], L[40], L[41], L[46], L[47]],
        "nasolabial": [L[31] * (1 - t) + L[48] * t + [-0.015, 0] for t in (0.2, 0.5, 0.8)]
        + [L[35] * (1 - t) + L[54] * t + [0.015, 0] for t in (0.2, 0.5, 0.8)],
        "mouth_chin": list(L[48:68]) + [L[8], L[7], L[9], 0.5 * (L[57] + L[8])],
        "cheeks_rest": list(L[1:4]) + list(L[13:16]) + list(L[27:36]) + [L[4], L[12], L[0], L[16]],
    }
    names = list(anchors)
    pts = np.concatenate([np.asarray(anchors[n]) for n in names])
    owner = np.concatenate([np.full(len(anchors[n]), k) for k, n in enumerate(names)])
    c = (np.arange(size) + 0.5) / size
    uu, vv = np.meshgrid(c, c)
    d2 = (uu[..., None] - pts[:, 0]) ** 2 + (vv[..., None] - pts[:, 1]) ** 2
    lab = owner[np.argmin(d2, axis=-1)]
    inside = mask > 0.5
    return {n: (lab == k) & inside for k, n in enumerate(names)}


def identity_residuals(maps: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """maps (X, H, W) of one identity's expressions, high-passed. Returns (fraction (X,), static (H, W),
    residuals (X, H, W)) with fraction = RMS(map − identity mean) / RMS(map) inside the mask."""
    m = mask > 0.5
    mean = maps.mean(0)
    res = maps - mean
    rms = lambda a: np.sqrt((a[..., m] ** 2).mean(-1))  # noqa: E731
    return rms(res) / np.maximum(rms(maps), 1e-12), mean, res


def expression_stats(
    identity_maps: list[np.ndarray],
    mask: np.ndarray,
    regions: dict[str, np.ndarray],
    expression_names: tuple[str, ...],
    captured: list[np.ndarray] | None = None,
) -> dict:
    """The per-identity figures over identities (each (20, H, W) high-passed maps, aligned as stored); `captured`
    (the same identities as recorded, before alignment) adds the unaligned fraction."""
    fr, static_c, res_c = [], [], []
    region_energy = {n: 0.0 for n in regions}
    for maps in identity_maps:
        f, static, res = identity_residuals(maps, mask)
        fr.append(f)
        static_c.append(spectral_centroid(static * (mask > 0.5)))
        res_c.extend(spectral_centroid(r * (mask > 0.5)) for r in res[:: max(1, len(res) // 5)])
        for n, r in regions.items():
            region_energy[n] += float((res[:, r] ** 2).sum())
    fr = np.asarray(fr)  # (N, X)
    total = sum(region_energy.values())
    per_expr = {name: float(fr[:, e].mean()) for e, name in enumerate(expression_names)}
    out = {
        "residual_fraction_aligned": _summary(fr.ravel()),
        "residual_fraction_by_expression": per_expr,
        "ranking": sorted(per_expr, key=per_expr.get, reverse=True),
        "region_shares": {n: e / max(total, 1e-30) for n, e in region_energy.items()},
        "static_centroid_cycles": _summary(np.asarray(static_c)),
        "residual_centroid_cycles": _summary(np.asarray(res_c)),
    }
    if captured:
        out["residual_fraction_captured"] = _summary(np.concatenate([identity_residuals(c, mask)[0] for c in captured]))
    return out


def _summary(v: np.ndarray) -> dict[str, float]:
    v = np.asarray(v, np.float64)
    return {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95))}


def corpus_stats(
    maps,
    mask: np.ndarray,
    identities: np.ndarray,
    expressions: np.ndarray,
    expression_names: tuple[str, ...],
    ages: np.ndarray | None = None,
) -> dict:
    """Per-map summary over maps (an iterable of (H, W) arrays aligned with `identities`, `expressions`), for
    all ages and, where `ages` is given, for FaceScape's 22–35."""
    per = [map_stats(m, mask) for m in maps]
    table = {k: np.array([p[k] for p in per]) for k in per[0]}
    out = {"maps": len(per), "summary": {k: _summary(v) for k, v in table.items()}}
    if ages is not None:
        young = (np.asarray(ages) >= 22) & (np.asarray(ages) <= 35)
        if young.any():
            out["summary_22_35"] = {k: _summary(v[young]) for k, v in table.items()}
            out["maps_22_35"] = int(young.sum())
    std = table["std_mm"]
    neutral = expression_names.index("neutral") if "neutral" in expression_names else 0
    base = {int(i): std[k] for k, (i, e) in enumerate(zip(identities, expressions, strict=True)) if e == neutral}
    gains = {}
    for e, name in enumerate(expression_names):
        if e == neutral:
            continue
        r = [
            std[k] / base[int(i)] - 1.0
            for k, (i, ee) in enumerate(zip(identities, expressions, strict=True))
            if ee == e and base.get(int(i), 0) > 0
        ]
        if r:
            gains[name] = float(np.mean(r))
    out["std_gain_over_neutral"] = gains
    out["reference_facescape"] = FACESCAPE_REFERENCE
    return out


def _row(name: str, s: dict | None, ref: dict | None) -> str:
    if s is None:
        return f"{name:34s} {'—':>30s}"
    mine = f"{s['median']:8.3f} [{s['p5']:7.3f}, {s['p95']:7.3f}]"
    if ref is None:
        return f"{name:34s} {mine:30s}"
    lo, hi = ref["range"]
    ok = "in" if lo <= s["median"] <= hi else "OUT"
    return f"{name:34s} {mine:30s} {ref['median']:7.3f} [{lo:.3f}, {hi:.3f}]  {ok}"


def format_stats(stats: dict) -> str:
    """Side-by-side: this corpus (median [p5, p95]) against the ten real FaceScape identities (median [range])."""
    ref = FACESCAPE_REFERENCE
    lines = [f"{'statistic (8-px high-pass, face mask)':34s} {'this corpus: median [p5, p95]':30s} FaceScape"]
    lines.append("-" * 100)
    for label, key in (("all ages", "summary"), ("ages 22-35 (FaceScape's)", "summary_22_35")):
        if key in stats:
            lines.append(f"per map, {label}:")
            for k, s in stats[key].items():
                lines.append(_row("  " + k, s, ref.get(k)))
    ex = stats.get("expression")
    if ex:
        lines.append(f"per identity ({ex['identities']} identities x 20 expressions):")
        for k in ("residual_fraction_captured", "residual_fraction_aligned"):
            lines.append(_row("  " + k, ex.get(k), ref[k]))
        for k in ("flow_mean_px", "flow_p90_px"):
            if k in ex:
                lines.append(_row("  misregistration " + k, ex[k], ref[k]))
        lines.append(_row("  static_centroid_cycles", ex["static_centroid_cycles"], ref["static_centroid_cycles"]))
        lines.append(
            _row("  residual_centroid_cycles", ex["residual_centroid_cycles"], ref["residual_centroid_cycles"])
        )
        lines.append("  residual fraction by expression (aligned), strongest first:")
        by = ex["residual_fraction_by_expression"]
        lines.append("    " + ", ".join(f"{n} {by[n]:.2f}" for n in ex["ranking"] if n != "neutral"))
        lines.append(f"    FaceScape: strongest {', '.join(STRONGEST)}; weakest {', '.join(WEAKEST)}; floor ~0.55")
        lines.append("  where the residual energy lies (share)       corpus   FaceScape")
        for n, v in ex["region_shares"].items():
            lo, hi = REGION_SHARES_REFERENCE[n]
            span = f"{lo:.2f}" if lo == hi else f"{lo:.2f}-{hi:.2f}"
            lines.append(f"    {n:40s} {v:6.3f}   {span}")
    if stats.get("std_gain_over_neutral"):
        g = stats["std_gain_over_neutral"]
        strong = [g[n] for n in ("brow_raiser", "brow_lower", "anger") if n in g]
        lines.append(f"std gain over neutral, brow raise/lower + anger: {np.mean(strong):+.3f}")
    lines.append(f"maps: {stats['maps']}")
    return "\n".join(lines)


def measure_corpus(path, face_model=None, max_maps: int = 0, sample_identities: int = 10) -> dict:
    """Everything `synth --stats` prints: per-map figures over the stored corpus (at most `max_maps`, whole
    identities), per-identity expression figures over its stored (aligned) maps, and, from `sample_identities` of
    its identities generated again with its own settings, the fraction as captured and the misregistration."""
    from ..facemodel.ict import load_ict
    from .anatomy import uv_anatomy
    from .store import Corpus

    corpus = Corpus(path)
    model = load_ict(face_model)
    anatomy = uv_anatomy(model, corpus.size)
    mask = anatomy.core_mask
    idx = np.arange(len(corpus))
    ids = np.unique(corpus.identity)
    if max_maps and len(idx) > max_maps:  # whole identities, evenly spread
        ids = ids[:: max(1, int(np.ceil(len(idx) / max_maps)))]
        idx = idx[np.isin(corpus.identity, ids)]
    names = tuple(corpus.expression_names)
    stats = corpus_stats(
        (corpus.map(int(i)) for i in idx), mask, corpus.identity[idx], corpus.expression[idx], names, corpus.age[idx]
    )
    regions = region_labels(anatomy.landmarks_uv, corpus.size, mask)
    stored = []
    for i in ids:
        rows = corpus.indices(identity=int(i))
        rows = rows[np.argsort(corpus.expression[rows])]
        if len(rows) == len(names):
            stored.append(np.stack([highpass(corpus.map(int(r)), mask) for r in rows]))
    captured, flows = [], []
    meta = corpus.meta
    if sample_identities and "misalign_px" in meta and str(meta.get("generator", "")).startswith("sdvae synthetic"):
        from . import synth

        synth._init_worker(face_model, corpus.size)
        gen = synth._WORKER["gen"]
        for i in ids[:sample_identities]:
            item = synth.make_identity(int(i), int(meta["seed"]), float(meta["misalign_px"]), False, True)
            captured.append(np.stack([highpass(m, mask) for m in item["captured"]]))
            ident = gen.identity(int(meta["seed"]), int(i))
            for e in range(1, len(names), 4):
                f = gen.misalign(ident, e, float(meta["misalign_px"]))[1]
                flows.append(np.linalg.norm(f, axis=-1)[mask > 0.5])
    ex = expression_stats(stored, mask, regions, names, captured or None)
    ex["identities"] = len(stored)
    if flows:
        allf = np.concatenate(flows)
        ex["flow_mean_px"] = _summary(np.array([f.mean() for f in flows]))
        ex["flow_p90_px"] = _summary(np.array([np.percentile(f, 90) for f in flows]))
        ex["flow_all_mean_px"] = float(allf.mean())
    stats["expression"] = ex
    return stats
