"""`eval`'s editing scores, against the synthetic generator's ground truth, and the scores that keep a weak model
from looking good (normalised disentanglement, the cost of another identity's code).

Editing (`edit_scores`): for each test identity, its neutral map x as captured (the corpus map where it equals the
generator's render of that capture within `SOURCE_TOLERANCE_MM` RMS, else that render; the report says which) is
encoded (z) and moved to each of the 20 expressions at its own age, and at its age ± `AGE_STEP_YEARS` (clipped to
`EDIT_AGES`) at neutral; each prediction is compared with the generator's expected map of that identity at that
state (no capture noise: what an edit should produce). Predictors:
- unchanged: x; zero: 0; mean map: the mean of every training map;
- mean delta: x + the training identities' mean of map[expression] − map[neutral], or x + Δage · the per-texel
  least-squares slope of the training identities' neutral maps on age;
- direct: G(z, target); residual: x + G(z, target) − G(z, source) (`runtime.residual_edit`).
Per predictor p (y the truth, Δp = p − x, Δt = y − x, sums over the face mask and all edits of a kind):
RMSE; how many edits it beats unchanged on (per-edit RMSE); its maps' RMS and wrinkle-band power relative to the
truth's (band: wavelengths `BAND_TEXELS`, radial frequency of the masked map's FFT); the share of the true change it
captures, Σ⟨Δp, Δt⟩ / Σ‖Δt‖² (1: all of it, 0: none, > 1 overshoots); and R² = 1 − Σ‖p − y‖² / Σ‖Δt‖²
(0: no better than leaving the map unchanged).

Code swap (`edit_scores`, "code_swap"): each test identity decoded at its 20 expressions and age with the previous
test identity's code instead of its own; against the truth, and the RMSE a perfect model's swap would cost.

Disentanglement (`disentanglement_scores`, the paper's Table 2): one identity's 20 expression maps encoded and
decoded at neutral, per-texel std, mean over the mask, averaged over identities; normalised by the same spread of
the neutral decodings across identities (a decoder that ignores its identity code spreads 0 across identities:
its ratio is undefined, never a perfect 0), beside the same ratio of the maps themselves (what an identity code
that keeps all of the expression would score; a perfect model scores 0).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Protocol

import numpy as np

from ..errors import InputFileError, ShapeError
from ..runtime import residual_edit

log = logging.getLogger(__name__)

AGE_STEP_YEARS = 20.0
EDIT_AGES = (16.0, 80.0)  # target ages are clipped to this (the generator extrapolates sensibly up to 80)
BAND_TEXELS = (2.0, 8.0)  # the wrinkle band: wavelengths in texels
SOURCE_TOLERANCE_MM = 1e-3  # the corpus map is the source when it is this close (RMS) to the generator's render
METHODS = ("unchanged", "zero", "mean map", "mean delta", "direct", "residual")
HEAD_METHOD = "residual + head"  # scored when the codec has an edit head (`edit_head.py`)
DENOISE_METHOD = "residual + head, denoised"  # the same with the head's denoising (for scans and fits)
# What a sampled face shows (`DetailRuntime.generate`): the identity decoded at the reference state, moved to the
# target by the residual edit with the head. No source map enters, so it is scored against "direct".
GENERATED_METHOD = "generated"
KINDS = ("expression", "older", "younger", "from expression")


class Codec(Protocol):
    def encode(self, maps_mm: np.ndarray) -> np.ndarray:  # (B, H, W) mm -> (B, Z)
        ...

    def decode(self, z: np.ndarray, codes: np.ndarray, ages_years: np.ndarray) -> np.ndarray:  # -> (B, H, W) mm
        ...


@dataclasses.dataclass(frozen=True)
class NetCodec:
    """A torch SDVAE as a Codec (posterior-mean codes; batched)."""

    net: object
    batch: int = 32
    head: object = None  # an edit_head.EditHead: scored as "residual + head"

    def encode(self, maps_mm):
        from .evaluate import _encode

        return _encode(self.net, np.ascontiguousarray(maps_mm, np.float32), self.batch)

    def decode(self, z, codes, ages_years):
        from .evaluate import _decode

        return _decode(
            self.net,
            np.ascontiguousarray(z, np.float32),
            np.ascontiguousarray(codes, np.float32),
            np.ascontiguousarray(ages_years, np.float32),
            self.batch,
        )


@dataclasses.dataclass(frozen=True)
class TrainingBaselines:
    """The training corpus' simple predictors (every array float32 mm, (H, W) or (X, H, W))."""

    mean_map_mm: np.ndarray  # the mean of every training map
    expression_delta_mm: np.ndarray  # (X, H, W): mean over complete training identities of map[e] - map[neutral]
    age_slope_mm_per_year: np.ndarray  # per-texel least-squares slope of training neutral maps on age
    identities: int  # complete training identities behind the expression deltas
    maps: int


def neutral_index(corpus) -> int:
    names = corpus.expression_names
    return names.index("neutral") if "neutral" in names else 0


def training_baselines(corpus, rows=None, chunk: int = 256) -> TrainingBaselines:
    """Streamed over the training maps (float64 sums), so the whole corpus never sits in memory."""
    rows = corpus.indices("train") if rows is None else np.asarray(rows)
    n_expr, hw, neutral = len(corpus.expression_names), (corpus.size, corpus.size), neutral_index(corpus)
    ids, counts = np.unique(corpus.identity[rows], return_counts=True)
    complete = set(ids[counts == n_expr].tolist())
    if not complete:
        raise InputFileError(
            f"{corpus.path}: no training identity has all {n_expr} expressions; the editing baselines need them"
        )
    total = np.zeros(hw, np.float64)
    per_expr = np.zeros((n_expr, *hw), np.float64)
    for k in range(0, len(rows), chunk):
        r = rows[k : k + chunk]
        x = corpus.maps(r)
        total += x.sum(0, dtype=np.float64)
        keep = np.isin(corpus.identity[r], list(complete))
        for e in np.unique(corpus.expression[r][keep]):
            per_expr[e] += x[keep & (corpus.expression[r] == e)].sum(0, dtype=np.float64)
    mean_expr = per_expr / len(complete)
    # Age: regress the neutral maps of all training identities on age, texel by texel.
    n_rows = rows[corpus.expression[rows] == neutral]
    ages = corpus.age[n_rows].astype(np.float64)
    centred = ages - ages.mean()
    cov = np.zeros(hw, np.float64)
    for k in range(0, len(n_rows), chunk):
        cov += np.tensordot(centred[k : k + chunk], corpus.maps(n_rows[k : k + chunk]), axes=1)
    var = float(np.square(centred).sum())
    slope = cov / var if var > 0 else np.zeros(hw)
    return TrainingBaselines(
        mean_map_mm=(total / len(rows)).astype(np.float32),
        expression_delta_mm=(mean_expr - mean_expr[neutral]).astype(np.float32),
        age_slope_mm_per_year=slope.astype(np.float32),
        identities=len(complete),
        maps=len(rows),
    )


def band_weights(size: int, band_texels=BAND_TEXELS) -> np.ndarray:
    """(H, W//2+1) weights of `np.fft.rfft2` bins inside the band (2 for bins that stand for two, 0 outside)."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)  # cycles per texel
    inside = (f >= 1.0 / band_texels[1]) & (f <= 1.0 / band_texels[0])
    w = np.full(f.shape, 2.0)
    w[:, 0] = 1.0
    if size % 2 == 0:
        w[:, -1] = 1.0
    return (w * inside).astype(np.float64)


def band_power(maps_mm: np.ndarray, mask: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(B,) wrinkle-band power (mm² · texels, Parseval-scaled) of maps (B, H, W) inside the mask."""
    spec = np.fft.rfft2(np.asarray(maps_mm, np.float32) * mask)
    return (np.square(np.abs(spec)) * weights).sum(axis=(-2, -1)) / (mask.shape[0] * mask.shape[1])


class _Scores:
    """Sums over the edits of one kind, per predictor."""

    def __init__(self, methods=METHODS):
        self.edits = 0
        self.texels = 0
        self.true_change = 0.0  # Σ‖Δt‖²
        self.truth_sq = 0.0
        self.truth_band = 0.0
        self.delta_age = []
        self.m = {k: dict(sse=0.0, dot=0.0, pp=0.0, sq=0.0, band=0.0, wins=0) for k in methods}

    def add(self, preds: dict, truth, source, mask, weights, delta_age=None):
        y = truth[:, mask].astype(np.float64)  # (K, M)
        x = source[mask].astype(np.float64)
        dt = y - x
        self.edits += len(y)
        self.texels += y.size
        self.true_change += float(np.square(dt).sum())
        self.truth_sq += float(np.square(y).sum())
        self.truth_band += float(band_power(truth, mask, weights).sum())
        if delta_age is not None:
            self.delta_age += list(np.atleast_1d(delta_age))
        unchanged = np.square(x - y).sum(1)
        for name, p_maps in preds.items():
            p = np.broadcast_to(p_maps, truth.shape)
            pm = p[:, mask].astype(np.float64)
            dp = pm - x
            sse = np.square(pm - y).sum(1)
            s = self.m[name]
            s["sse"] += float(sse.sum())
            s["dot"] += float((dp * dt).sum())
            s["pp"] += float(np.square(dp).sum())
            s["sq"] += float(np.square(pm).sum())
            s["band"] += float(band_power(p, mask, weights).sum())
            s["wins"] += int((sse < unchanged).sum())

    def result(self) -> dict:
        tt = self.true_change
        out = {
            "edits": self.edits,
            "rms_true_change_mm": float(np.sqrt(tt / max(self.texels, 1))),
            "rms_truth_mm": float(np.sqrt(self.truth_sq / max(self.texels, 1))),
            "methods": {},
        }
        if self.delta_age:
            out["mean_abs_delta_age_years"] = float(np.mean(np.abs(self.delta_age)))
        for name, s in self.m.items():
            out["methods"][name] = {
                "rmse_mm": float(np.sqrt(s["sse"] / max(self.texels, 1))),
                "beats_unchanged": None if name == "unchanged" else s["wins"],
                "rms_ratio": float(np.sqrt(s["sq"] / self.truth_sq)) if self.truth_sq else None,
                "band_power_ratio": float(s["band"] / self.truth_band) if self.truth_band else None,
                "change_captured": float(s["dot"] / tt) if tt else None,
                "change_r2": float(1.0 - s["sse"] / tt) if tt else None,
                "change_rms_ratio": float(np.sqrt(s["pp"] / tt)) if tt else None,
            }
        return out


def _rmse(a, b, mask) -> float:
    return float(np.sqrt(np.mean(np.square(np.asarray(a, np.float64)[..., mask] - np.asarray(b)[..., mask]))))


def _identity_rows(corpus, ident: int) -> np.ndarray:
    """The identity's rows ordered by expression index (all expressions required)."""
    rows = corpus.indices(identity=int(ident))
    rows = rows[np.argsort(corpus.expression[rows], kind="stable")]
    if len(rows) != len(corpus.expression_names) or not np.array_equal(
        corpus.expression[rows], np.arange(len(corpus.expression_names))
    ):
        raise InputFileError(
            f"{corpus.path}: identity {ident} does not have each of the {len(corpus.expression_names)} expressions "
            "once; regenerate the corpus"
        )
    return rows


def edit_scores(
    codec: Codec,
    corpus,
    mask: np.ndarray,
    gen,
    baselines: TrainingBaselines,
    test_ids=None,
    step_years: float = AGE_STEP_YEARS,
    age_range=EDIT_AGES,
    band_texels=BAND_TEXELS,
    source_tolerance_mm: float = SOURCE_TOLERANCE_MM,
    source_kind: str = "capture",
) -> dict:
    """Editing scores of `codec` on the test identities (see the module docstring); `gen` is the corpus'
    DetailGenerator (the corpus manifest's seed makes its identities). `source_kind` "capture": the source is the
    neutral map as captured (a raw scan's situation: its capture noise counts against every edit that keeps it);
    "expected": the generator's expected neutral map (the edit alone: unchanged scores exactly the true change)."""
    if source_kind not in ("capture", "expected"):
        raise ShapeError(f"source_kind must be 'capture' or 'expected', got {source_kind!r}")
    seed = int(corpus.meta["seed"])
    test_ids = np.unique(corpus.identity[corpus.indices("test")]) if test_ids is None else np.asarray(test_ids)
    mask = np.asarray(mask, bool)
    neutral = neutral_index(corpus)
    n_expr = len(corpus.expression_names)
    weights = band_weights(corpus.size, band_texels)
    head = getattr(codec, "head", None)
    methods = (*METHODS, HEAD_METHOD, DENOISE_METHOD, GENERATED_METHOD) if head is not None else METHODS
    kinds = {k: _Scores(methods) for k in KINDS}
    per_expr = {e: {m: 0.0 for m in methods} | {"true_change": 0.0, "texels": 0} for e in range(n_expr)}
    recon_sse, recon_texels = 0.0, 0
    source_rms, sources_from = [], {"corpus": 0, "render": 0}
    swap = dict(own=0.0, swapped=0.0, truth=0.0, signal=0.0, truth_diff=0.0, texels=0, pairs=0)
    prev = None  # (person, z) of the previous test identity, for the code swap
    for position, ident in enumerate(test_ids):
        rows = _identity_rows(corpus, ident)
        codes = corpus.code[rows].astype(np.float32)  # (X, E), row e = expression e
        age = float(corpus.age[rows[neutral]])
        person = gen.identity(seed, int(ident))
        # The source is the map as captured (corpus v3: one capture per expression, the neutral one not
        # misregistered); the truth at a target is the generator's expected map (no capture noise).
        rendered = gen.render(person, codes[neutral], age, capture=neutral)
        stored = corpus.map(int(rows[neutral]))
        diff = _rmse(stored, rendered, mask)
        source_rms.append(diff)
        use_corpus = diff <= source_tolerance_mm
        x = stored if use_corpus else rendered
        sources_from["corpus" if use_corpus else "render"] += 1
        if source_kind == "expected":
            x = gen.render(person, codes[neutral], age)
        z = codec.encode(x[None])[0]
        older = float(np.clip(age + step_years, *age_range))
        younger = float(np.clip(age - step_years, *age_range))
        t_codes = np.concatenate([codes, codes[[neutral, neutral]]])  # (X + 2, E)
        t_ages = np.array([age] * n_expr + [older, younger], np.float32)
        truth = np.stack([gen.render(person, c, a) for c, a in zip(t_codes, t_ages, strict=True)])
        batch_z = np.repeat(z[None], len(t_codes), 0)
        if prev is not None:  # the previous identity's code at this identity's expressions and age
            batch_z = np.concatenate([batch_z, np.repeat(prev[1][None], n_expr, 0)])
            decoded = codec.decode(batch_z, np.concatenate([t_codes, codes]), np.concatenate([t_ages, t_ages[:n_expr]]))
            g, swapped = decoded[: len(t_codes)], decoded[len(t_codes) :]
            other = np.stack([gen.render(prev[0], c, age) for c in codes])
            y, own = truth[:n_expr][:, mask].astype(np.float64), g[:n_expr][:, mask]
            swap["own"] += float(np.square(own - y).sum())
            swap["swapped"] += float(np.square(swapped[:, mask] - y).sum())
            swap["truth"] += float(np.square(other[:, mask] - y).sum())
            swap["signal"] += float(np.square(own - swapped[:, mask].astype(np.float64)).sum())
            swap["texels"] += y.size
            swap["pairs"] += 1
        else:
            g = codec.decode(batch_z, t_codes, t_ages)
        g_source = g[neutral]  # the source state (neutral at the identity's age) decoded in the same batch
        preds = {
            "unchanged": x,
            "zero": np.zeros_like(x),
            "mean map": baselines.mean_map_mm,
            "mean delta": np.concatenate(
                [
                    x + baselines.expression_delta_mm,
                    x + np.float32(older - age) * baselines.age_slope_mm_per_year[None],
                    x + np.float32(younger - age) * baselines.age_slope_mm_per_year[None],
                ]
            ),
            "direct": g,
            "residual": residual_edit(x, g, g_source),
        }
        if head is not None:  # the local part of the edit: the expressions' changes of x itself (none for age)
            sources = np.repeat(x[None], len(t_codes), 0)
            ages = np.full(len(t_codes), age, np.float32)
            for name, denoise in ((HEAD_METHOD, False), (DENOISE_METHOD, True)):
                change = head.change(sources, codes[neutral], t_codes, ages, denoise, t_ages)
                preds[name] = preds["residual"] + change
            preds[GENERATED_METHOD] = _generated(codec, head, z, g, codes[neutral], t_codes, t_ages)
        preds = {k: np.broadcast_to(v, truth.shape) for k, v in preds.items()}
        expr = [e for e in range(n_expr) if e != neutral]
        for kind, sel, delta_age in (
            ("expression", expr, None),
            ("older", [n_expr], [older - age]),
            ("younger", [n_expr + 1], [younger - age]),
        ):
            kinds[kind].add({k: v[sel] for k, v in preds.items()}, truth[sel], x, mask, weights, delta_age)
        for e in range(n_expr):
            acc = per_expr[e]
            acc["true_change"] += float(np.square(truth[e][mask] - x[mask].astype(np.float64)).sum())
            acc["texels"] += int(mask.sum())
            for k, v in preds.items():
                acc[k] += float(np.square(v[e][mask] - truth[e][mask].astype(np.float64)).sum())
        # From an expression: the source shows preset p (cycled over the identities), moved to every other preset
        # and to neutral (what a scan, photo or fit at an expression asks of an edit).
        p = expr[position % len(expr)]
        others = [e for e in range(n_expr) if e != p]
        xp = gen.render(person, codes[p], age, capture=None if source_kind == "expected" else p)
        zp = codec.encode(xp[None])[0]
        gp = codec.decode(np.repeat(zp[None], len(others) + 1, 0), codes[[p] + others],
                          np.full(len(others) + 1, age, np.float32))  # fmt: skip
        from_p = {
            "unchanged": xp,
            "zero": np.zeros_like(xp),
            "mean map": baselines.mean_map_mm,
            "mean delta": xp + baselines.expression_delta_mm[others] - baselines.expression_delta_mm[p],
            "direct": gp[1:],
            "residual": residual_edit(xp, gp[1:], gp[0]),
        }
        if head is not None:
            sources, ages = np.repeat(xp[None], len(others), 0), np.full(len(others), age, np.float32)
            for name, denoise in ((HEAD_METHOD, False), (DENOISE_METHOD, True)):
                from_p[name] = from_p["residual"] + head.change(sources, codes[p], codes[others], ages, denoise)
            from_p[GENERATED_METHOD] = _generated(codec, head, zp, gp[1:], codes[neutral], codes[others], ages)
        from_p = {k: np.broadcast_to(v, (len(others), *xp.shape)) for k, v in from_p.items()}
        kinds["from expression"].add(from_p, truth[others], xp, mask, weights)
        recon_sse += float(np.square(g[neutral][mask] - truth[neutral][mask].astype(np.float64)).sum())
        recon_texels += int(mask.sum())
        prev = (person, z)
    t = max(swap["texels"], 1)
    return {
        "identities": len(test_ids),
        "source_kind": source_kind,
        "age_step_years": step_years,
        "target_ages_clipped_to": list(age_range),
        "band_texels": list(band_texels),
        "source": {
            **sources_from,
            "tolerance_mm": source_tolerance_mm,
            "corpus_vs_render_rms_mm_max": float(np.max(source_rms)) if source_rms else None,
        },
        "baselines": {"training_identities": baselines.identities, "training_maps": baselines.maps},
        "kinds": {k: s.result() for k, s in kinds.items()},
        "per_expression_rmse_mm": {
            corpus.expression_names[e]: {
                k: float(np.sqrt(acc[k] / max(acc["texels"], 1))) for k in (*methods, "true_change")
            }
            for e, acc in per_expr.items()
        },
        "reconstruction_rmse_mm": float(np.sqrt(recon_sse / max(recon_texels, 1))),
        "code_swap": {
            "pairs": swap["pairs"],
            "own_rmse_mm": float(np.sqrt(swap["own"] / t)),
            "swapped_rmse_mm": float(np.sqrt(swap["swapped"] / t)),
            "cost_mm": float(np.sqrt(swap["swapped"] / t) - np.sqrt(swap["own"] / t)),
            "cost_ratio": float(np.sqrt(swap["swapped"] / swap["own"])) if swap["own"] else None,
            "perfect_model_swapped_rmse_mm": float(np.sqrt(swap["truth"] / t)),
            "identity_signal": float(np.sqrt(swap["signal"] / swap["truth"])) if swap["truth"] else None,
        },
    }


def _generated(codec, head, z, decoded_targets, neutral_code, target_codes, target_ages) -> np.ndarray:
    """(T, H, W) what `DetailRuntime.generate` shows for identity code z at the targets: G(z, t) + H(G(z, ref);
    ref -> t), with `decoded_targets` = G(z, t) decoded already."""
    from . import REFERENCE_AGE

    ref = codec.decode(z[None], neutral_code[None], np.array([REFERENCE_AGE], np.float32))[0]
    n = len(decoded_targets)
    sources = np.repeat(ref[None], n, 0)
    change = head.change(sources, neutral_code, target_codes, np.full(n, REFERENCE_AGE, np.float32), False, target_ages)
    return decoded_targets + change


def spread(maps: np.ndarray, mask: np.ndarray) -> float:
    """Mean over the mask of the per-texel standard deviation across maps (K, H, W)."""
    return float(np.asarray(maps, np.float64).std(axis=0)[mask].mean())  # float64: equal maps spread exactly 0


def disentanglement_scores(codec: Codec, corpus, test_ids, mask, floor_mm: float = 1e-7) -> dict:
    """Table 2 with its normalisation (see the module docstring); the ratio is None (undefined) when the decoder's
    neutral maps do not vary across identities."""
    mask = np.asarray(mask, bool)
    neutral = neutral_index(corpus)
    within, decoded_neutral, truth_within, truth_neutral = [], [], [], []
    for ident in test_ids:
        rows = corpus.indices(identity=int(ident))
        rows = rows[np.argsort(corpus.expression[rows], kind="stable")]
        at_rest = np.flatnonzero(corpus.expression[rows] == neutral)
        if not len(at_rest):
            log.warning("identity %s has no neutral map: left out of the disentanglement scores", ident)
            continue
        n = int(at_rest[0])
        maps = corpus.maps(rows)
        z = codec.encode(maps)
        code0 = np.repeat(corpus.code[rows[n]][None].astype(np.float32), len(rows), 0)
        dec = codec.decode(z, code0, corpus.age[rows].astype(np.float32))
        within.append(spread(dec, mask))
        decoded_neutral.append(dec[n])
        truth_within.append(spread(maps, mask))
        truth_neutral.append(maps[n])
    if not within:
        raise InputFileError(f"{corpus.path}: no test identity has a neutral map; Table 2 needs one per identity")
    across = spread(np.stack(decoded_neutral), mask) if len(within) > 1 else 0.0
    truth_across = spread(np.stack(truth_neutral), mask) if len(within) > 1 else 0.0
    ignores = len(within) > 1 and across <= floor_mm
    undefined = len(within) < 2 or ignores
    return {
        "mean_std_mm": float(np.mean(within)),
        "median_std_mm": float(np.median(within)),
        "identities": len(within),
        "across_identities_std_mm": across,
        "normalised": None if undefined else float(np.mean(within) / across),
        "normalised_median": None if undefined else float(np.median(within) / across),
        "decoder_ignores_identity": bool(ignores),
        "truth_within_std_mm": float(np.mean(truth_within)),
        "truth_across_std_mm": truth_across,
        "truth_normalised": float(np.mean(truth_within) / truth_across) if truth_across > floor_mm else None,
    }


def markdown(edits: dict | None, disentangle: dict | None = None) -> str:
    """The readable section of eval.md for the editing and weak-model scores."""
    lines: list[str] = []
    if edits:
        src, per = edits["source"], edits["per_expression_rmse_mm"]
        lo, hi = edits["target_ages_clipped_to"]
        if edits.get("source_kind") == "expected":
            head = (
                f"## Editing from the expected map ({edits['identities']} test identities, against the generator's "
                "expected maps)",
                "Source: each identity's expected neutral map (no capture noise: the edit alone is measured, and "
                "leaving the map unchanged scores exactly the true change). Encoded, then moved to the ",
            )
        else:
            head = (
                f"## Editing from the capture ({edits['identities']} test identities, against the generator's "
                "expected maps)",
                f"Source: each identity's neutral map as captured, from the corpus for {src['corpus']} identities "
                f"(equal to the generator's render of that capture within {src['tolerance_mm']:g} mm RMS; largest "
                f"difference {src['corpus_vs_render_rms_mm_max']:.2g} mm), rendered for {src['render']}; its capture "
                "noise counts against every edit that keeps it. Encoded, then moved to the ",
            )
        lines += [
            head[0],
            "",
            head[1] + f"{len(per) - 1} other expressions at its age, and to its age ± {edits['age_step_years']:g} "
            "years "
            f"(clipped to {lo:g}–{hi:g}) at neutral. Reconstruction of the neutral map itself (direct): "
            f"{edits['reconstruction_rmse_mm']:.4f} mm. Band: wavelengths {edits['band_texels'][0]:g}–"
            f"{edits['band_texels'][1]:g} texels. Captured = Σ⟨Δp, Δt⟩ / Σ‖Δt‖² (share of the true change reproduced); "
            "R² = 1 − Σ‖p − y‖² / Σ‖Δt‖² (0 = as good as leaving the map unchanged).",
        ]
        titles = {
            "expression": "expression edits",
            "older": "older",
            "younger": "younger",
            "from expression": "from an expression (source at a preset, to every other and to neutral)",
        }
        for kind, r in edits["kinds"].items():
            if kind not in titles:  # a report from before that kind
                continue
            extra = ""
            if "mean_abs_delta_age_years" in r:
                extra = f", mean |Δage| {r['mean_abs_delta_age_years']:.1f} years"
            lines += [
                "",
                f"| {titles[kind]} ({r['edits']} edits; true change RMS {r['rms_true_change_mm']:.4f} mm{extra}) "
                "| RMSE (mm) | beats unchanged | RMS / truth | band power / truth | captured | R² |",
                "|---|---|---|---|---|---|---|",
            ]
            for name, m in r["methods"].items():
                wins = "–" if m["beats_unchanged"] is None else f"{m['beats_unchanged']}/{r['edits']}"
                cells = [f"{m['rmse_mm']:.4f}", wins] + [
                    "–" if m[k] is None else f"{m[k]:.3f}"
                    for k in ("rms_ratio", "band_power_ratio", "change_captured", "change_r2")
                ]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        cols = ("true_change", "unchanged", "mean delta", "direct", "residual")
        cols += tuple(m for m in (HEAD_METHOD, DENOISE_METHOD, GENERATED_METHOD) if m in next(iter(per.values())))
        lines += ["", "| RMSE per expression (mm) | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for name, v in per.items():
            lines.append(f"| {name} | " + " | ".join(f"{v[c]:.4f}" for c in cols) + " |")
        s = edits["code_swap"]
        ratio = "–" if s["cost_ratio"] is None else f"{s['cost_ratio']:.3f}×"
        signal = "–" if s["identity_signal"] is None else f"{s['identity_signal']:.3f}"
        if not s["pairs"]:
            lines += ["", "Code swap: needs two test identities."]
        else:
            lines += [
                "",
                f"Code swap ({s['pairs']} pairs, {len(per)} expressions each): decoding with the previous test "
                f"identity's code gives RMSE {s['swapped_rmse_mm']:.4f} mm against {s['own_rmse_mm']:.4f} mm with "
                f"the map's own code ({ratio}, {s['cost_mm']:+.4f} mm); a perfect model would go from 0 to "
                f"{s['perfect_model_swapped_rmse_mm']:.4f} mm. The two decodings differ by {signal} of the two "
                "identities' true difference (RMS).",
            ]
    if disentangle:
        lines += [""]
        for k, d in disentangle.items():
            if d["normalised"] is not None:
                norm = f"{d['normalised']:.3f}"
            elif d["decoder_ignores_identity"]:
                norm = "undefined (the decoder's neutral maps do not depend on the identity code)"
            else:
                norm = "undefined (one test identity)"
            truth = "–" if d["truth_normalised"] is None else f"{d['truth_normalised']:.3f}"
            lines.append(
                f"Disentanglement normalised ({k} L_dis): spread {d['mean_std_mm']:.4f} mm / spread across identities "
                f"{d['across_identities_std_mm']:.4f} mm = {norm} (a perfect model: 0; the maps themselves, an "
                f"identity code keeping all expression: {truth})."
            )
    return "\n".join(lines) + "\n" if lines else ""
