"""The scan denoiser: a small CNN that takes the scanner's noise out of an extracted detail map.

An extracted map is the scan's detail as the scan has it: its vertices' noise (0.02–0.05 mm on a synthetic scan, as
fine as pores) and what a mesh with about a vertex a texel keeps of 1–2-texel detail. A linear (Wiener) filter cannot
tell the two apart (README, "Fitting to a 3D scan"); a CNN that has seen both can, a little: it learns where lines,
pores and anatomy sit in the map and what noise looks like beside them.

    den = load_denoiser()                   # the shipped checkpoints/scan_denoiser.safetensors (None if absent)
    clean = den.apply(extracted_mm, mask)   # (H, W) mm, 0 outside the mask

Trained on synthetic scans (`fit/synthetic.py`: the face model at random identity and expression, a generator map of
a person of the training seed, noise 0–0.06 mm, decimation, holes), extracted on the true surface with the fit's
2 × 2 rays a texel, against the true map: `python -m sdvae_addon scan-denoiser --out F` (`make scan-denoiser`). The
network is residual (it predicts the correction; the last layer starts at zero, so an untrained network is the
identity) and sees the map in units of `scale_mm` and the mask.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import numpy as np

from ..errors import CheckpointError
from ..paths import atomic_path

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "scan_denoiser.safetensors"
TRAIN_PERSON_SEED = 0  # the generator seed of the training corpus: the evaluation's scans use HELD_OUT_SEED
FIRST_PERSON = 20_000  # training scans take persons from here on (the stored corpus uses indices below 1,000)
SUITS_UP_TO = 1.5  # a map whose RMS exceeds this times the training maps' largest is not denoised (`suits`)


@dataclasses.dataclass(frozen=True)
class DenoiserConfig:
    """The network's settings, stored in its file. The defaults are those of files from before `mirror` and
    `positional` (they load unchanged); `TRAINED` is what training builds now."""

    channels: int = 32
    layers: int = 5  # 3 × 3 convolutions: a receptive field of 2 · layers + 1 texels
    scale_mm: float = 0.05  # input and output unit
    # Average the network's correction of the map and of its mirror image (the UV layout is left-right symmetric:
    # the face mask overlaps its mirror to 99.94 %). False in files from before it.
    mirror: bool = False
    # Two more input channels: the texel's distance from the UV layout's vertical centre line (|u - 0.5|, mirror-
    # invariant) and its height v, so the network can learn where on the face lines and noise sit.
    positional: bool = False


# What `scan-denoiser` trains (`make scan-denoiser`): measured on 16 held-out simulated scans (seed 5, extracted on
# their true surface; README), mirrored training patches and the position channels took the error from 0.0248 to
# 0.0242 mm, mirror averaging to 0.0242 (4,000 steps: 0.0239); 48 channels and 7 layers instead did not help
# (0.0249).
TRAINED = DenoiserConfig(mirror=True, positional=True)


def _network(cfg: DenoiserConfig):
    import torch

    layers = [torch.nn.Conv2d(4 if cfg.positional else 2, cfg.channels, 3, padding=1), torch.nn.ReLU()]
    for _ in range(cfg.layers - 2):
        layers += [torch.nn.Conv2d(cfg.channels, cfg.channels, 3, padding=1), torch.nn.ReLU()]
    last = torch.nn.Conv2d(cfg.channels, 1, 3, padding=1)
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    return torch.nn.Sequential(*layers, last)


class ScanDenoiser:
    """The network and its configuration; `apply` is numpy in, numpy out."""

    def __init__(self, cfg: DenoiserConfig = DenoiserConfig(), net=None, meta: dict | None = None):
        self.cfg = cfg
        self.net = net if net is not None else _network(cfg)
        self.meta = dict(meta or {})

    def inputs(self, map_mm: np.ndarray, mask: np.ndarray):
        """(1 or N, 2, H, W) float32 tensor: the map in scale units (0 where invalid) and the mask."""
        import torch

        m = np.asarray(mask, bool)
        x = np.where(m, np.asarray(map_mm, np.float32), 0.0) / self.cfg.scale_mm
        chans = [x, m.astype(np.float32)]
        if self.cfg.positional:
            h, w = m.shape[-2:]
            u = np.broadcast_to(np.abs((np.arange(w) + 0.5) / w - 0.5) * 2, m.shape)
            v = np.broadcast_to(((np.arange(h) + 0.5) / h)[:, None], m.shape)
            chans += [u, v]
        return torch.from_numpy(np.stack(chans, axis=-3).astype(np.float32))

    def forward(self, x):
        """Denoised map in scale units from `inputs` (a torch tensor, batched)."""
        return x[:, 0] + self.net(x)[:, 0]

    def forward_mirrored(self, x):
        """`forward`, averaged with the mirrored map's correction mirrored back (`DenoiserConfig.mirror`)."""
        flipped = self.net(x.flip(-1)).flip(-1)
        return x[:, 0] + 0.5 * (self.net(x) + flipped)[:, 0]

    def apply(self, map_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(H, W) float32 mm: the denoised map, 0 outside the mask."""
        import torch

        if np.shape(map_mm) != np.shape(mask) or np.ndim(map_mm) != 2:
            raise ValueError(f"map {np.shape(map_mm)} and mask {np.shape(mask)} must be one (H, W) shape")
        with torch.no_grad():
            run = self.forward_mirrored if self.cfg.mirror else self.forward
            y = run(self.inputs(map_mm, mask)[None])[0].numpy() * self.cfg.scale_mm
        return np.where(np.asarray(mask, bool), y, 0.0).astype(np.float32)

    def suits(self, map_mm: np.ndarray, mask: np.ndarray) -> tuple[bool, float]:
        """(whether this map is like the training scans' extractions, its RMS in mm over the mask). A scan whose
        detail is far deeper (a sculpt, another kind of surface: the LeePerrySmith head's is 0.46 mm against at most
        0.1 in training) is left as measured: the network never saw such maps and flattens them."""
        m = np.asarray(mask, bool)
        rms = float(np.sqrt(np.mean(np.asarray(map_mm, np.float64)[m] ** 2))) if m.any() else 0.0
        top = (self.meta.get("extracted_rms_mm") or [None, None])[1]
        return (top is None or rms <= SUITS_UP_TO * top), rms

    def save(self, path) -> Path:
        from safetensors.torch import save_file

        tensors = {k: v.detach().contiguous() for k, v in self.net.state_dict().items()}
        meta = {"config": json.dumps(dataclasses.asdict(self.cfg)), "meta": json.dumps(self.meta)}
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata=meta)
        return Path(path)

    @classmethod
    def load(cls, path) -> ScanDenoiser:
        from safetensors import SafetensorError, safe_open

        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"scan denoiser {path} not found: build it with `make scan-denoiser`, or fit "
                                  "without denoising (fit-scan --no-denoise)")  # fmt: skip
        try:
            with safe_open(str(path), "pt") as f:
                header = f.metadata() or {}
                tensors = {k: f.get_tensor(k) for k in f.keys()}
            cfg = DenoiserConfig(**json.loads(header["config"]))
            den = cls(cfg, meta=json.loads(header.get("meta", "{}")))
            den.net.load_state_dict(tensors)
        except (OSError, KeyError, ValueError, RuntimeError, TypeError, SafetensorError) as e:
            raise CheckpointError(
                f"{path} is not a scan denoiser ({type(e).__name__}: {e}); rebuild it with `python -m sdvae_addon "
                "scan-denoiser --out FILE` or fit without denoising (fit-scan --no-denoise)"
            ) from e
        den.net.eval()
        return den


@functools.lru_cache(maxsize=2)
def load_denoiser(path: str | None = None) -> ScanDenoiser | None:
    """The denoiser at `path` (default: the shipped file); None when the default file is absent."""
    p = Path(path) if path else SHIPPED
    if path is None and not p.is_file():
        return None
    return ScanDenoiser.load(p)


# ---------------------------------------------------------------------------------------------------------------
# Training data and training


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    scans: int = 48
    seed: int = 1  # the scans' seed (eval-fit scan's cases are seeds 0-3 of its own stream: another stream here)
    noise_mm: tuple[float, float] = (0.0, 0.06)
    steps: int = 4000  # 2,000: 0.0242 mm on the held-out scans, 4,000: 0.0239 (README)
    batch: int = 16
    patch: int = 64
    lr: float = 1e-3
    validation: int = 4  # the last scans: validation, not trained on
    mirror: bool = True  # also train on mirrored patches (half the batches' patches, seeded)


def simulate_pair(model, gen, index: int, seed: int, noise_range=(0.0, 0.06), sampler=None) -> dict:
    """One synthetic scan's extraction on its true surface (the fit's 2 × 2 rays) and the true map."""
    from .align import UNITS_PER_CM
    from .extract import ScanGeometry, extract_detail, texel_sampler
    from .synthetic import HOLES, make_synthetic_scan

    rng = np.random.default_rng([seed, index, 0xDE])
    hole = ([None] + list(HOLES))[int(rng.integers(0, len(HOLES) + 1))]
    decimate = float(rng.uniform(0.5, 0.9)) if rng.random() < 0.5 else None
    syn = make_synthetic_scan(
        model, gen, seed=int(rng.integers(1 << 30)), levels=2, hole=hole, decimate_mm=decimate,
        noise_mm=float(rng.uniform(*noise_range)), person_seed=TRAIN_PERSON_SEED,
        person_index=FIRST_PERSON + seed * 10_000 + index,
    )  # fmt: skip
    face = gen.anatomy.face_mask
    sampler = sampler or texel_sampler(model, 2 * face.shape[0], 1)
    geom = ScanGeometry.build(syn.scan.vertices, syn.scan.faces)
    ex = extract_detail(sampler, syn.base_cm, syn.similarity, 10.0 / UNITS_PER_CM[syn.units], geom, face)
    return {"extracted": ex.map_mm.astype(np.float32), "mask": ex.mask, "truth": syn.map_mm.astype(np.float32),
            "weight": ex.mask & (face > 0.5) & ~syn.missing, "noise_mm": syn.noise_mm}  # fmt: skip


def simulate_pairs(cfg: TrainConfig, cache: Path | None = None, progress=None) -> list[dict]:
    """cfg.scans pairs, each cached as cache/pair_<seed>_<i>.npz when a cache folder is given (resumable)."""
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict
    from .extract import texel_sampler

    tools = None  # (face model, generator, sampler): loaded once, when the first scan is not cached
    pairs = []
    for i in range(cfg.scans):
        f = None if cache is None else Path(cache) / f"pair_{cfg.seed}_{i}.npz"
        if f is not None and f.is_file():
            with np.load(f) as d:
                pair = {k: d[k] for k in d.files}
        else:
            if tools is None:
                model = load_ict()
                gen = DetailGenerator(model)
                tools = (model, gen, texel_sampler(model, 2 * gen.anatomy.face_mask.shape[0], 1))
            pair = simulate_pair(tools[0], tools[1], i, cfg.seed, cfg.noise_mm, tools[2])
            if f is not None:
                f.parent.mkdir(parents=True, exist_ok=True)
                with atomic_path(f) as tmp, open(tmp, "wb") as fh:
                    np.savez_compressed(fh, **pair)
        pairs.append(pair)
        if progress is not None:
            progress(i + 1, cfg.scans)
    return pairs


def rmse(a, b, w) -> float:
    w = np.asarray(w, bool)
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b))[w] ** 2))) if w.any() else float("nan")


def train_denoiser(pairs: list[dict], cfg: TrainConfig = TrainConfig(), net_cfg: DenoiserConfig = TRAINED,
                   progress=None) -> ScanDenoiser:  # fmt: skip
    """Adam on random patches of the training pairs (all but the last cfg.validation), masked squared error
    against the true map over the measured face; `meta` holds the validation pairs' RMSE before and after."""
    import torch

    if len(pairs) <= cfg.validation:
        raise ValueError(f"{len(pairs)} scans leave none to train on beside {cfg.validation} for validation")
    torch.manual_seed(cfg.seed)
    den = ScanDenoiser(net_cfg)
    train, val = pairs[: len(pairs) - cfg.validation], pairs[len(pairs) - cfg.validation :]
    x = torch.cat([den.inputs(p["extracted"], p["mask"])[None] for p in train])
    y = torch.from_numpy(np.stack([p["truth"] for p in train]) / net_cfg.scale_mm).float()
    w = torch.from_numpy(np.stack([p["weight"] for p in train]).astype(np.float32))
    opt = torch.optim.Adam(den.net.parameters(), cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng(cfg.seed)
    size, P = x.shape[-1], cfg.patch
    start = time.perf_counter()
    den.net.train()
    for step in range(cfg.steps):
        idx = rng.integers(0, len(x), cfg.batch)
        r, c = rng.integers(0, size - P + 1, (2, cfg.batch))
        xb = torch.stack([x[i, :, a : a + P, b : b + P] for i, a, b in zip(idx, r, c, strict=True)])
        yb = torch.stack([y[i, a : a + P, b : b + P] for i, a, b in zip(idx, r, c, strict=True)])
        wb = torch.stack([w[i, a : a + P, b : b + P] for i, a, b in zip(idx, r, c, strict=True)])
        if cfg.mirror:  # the mirrored face is a face too (a left-right symmetric UV layout)
            flip = torch.from_numpy(rng.random(cfg.batch) < 0.5)
            xb = torch.where(flip[:, None, None, None], xb.flip(-1), xb)
            yb, wb = (torch.where(flip[:, None, None], t.flip(-1), t) for t in (yb, wb))
        loss = ((den.forward(xb) - yb) ** 2 * wb).sum() / wb.sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if progress is not None:
            progress(step + 1, cfg.steps, float(loss.detach()))
    den.net.eval()
    levels = [float(np.sqrt(np.mean(p["extracted"][p["mask"]] ** 2))) for p in train if p["mask"].any()]
    before = [rmse(p["extracted"], p["truth"], p["weight"]) for p in val]
    after = [rmse(den.apply(p["extracted"], p["mask"]), p["truth"], p["weight"]) for p in val]
    den.meta = {  # as the file stores it (JSON: tuples become lists)
        "train": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "training_scans": len(train),
        "extracted_rms_mm": [min(levels), max(levels)],  # what `suits` compares a scan's map with
        "validation_rmse_mm": {"extracted": float(np.mean(before)), "denoised": float(np.mean(after))},
        "seconds": round(time.perf_counter() - start, 1),
    }
    return den
