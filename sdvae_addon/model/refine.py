"""The decoder's local output stage (`ModelConfig.refine_radius`), fitted in closed form after training.

A linear path reconstructs a map as its projection on K basis maps (furrows blurred, and fine grain the basis cannot
tell to be the person's), and nothing in the decoder sees that map to correct it (the convolutions run beside the
linear path, not after it). The stage replaces each decoded texel by a linear function of the decoded map's
(2R+1)² neighbourhood, its signed square, its magnitude and 1 (`net.refine_features`), with weights per block of an
L × L grid, bilinear between block centres when applied. The weights are least squares over identities drawn fresh
from the corpus' training stream (never a corpus identity; captures as the corpus stores them), each block's pulled
towards the weights pooled over the whole face by a ridge, so a block with little face in it falls back to the
pooled ones.
Measured, it corrects partly by shrinking: it takes out grain and deepens the outlines it can place.

    python -m sdvae_addon refine --run runs/default/checkpoint.safetensors --data data/corpus \\
        --out runs/default/refined.safetensors --identities 200 --workers 2

The figures (held-out stream identities here, the corpus' test identities in `eval`): README, "The local output
stage".
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from ..errors import ShapeError

RADIUS = 2
BLOCKS = 16
RIDGE = 1e-3  # each block's pull towards the pooled weights, relative to its mean Gram diagonal
CHUNK = 20  # maps decoded (and their features built) at a time


@dataclasses.dataclass
class BlockSystem:
    """Least-squares normal equations of the stage, one per block: gram (L², F, F) and rhs (L², F), float64."""

    gram: np.ndarray
    rhs: np.ndarray
    blocks: int

    @classmethod
    def empty(cls, features: int, blocks: int) -> BlockSystem:
        return cls(np.zeros((blocks * blocks, features, features)), np.zeros((blocks * blocks, features)), blocks)

    def add(self, features: np.ndarray, target: np.ndarray, mask: np.ndarray) -> None:
        """features (B, F, H, W), target (B, H, W) mm, mask (H, W) bool: the texels that count."""
        b, f, h, w = features.shape
        n = self.blocks
        if h % n or w % n:
            raise ShapeError(f"{n} blocks do not divide a {h}x{w} map")
        m = mask.astype(np.float32)
        x = (features * m).reshape(b, f, n, h // n, n, w // n).transpose(2, 4, 0, 3, 5, 1).reshape(n * n, -1, f)
        y = (target * m).reshape(b, n, h // n, n, w // n).transpose(1, 3, 0, 2, 4).reshape(n * n, -1, 1)
        xt = x.transpose(0, 2, 1)
        self.gram += np.matmul(xt, x).astype(np.float64)
        self.rhs += np.matmul(xt, y)[..., 0].astype(np.float64)

    def solve(self, ridge: float = RIDGE) -> np.ndarray:
        """(F, L, L) float32 weights: the pooled solution, then each block's ridge-pulled towards it."""
        f = self.gram.shape[-1]
        g_all, r_all = self.gram.sum(0), self.rhs.sum(0)
        scale = max(float(np.trace(g_all)) / f, 1e-30)
        pooled = np.linalg.solve(g_all + 1e-6 * scale * np.eye(f), r_all)
        lam = ridge * scale / len(self.gram)
        per_block = np.linalg.solve(self.gram + lam * np.eye(f), (self.rhs + lam * pooled)[..., None])[..., 0]
        return per_block.T.reshape(f, self.blocks, self.blocks).astype(np.float32)


def decode_unstaged(net, maps: np.ndarray, codes: np.ndarray, ages: np.ndarray):
    """The decoder's map before the stage, from each map's own code (posterior mean), expression and age."""
    import torch

    from .net import normalise_age

    with torch.no_grad():
        z, _ = net.encode(torch.from_numpy(np.ascontiguousarray(maps, np.float32))[:, None])
        return net.decoder(
            z, torch.from_numpy(np.asarray(codes, np.float32)), torch.from_numpy(normalise_age(ages)), refine=False
        )


def with_stage(net, radius: int = RADIUS, blocks: int = BLOCKS):
    """A copy of the SDVAE `net` with an identity output stage of that size (its other weights the same)."""
    from .net import SDVAE

    cfg = dataclasses.replace(net.config, refine_radius=int(radius), refine_blocks=int(blocks))
    out = SDVAE(cfg)
    state = {k: v for k, v in net.state_dict().items() if k != "decoder.refine_weights"}
    missing, unexpected = out.load_state_dict(state, strict=False)
    if unexpected or set(missing) - {"decoder.refine_weights"}:
        raise ShapeError(f"cannot add an output stage: missing {missing[:3]}, unexpected {unexpected[:3]}")
    return out.eval()


def fit_refine(
    net,
    batches: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    mask: np.ndarray,
    ridge: float = RIDGE,
) -> tuple[np.ndarray, dict]:
    """Fit the output stage of `net` (its config's radius and blocks; an SDVAE with `refine_radius` > 0) on
    batches of (maps (B, H, W) mm, codes (B, E), ages (B,) years), reconstructed from their own codes. Sets the
    weights in the network and returns them (F, L, L) with the fit's statistics."""
    import torch

    from .net import refine_features

    cfg = net.config
    if not cfg.refine_radius:
        raise ShapeError("the network has no output stage (refine_radius 0): add one with `with_stage` first")
    mask = np.asarray(mask, bool)
    system = BlockSystem.empty((2 * cfg.refine_radius + 1) ** 2 + 3, cfg.refine_blocks)
    t = time.perf_counter()
    count = 0
    sq = 0.0
    for maps, codes, ages in batches:
        for s in range(0, len(maps), CHUNK):
            x = np.asarray(maps[s : s + CHUNK], np.float32)
            raw = decode_unstaged(net, x, codes[s : s + CHUNK], ages[s : s + CHUNK])
            system.add(refine_features(raw, cfg.refine_radius).numpy(), x, mask)
            sq += float((((raw[:, 0].numpy() - x) ** 2) * mask).sum())
            count += len(x)
    if count == 0:
        raise ShapeError("no maps to fit the output stage on")
    weights = system.solve(ridge)
    net.decoder.refine_weights.copy_(torch.from_numpy(weights))
    stats = {
        "maps": count,
        "radius": cfg.refine_radius,
        "blocks": cfg.refine_blocks,
        "ridge": ridge,
        "fit_rmse_before_mm": float(np.sqrt(sq / (count * mask.sum()))),
        "seconds": round(time.perf_counter() - t, 1),
    }
    return weights, stats


def score(net, batches: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], mask: np.ndarray) -> dict:
    """RMSE (mm, over `mask`) of the reconstruction without and with the output stage on these batches."""
    import torch

    from .net import refine_apply

    mask = np.asarray(mask, bool)
    err = {"without": 0.0, "with": 0.0}
    n = 0
    for maps, codes, ages in batches:
        for s in range(0, len(maps), CHUNK):
            x = np.asarray(maps[s : s + CHUNK], np.float32)
            raw = decode_unstaged(net, x, codes[s : s + CHUNK], ages[s : s + CHUNK])
            with torch.no_grad():
                out = refine_apply(raw, net.decoder.refine_weights, net.config.refine_radius)
            err["without"] += float((((raw[:, 0].numpy() - x) ** 2) * mask).sum())
            err["with"] += float((((out[:, 0].numpy() - x) ** 2) * mask).sum())
            n += len(x)
    if n == 0:
        raise ShapeError("no maps to score")
    out = {f"rmse_{k}_mm": float(np.sqrt(v / (n * mask.sum()))) for k, v in err.items()}
    out["maps"] = n
    out["ratio"] = out["rmse_with_mm"] / out["rmse_without_mm"]
    return out


def stream_batches(
    corpus, first: int, count: int, workers: int = 1, seed: int | None = None, progress: Callable | None = None
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(maps, codes, ages) of stream identities first .. first + count − 1, one identity (20 captures) at a time."""
    from .stream import stream_items

    for item in stream_items(corpus, first, count, workers, seed, progress):
        yield np.asarray(item["maps"], np.float32), np.asarray(item["codes"]), np.asarray(item["ages"])
