"""The edit head: the part of a residual edit that comes from the map itself, not from its identity code.

A residual edit moves a map x (a scan's, a file's, a fit's) from its source state (expression code s, age a) to a
target expression t as

    x + G(z, t) − G(z, s) + H(x; s, t, a)

G's change carries what the 128-number identity code holds. H moves what the code cannot hold: the person's own
fine furrows, which deepen with the expression, and the capture's noise, which the truth at the target does not
have. For each preset expression p of the corpus and each block of B × B texels, H is a linear function of x's
3 × 3 neighbourhood and of its products with the normalised age (20 numbers, with a constant and the age):

    Δ_p(x, a)[texel] = f(x, a)[texel] · k_p[block]

fitted in closed form: ridge regression, the normal equations of every texel of a block pooled, over freshly
generated identities (the training stream's generator and seed, never a corpus identity), predicting each preset's
expected map (the truth an edit should reach) minus the neutral source, from clean neutral maps and from neutral
captures alike (`edit-head --sources both`). The neutral preset's own "change" is then what a source's capture
noise is (D); the others' are structure plus D, and the structure is Δ_p − D. The weights are interpolated
bilinearly between block centres when applied. An arbitrary expression code is read as non-negative weights α of
the presets' codes (c ≈ Σ_p α_p c_p, projected gradient), so H(x; s, t, a) = Σ_p (α_p(t) − α_p(s)) (Δ_p − D)(x, a):
zero at the source state, linear between presets; `denoise` adds D(x) at every state (for scans and fits, whose
capture noise the truth does not have).

A source at another expression is first taken back to its neutral: per preset, a second local function R_p (the
"return part", fitted the same way from each clean preset map to the same person's neutral map) gives
x₀ = x + Σ_p α_p(s) R_p(x), and the structure is read off x₀: H = Σ_p (α_p(t) − α_p(s)) (Δ_p − D)(x₀, a). (Read off
x itself, a source that already shows an expression's furrows would have them deepened again: from a preset source
that made edits worse than leaving the map unchanged.) The age part moves the features by the normalised age
change d and d², fitted on the same person rendered at other ages.

Numpy only (the runtime imports it in stock Blender); fitting draws identities through `model.stream`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, ShapeError
from ..paths import atomic_path
from .checkpoint import SCALE_PREFIX, dequantize_rows, quantize_rows

log = logging.getLogger(__name__)

FORMAT = "sdvae-edit-head"
FORMAT_VERSION = 2  # 2: int8 rows with power-of-two scales (1: float16)
RADIUS = 1  # the neighbourhood: (2R + 1)² texels
BLOCK = 4  # texels per block side: 64 × 64 blocks on a 256² map
RIDGE = 1e-3  # times the mean diagonal of a block's normal matrix
NNLS_ITERATIONS = 300
AGE_STEPS = (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0)  # the age part learns from the same person at these offsets
AGE_TOP = 80.0  # up to this age (the generator extrapolates sensibly this far)


def _age_norm(age_years) -> np.ndarray:
    from . import normalise_age

    return np.asarray(normalise_age(np.asarray(age_years, np.float32)), np.float32)


def features(maps_mm: np.ndarray, age_years, radius: int = RADIUS) -> np.ndarray:
    """(B, H, W) maps and (B,) ages → (B, H, W, F) float32: the (2R+1)² neighbourhood (zero outside the map), the
    same times the normalised age, 1 and the normalised age; F = 2 (2R+1)² + 2."""
    x = np.asarray(maps_mm, np.float32)
    b, h, w = x.shape
    r = int(radius)
    p = np.pad(x, ((0, 0), (r, r), (r, r)))
    nb = np.stack(
        [p[:, r + dy : r + dy + h, r + dx : r + dx + w] for dy in range(-r, r + 1) for dx in range(-r, r + 1)], -1
    )
    a = np.broadcast_to(_age_norm(age_years), (b,))[:, None, None, None]
    ones = np.ones((b, h, w, 1), np.float32)
    return np.concatenate([nb, nb * a, ones, ones * a], -1)


def _bilinear_weights(n_blocks: int, block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each texel index along one axis: the two block indices and the weight of the second (block centres)."""
    pos = (np.arange(n_blocks * block) + 0.5) / block - 0.5
    lo = np.clip(np.floor(pos).astype(np.int64), 0, n_blocks - 1)
    hi = np.clip(lo + 1, 0, n_blocks - 1)
    t = np.clip(pos - lo, 0.0, 1.0).astype(np.float32)
    t[hi == lo] = 0.0
    return lo, hi, t


def upsample(blocks: np.ndarray, block: int) -> np.ndarray:
    """(L, L, ...) per-block values → (L·block, L·block, ...) bilinear between block centres (clamped at edges)."""
    lo, hi, t = _bilinear_weights(blocks.shape[0], block)
    shape = (-1,) + (1,) * (blocks.ndim - 1)
    rows = blocks[lo] * (1 - t).reshape(shape) + blocks[hi] * t.reshape(shape)
    lo, hi, t = _bilinear_weights(blocks.shape[1], block)
    shape = (1, -1) + (1,) * (blocks.ndim - 2)
    return rows[:, lo] * (1 - t).reshape(shape) + rows[:, hi] * t.reshape(shape)


def preset_weights(codes: np.ndarray, presets: np.ndarray, iterations: int = NNLS_ITERATIONS) -> np.ndarray:
    """(B, E) expression codes → (B, P) non-negative α minimising ‖c − αᵀ presets‖² (projected gradient with
    Nesterov momentum; P is small). A code equal to a preset gives that preset's one-hot weights."""
    c = np.atleast_2d(np.asarray(codes, np.float64))
    p = np.asarray(presets, np.float64)
    gram = p @ p.T
    rhs = c @ p.T  # (B, P)
    step = 1.0 / max(float(np.linalg.eigvalsh(gram).max()), 1e-12)
    a = np.zeros_like(rhs)
    y, t = a.copy(), 1.0
    for _ in range(int(iterations)):
        a_next = np.maximum(y - step * (y @ gram - rhs), 0.0)
        t_next = 0.5 * (1 + np.sqrt(1 + 4 * t * t))
        y = a_next + (t - 1) / t_next * (a_next - a)
        a, t = a_next, t_next
    return a.astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class EditHead:
    """Per preset expression and block, the weights of the local edit (see the module docstring)."""

    weights: np.ndarray  # (X, L, L, F) float32, every preset's change from a source map, the neutral one included
    presets: np.ndarray  # (X, E) float32 the presets' expression codes
    preset_names: tuple[str, ...]
    code_names: tuple[str, ...]
    block: int
    radius: int
    meta: dict
    neutral: int = 0  # the neutral preset: its "change" is what the source's capture noise is (`denoise`)
    age_weights: np.ndarray | None = None  # (L, L, 2F): an age change d (normalised) moves by f·(d k₁ + d² k₂)
    return_weights: np.ndarray | None = None  # (X, L, L, F): each preset's map back to its neutral (R_p; 0 neutral)

    @property
    def size(self) -> int:
        return self.weights.shape[1] * self.block

    @property
    def _moving(self) -> np.ndarray:
        return np.array([p for p in range(len(self.presets)) if p != self.neutral])

    @functools.cached_property
    def _structure(self) -> np.ndarray:
        """(P, L, L, F) each moving preset's structural change: its weights less the neutral preset's (computed once:
        live details ask for it every frame)."""
        return self.weights[self._moving] - self.weights[self.neutral]

    @property
    def _age_kernels(self) -> tuple[np.ndarray, np.ndarray]:
        """(L, L, F) twice: the age part's weights of the normalised age change d and of d²."""
        nf = self.weights.shape[-1]
        return self.age_weights[..., :nf], self.age_weights[..., nf:]

    def change(
        self, maps_mm, source_codes, target_codes, age_years, denoise: bool = False, target_age_years=None
    ) -> np.ndarray:
        """(B, H, W) or (H, W) maps at source codes (B, E) and ages (B,) → the head's change to target codes (B, E):
        each preset's structural change (its change less the neutral one's) mixed by α(target) − α(source) per
        block, interpolated, applied to the features of the map taken back to its neutral (the return part, when
        the head has one and the source is not neutral); zero at the source state. `denoise`: also remove what
        the head reads as capture noise (the neutral preset's change), at every state, the source's included:
        for maps from scans and fits, not for clean maps."""
        x = np.asarray(maps_mm, np.float32)
        single = x.ndim == 2
        x = x[None] if single else x
        if x.ndim != 3 or x.shape[1:] != (self.size, self.size):
            raise ShapeError(f"the edit head moves ({self.size}, {self.size}) maps, got {x.shape}")
        b, e = len(x), self.presets.shape[1]
        s = np.broadcast_to(np.asarray(source_codes, np.float32), (b, e))
        t = np.broadcast_to(np.asarray(target_codes, np.float32), (b, e))
        ages = np.broadcast_to(np.asarray(age_years, np.float32), (b,))
        t_ages = ages if target_age_years is None else np.broadcast_to(np.asarray(target_age_years, np.float32), (b,))
        d_age = _age_norm(t_ages) - _age_norm(ages) if self.age_weights is not None else np.zeros(b, np.float32)
        moving = self._moving
        presets = self.presets[moving]
        a_s = preset_weights(s, presets)
        da = preset_weights(t, presets) - a_s  # (B, P)
        out = np.zeros_like(x)
        for i in range(b):
            active, aging = np.abs(da[i]).max() > 1e-6, abs(float(d_age[i])) > 1e-6
            if not (active or aging or denoise):
                continue
            f = features(x[i : i + 1], ages[i : i + 1], self.radius)[0]
            k = np.zeros_like(self.weights[0])
            if active:
                k_struct = np.tensordot(da[i], self._structure, axes=1)
                if self.return_weights is not None and a_s[i].max() > 1e-6:  # read the structure off the neutral
                    back = np.tensordot(a_s[i], self.return_weights[moving], axes=1)
                    x0 = x[i] + np.einsum("hwf,hwf->hw", f, upsample(back, self.block))
                    f0 = features(x0[None], ages[i : i + 1], self.radius)[0]
                    out[i] = np.einsum("hwf,hwf->hw", f0, upsample(k_struct, self.block))
                else:
                    k = k + k_struct
            if aging:
                k1, k2 = self._age_kernels
                k = k + d_age[i] * k1 + d_age[i] ** 2 * k2
            if denoise:
                k = k + self.weights[self.neutral]
            out[i] += np.einsum("hwf,hwf->hw", f, upsample(k, self.block))
        return out[0] if single else out

    def neutral_kernels(self, target_code) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The change from a neutral source to the (E,) `target_code` as per-texel kernels on `features` (with the
        source's age): structure (H, W, F), and the age part's kernels of d and d² (H, W, F each; None without an
        age part), d the normalised age change. change = Σ_F features · (structure + d·k₁ + d²·k₂), as `change`
        computes it for a neutral source without denoising; `torch_generator` differentiates through it."""
        da = preset_weights(np.asarray(target_code, np.float32)[None], self.presets[self._moving])[0]
        k = upsample(np.tensordot(da, self._structure, axes=1), self.block).astype(np.float32)
        if self.age_weights is None:
            return k, None, None
        k1, k2 = (upsample(w, self.block).astype(np.float32) for w in self._age_kernels)
        return k, k1, k2

    # ------------------------------------------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        from safetensors.numpy import save_file

        path = Path(path)
        config = {"block": self.block, "radius": self.radius, "size": self.size, "neutral": self.neutral}
        metadata = {
            "format": FORMAT,
            "format_version": str(FORMAT_VERSION),
            "config": json.dumps(config),
            "preset_names": json.dumps(list(self.preset_names)),
            "code_names": json.dumps(list(self.code_names)),
            "meta": json.dumps(self.meta),
        }
        tensors = {"presets": self.presets.astype(np.float32)}
        for name in ("weights", "return_weights"):  # int8 rows (one per preset and block): 95 % of the bytes, halved
            w = getattr(self, name)
            if w is not None:
                tensors[name], tensors[SCALE_PREFIX + name] = quantize_rows(w)
        if self.age_weights is not None:  # float16: its rows mix d and d² weights of very different sizes
            tensors["age_weights"] = self.age_weights.astype(np.float16)
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata=metadata)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EditHead:
        from safetensors import safe_open

        path = Path(path)
        try:
            with safe_open(str(path), framework="numpy") as f:
                md = f.metadata() or {}
                keys = set(f.keys())

                def read(name):  # int8 rows with their scales, or float16 (heads written before them)
                    if name not in keys:
                        return None
                    if SCALE_PREFIX + name in keys:
                        return dequantize_rows(f.get_tensor(name), f.get_tensor(SCALE_PREFIX + name))
                    return f.get_tensor(name).astype(np.float32)

                weights, presets = read("weights"), read("presets")
                age_weights, back = read("age_weights"), read("return_weights")
                if weights is None or presets is None:
                    raise KeyError("the file holds no 'weights' or 'presets'")
        except Exception as e:  # safetensors raises its own SafetensorError
            raise CheckpointError(f"{path} is not a readable edit head ({type(e).__name__}: {e})") from None
        if md.get("format") != FORMAT:
            raise CheckpointError(f"{path} is a safetensors file but not an SDVAE edit head")
        if int(md.get("format_version", 0)) > FORMAT_VERSION:
            raise CheckpointError(f"{path} is an edit head from a newer version: update the add-on")
        try:
            config = json.loads(md["config"])
            head = cls(
                weights,
                presets,
                tuple(json.loads(md["preset_names"])),
                tuple(json.loads(md["code_names"])),
                int(config["block"]),
                int(config["radius"]),
                json.loads(md.get("meta", "{}")),
                int(config["neutral"]),
                age_weights,
                back,
            )
        except (KeyError, ValueError) as e:
            raise CheckpointError(f"{path}: its settings cannot be read ({e}); the file is damaged") from None
        nf = 2 * (2 * head.radius + 1) ** 2 + 2
        if weights.ndim != 4 or weights.shape[-1] != nf or weights.shape[0] != len(presets):
            raise CheckpointError(f"{path}: weights of shape {weights.shape} do not match its settings")
        if back is not None and back.shape != weights.shape:
            raise CheckpointError(f"{path}: return weights of shape {back.shape} do not match its weights")
        finite = np.isfinite(weights).all() and np.isfinite(presets).all()
        if not (finite and (back is None or np.isfinite(back).all())):
            raise CheckpointError(f"{path} holds NaN or infinity: it is damaged")
        return head


def head_path(checkpoint_path: str | os.PathLike) -> Path:
    """Where a checkpoint's edit head lives: `NAME.edit.safetensors` beside `NAME.safetensors`."""
    p = Path(checkpoint_path)
    return p.with_name(f"{p.stem}.edit.safetensors")


def load_beside(checkpoint_path, code_names=None, size=None) -> EditHead | None:
    """The edit head beside a checkpoint, or None when there is none or it does not fit the model (logged)."""
    p = head_path(checkpoint_path)
    if not p.is_file():
        return None
    head = EditHead.load(p)
    if code_names is not None and tuple(code_names) != head.code_names:
        log.warning("ignoring %s: it was fitted for other expression codes", p)
        return None
    if size is not None and int(size) != head.size:
        log.warning("ignoring %s: it moves %d² maps, the model makes %d²", p, head.size, size)
        return None
    return head


def torch_generator(net, head: EditHead | None, target_code, refine: bool = True):
    """What `DetailRuntime.generate` shows, differentiable (torch) in the identity code and the age, for fits:
    fn(z (B, Z), c (B, E), age_norm (B,)) → (B, 1, H, W) mm = G(z, c, a) + H(G(z, ref); neutral → target_code,
    REFERENCE_AGE → a). The head's expression part is that of the fixed (E,) `target_code` (a fit's large-scale
    expression; its preset weights are a projection, not differentiated), its age part follows a. Both decodings
    run as one batch. Without a head: `net.decode`. `refine=False`: the decoder without its output stage."""
    import torch
    import torch.nn.functional as F

    from . import REFERENCE_AGE

    if head is None:
        return net.decode if refine else (lambda z, c, a: net.decode(z, c, a, refine=False))
    k, k1, k2 = (None if t is None else torch.as_tensor(t) for t in head.neutral_kernels(target_code))
    ref = float(_age_norm(REFERENCE_AGE))
    r = head.radius

    def fn(z, c, a):
        b = z.shape[0]
        both = net.decode(torch.cat([z, z]), torch.cat([c, torch.zeros_like(c)]),
                          torch.cat([a.expand(b), torch.full((b,), ref)]), refine=refine)  # fmt: skip
        g, base = both[:b], both[b:, 0]
        h, w = base.shape[-2:]
        nb = F.unfold(F.pad(base[:, None], (r, r, r, r)), 2 * r + 1).transpose(1, 2).reshape(b, h, w, -1)
        ones = torch.ones(b, h, w, 1)
        f = torch.cat([nb, nb * ref, ones, ones * ref], -1)  # `features` of the reference decode, at its age
        kern = k[None]
        if k1 is not None:
            d = (a.expand(b) - ref)[:, None, None, None]
            kern = kern + d * k1 + d * d * k2
        return g + (f * kern).sum(-1)[:, None]

    return fn


# ----------------------------------------------------------------------------------------------------- fitting
class _Accumulator:
    """Pooled normal equations per block: G (L, L, F, F) and, per preset, b (P, L, L, F)."""

    def __init__(self, size: int, presets: int, block: int, radius: int, widths: int = 1):
        if size % block:
            raise ShapeError(f"the block ({block}) must divide the map size ({size})")
        self.block, self.radius, self.n = block, radius, size // block
        nf = widths * (2 * (2 * radius + 1) ** 2 + 2)  # `widths` copies of the features (the age part: f·d, f·d²)
        self.gram = np.zeros((self.n, self.n, nf, nf), np.float64)
        self.rhs = np.zeros((presets, self.n, self.n, nf), np.float64)
        self.identities = 0

    def _blocks(self, a: np.ndarray) -> np.ndarray:  # (H, W, ...) → (L, L, B², ...)
        n, b = self.n, self.block
        return a.reshape(n, b, n, b, *a.shape[2:]).swapaxes(1, 2).reshape(n, n, b * b, *a.shape[2:])

    def add(self, neutral_mm: np.ndarray, changes_mm: np.ndarray, age_years: float) -> None:
        nb, nf = self.n * self.n, self.gram.shape[-1]
        f = self._blocks(features(neutral_mm[None], [age_years], self.radius)[0]).reshape(nb, -1, nf)  # (L², B², F)
        ft = f.transpose(0, 2, 1)
        self.gram += (ft @ f).reshape(self.gram.shape)
        y = self._blocks(np.moveaxis(changes_mm, 0, -1)).reshape(nb, -1, len(changes_mm))  # (L², B², P)
        self.rhs += np.moveaxis((ft @ y).reshape(self.n, self.n, nf, -1), -1, 0)
        self.identities += 1

    def solve(self, ridge: float = RIDGE) -> np.ndarray:
        g = self.gram.copy()
        scale = np.trace(g, axis1=-2, axis2=-1) / g.shape[-1]  # (L, L)
        g[..., np.arange(g.shape[-1]), np.arange(g.shape[-1])] += ridge * np.maximum(scale, 1e-12)[..., None]
        k = np.linalg.solve(g[None], self.rhs[..., None])[..., 0]  # (P, L, L, F)
        return k.astype(np.float32)


class _AgeAccumulator(_Accumulator):
    """The age part's normal equations: features f·d and f·d² of each (source, target at another age) pair."""

    def __init__(self, size: int, block: int, radius: int):
        super().__init__(size, 1, block, radius, widths=2)

    def add_ages(self, source_mm, age_years: float, targets_mm, target_ages) -> None:
        nb, nf = self.n * self.n, self.gram.shape[-1] // 2
        f = self._blocks(features(source_mm[None], [age_years], self.radius)[0]).reshape(nb, -1, nf)
        for target, t_age in zip(targets_mm, target_ages, strict=True):
            d = float(_age_norm(t_age) - _age_norm(age_years))
            g = np.concatenate([f * d, f * d * d], -1)  # (L², B², 2F)
            gt = g.transpose(0, 2, 1)
            self.gram += (gt @ g).reshape(self.gram.shape)
            y = self._blocks((target - source_mm)[..., None]).reshape(nb, -1, 1)
            self.rhs[0] += (gt @ y).reshape(self.n, self.n, -1)
        self.identities += 1


def fit_edit_head(
    identities: Iterable[tuple[np.ndarray, np.ndarray, float]],
    table: np.ndarray,
    expression_names,
    code_names,
    neutral: int = 0,
    block: int = BLOCK,
    radius: int = RADIUS,
    ridge: float = RIDGE,
    meta: dict | None = None,
) -> EditHead:
    """Fit from (source (H, W) mm, targets (X, H, W) mm at each expression of `table` (X, E), the person's age):
    each preset's change target − source is regressed on the source's features; the neutral target's change is
    the source's capture noise (zero for a clean source)."""
    table = np.asarray(table, np.float32)
    acc = ages = None
    back: list[_Accumulator] = []  # the return part: one per preset (its own sources, so its own normal matrix)
    for item in identities:
        source, targets, age = np.asarray(item[0], np.float32), np.asarray(item[1], np.float32), float(item[2])
        if targets.shape[0] != len(table):
            raise ShapeError(f"each identity needs {len(table)} maps (one per expression), got {targets.shape[0]}")
        if acc is None:
            acc = _Accumulator(source.shape[-1], len(table), block, radius)
        acc.add(source, targets - source, age)
        if len(item) > 3:  # a clean source: the same person at other ages (the age part), and back from each preset
            ages = ages or _AgeAccumulator(source.shape[-1], block, radius)
            ages.add_ages(source, age, np.asarray(item[3], np.float32), item[4])
            back = back or [_Accumulator(source.shape[-1], 1, block, radius) for _ in table]
            for p, preset_map in enumerate(targets):
                if p != neutral:
                    back[p].add(preset_map, (targets[neutral] - preset_map)[None], age)
    if acc is None or acc.identities < 2:
        raise ShapeError("the edit head needs at least 2 identities")
    meta = dict(meta or {}, identities=acc.identities, ridge=ridge, age_identities=ages.identities if ages else 0)
    names = tuple(str(n) for n in expression_names)
    age_weights = ages.solve(ridge)[0] if ages is not None and ages.identities >= 2 else None
    weights = acc.solve(ridge)
    return_weights = None
    meta["return_identities"] = back[(neutral + 1) % len(table)].identities if back else 0
    if meta["return_identities"] >= 2:
        return_weights = np.zeros_like(weights)
        for p, a in enumerate(back):
            if p != neutral:
                return_weights[p] = a.solve(ridge)[0]
    return EditHead(
        weights, table, names, tuple(code_names), block, radius, meta, int(neutral), age_weights, return_weights
    )


def stream_identities(corpus, count: int, workers: int = 1, seed: int | None = None, progress=None):
    """(source, targets, age) of `count` fresh identities of the corpus' training stream (`model.stream`), in
    order: the neutral capture and the captures at every expression."""
    from .stream import stream_items

    for item in stream_items(corpus, 0, count, workers, seed, progress):
        maps = np.asarray(item["maps"], np.float32)
        yield maps[0], maps, float(item["ages"][0])  # captured targets: the neutral's own change is 0


def _expected_identity(args) -> tuple[np.ndarray, np.ndarray, float]:
    """One stream identity (in a worker after `synth._init_worker`): its expected maps at every preset expression
    (no capture effects: the truth an edit should reach), its neutral capture, and its age."""
    from ..corpus import synth
    from ..corpus.generator import AGE_MIN

    seed, index = args
    gen, table = synth._WORKER["gen"], synth._WORKER["table"]
    person = gen.identity(seed, index)
    maps = np.stack([gen.render(person, code) for code in table])
    t_ages = np.array([a for a in (person.age + d for d in AGE_STEPS) if AGE_MIN <= a <= AGE_TOP], np.float32)
    at_ages = np.stack([gen.render(person, table[0], float(a)) for a in t_ages])
    return maps, gen.render(person, table[0], capture=0), person.age, at_ages, t_ages


def expected_identities(corpus, count: int, sources: str = "both", workers: int = 1, seed=None, progress=None):
    """(source, targets, age) of `count` fresh stream identities; the targets are the generator's EXPECTED maps at
    each preset, the source the expected neutral map ("expected"), the neutral capture ("capture"), or one item of
    each ("both": the head then learns to move clean maps and captured ones alike, and what a capture's noise is)."""
    from ..corpus import synth
    from .stream import stream_seed

    if sources not in ("expected", "capture", "both"):
        raise ShapeError(f"sources must be 'expected', 'capture' or 'both', got {sources!r}")
    seed = stream_seed(corpus, seed)
    jobs = [(seed, i) for i in range(count)]
    if workers > 0:
        pool = synth.generator_pool(workers, None, corpus.size)
        results = pool.imap(_expected_identity, jobs)
    else:
        synth._init_worker(None, corpus.size)
        pool, results = None, map(_expected_identity, jobs)
    try:
        for i, (maps, capture, age, at_ages, t_ages) in enumerate(results):
            if sources in ("expected", "both"):  # a clean source also teaches the age part
                yield maps[0], maps, age, at_ages, t_ages
            if sources in ("capture", "both"):
                yield capture, maps, age
            if progress is not None:
                progress(i + 1, count)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()


def npy_identities(path, ages, progress=None):
    """(source, targets, age) from a (N, X, H, W) array of captures (`scripts/model_bounds.py generate`) and ages."""
    a = np.load(path, mmap_mode="r")
    for i in range(a.shape[0]):
        if progress is not None:
            progress(i + 1, a.shape[0])
        maps = np.asarray(a[i], np.float32)
        yield maps[0], maps, float(ages[i])
