"""Corpus statistics in the form measured on real FaceScape maps (assets README), so the two compare directly.

Per map, after the paper's 8-texel Gaussian high-pass and inside the face mask: standard deviation, 1st and 99th
percentiles, and the share of texels beyond ±0.1 mm. Per corpus: their ranges over maps, and how much each
expression raises the standard deviation over the same identity's neutral map.
"""

from __future__ import annotations

import numpy as np

from .preprocess import highpass

# Real FaceScape maps at 256², after an 8-pixel Gaussian high-pass, inside the face mask (assets README).
FACESCAPE_REFERENCE = {
    "std_mm": (0.07, 0.11),
    "p1_mm": (-0.31, -0.22),
    "p99_mm": (0.22, 0.31),
    "beyond_0.1mm": (0.12, 0.25),
    "strong_expression_std_gain": (0.10, 0.30),  # brow raise, brow lower, anger over neutral
}
STRONG_EXPRESSIONS = ("brow_raiser", "brow_lower", "anger")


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
    }


def corpus_stats(
    maps, mask: np.ndarray, identities: np.ndarray, expressions: np.ndarray, expression_names: tuple[str, ...]
) -> dict:
    """Summary over maps (an iterable of (H, W) arrays aligned with `identities`, `expressions`)."""
    per = [map_stats(m, mask) for m in maps]
    keys = list(per[0])
    table = {k: np.array([p[k] for p in per]) for k in keys}
    summary = {
        k: {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95))}
        for k, v in table.items()
    }
    std = table["std_mm"]
    gains = {}
    neutral = expression_names.index("neutral") if "neutral" in expression_names else 0
    base = {int(i): std[k] for k, (i, e) in enumerate(zip(identities, expressions, strict=True)) if e == neutral}
    for e, name in enumerate(expression_names):
        if e == neutral:
            continue
        ratios = [
            std[k] / base[int(i)] - 1.0
            for k, (i, ee) in enumerate(zip(identities, expressions, strict=True))
            if ee == e and int(i) in base and base[int(i)] > 0
        ]
        if ratios:
            gains[name] = float(np.mean(ratios))
    strong = [gains[n] for n in STRONG_EXPRESSIONS if n in gains]
    return {
        "maps": len(per),
        "summary": summary,
        "std_gain_over_neutral": gains,
        "strong_expression_std_gain": float(np.mean(strong)) if strong else None,
        "reference_facescape": FACESCAPE_REFERENCE,
    }


def format_stats(stats: dict) -> str:
    """A side-by-side table: this corpus (median and 5–95 % range over maps) against real FaceScape maps."""
    ref = stats["reference_facescape"]
    lines = [f"{'statistic (8-px high-pass, face mask)':40s} {'this corpus: median [p5, p95]':32s} FaceScape", "-" * 92]
    for k, s in stats["summary"].items():
        lo, hi = ref[k]
        lines.append(f"{k:40s} {s['median']:8.3f} [{s['p5']:7.3f}, {s['p95']:7.3f}]          {lo:.2f} .. {hi:.2f}")
    g = stats["strong_expression_std_gain"]
    lo, hi = ref["strong_expression_std_gain"]
    if g is not None:
        lines.append(f"{'std gain, brow raise/lower, anger':40s} {g:8.3f}                        {lo:.2f} .. {hi:.2f}")
    lines.append(f"maps: {stats['maps']}")
    return "\n".join(lines)
