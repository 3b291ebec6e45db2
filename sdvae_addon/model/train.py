"""Training the SDVAE (paper §3.2): reconstruction + KL (weight 0.01) + expression and age discriminators behind a
gradient-reversal layer whose factor is annealed 0 -> λ_max (9), Adam 1e-4, batch permutation for the independent
pairs.

`train()` is a generator of per-step statistics. Everything random is a function of (seed, step, rank): the batch
order, the reparameterisation noise and the permutation. So a run resumed from its last checkpoint continues at the
same step with the same result. Runs unchanged under `torchrun --nproc-per-node N` (DistributedDataParallel: gloo
on CPU, NCCL with CUDA); rank 0 writes checkpoints, curves and the history.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, InputFileError, ShapeError
from ..paths import atomic_write_text
from . import checkpoint
from .net import ModelConfig, normalise_age

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000  # upper bound; `minutes` usually stops earlier
    minutes: float = 0.0  # wall-clock budget (0: none)
    batch: int = 12  # per process
    lr: float = 1e-4
    kl_weight: float = 0.01
    # "sum": L_rec in mm² summed over a map's texels and KL in nats summed over the code, per map (the usual VAE
    # likelihood scaling); "mean": both averaged, with maps in units of map_scale_mm (a far stronger KL and L_dis).
    reduction: str = "sum"
    lambda_max: float = 9.0  # gradient-reversal factor after annealing
    anneal_steps: int = 4000  # λ follows the DANN schedule 2/(1+exp(-10 p)) - 1 over these steps
    disentangle: bool = True  # False: the ablation without L_dis
    bf16: bool = True  # bfloat16 autocast on the CPU (about 2x faster here); CUDA uses it too
    seed: int = 0
    val_every: int = 500
    ckpt_every: int = 500
    val_maps: int = 240
    # Identities held out of the training split for validation and model selection (the test split stays unseen:
    # `eval` reports on it). The checkpoint with the lowest validation RMSE is kept as best.safetensors.
    val_identities: int = 30

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def grl_lambda(step: int, cfg: TrainConfig) -> float:
    if not cfg.disentangle:
        return 0.0
    p = min(1.0, step / max(1, cfg.anneal_steps))
    return cfg.lambda_max * (2.0 / (1.0 + math.exp(-10.0 * p)) - 1.0)


def batch_indices(step: int, n: int, batch: int, world: int, rank: int, seed: int) -> np.ndarray:
    """The corpus rows of one process's batch at `step`: epochs are seeded permutations of the train rows."""
    start = step * batch * world + rank * batch
    out = []
    while len(out) < batch:
        epoch, offset = divmod(start + len(out), n)
        perm = np.random.default_rng([seed, epoch, 0xDA7A]).permutation(n)
        take = min(batch - len(out), n - offset)
        out.extend(perm[offset : offset + take])
    return np.asarray(out)


def _dist():
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        import torch

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    return world, rank


def losses(model, maps, codes, ages_norm, step: int, cfg: TrainConfig, generator):
    """The loss terms of one batch (the model may be DDP-wrapped)."""
    import torch
    import torch.nn.functional as F

    from .net import grad_reverse

    net = model.module if hasattr(model, "module") else model
    mu, logvar = net.encoder(maps)
    eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
    z = mu + eps * (0.5 * logvar).exp()
    recon = net.decoder(z, codes, ages_norm)
    kl_terms = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).float()
    if cfg.reduction == "sum":
        rec = (recon.float() - maps).pow(2).flatten(1).sum(1).mean()
        kl = kl_terms.sum(1).mean()
    else:
        scale = net.config.map_scale_mm
        rec = F.mse_loss(recon.float() / scale, maps / scale)
        kl = kl_terms.mean()
    total = rec + cfg.kl_weight * kl
    stats = {"rec": rec.detach(), "kl": kl.detach()}
    lam = grl_lambda(step, cfg)
    if cfg.disentangle:
        perm = torch.randperm(len(z), generator=generator, device="cpu").to(z.device)
        zr = grad_reverse(z, lam)
        d_terms = {}
        for name, disc, code in (("d_exp", net.d_exp, codes), ("d_age", net.d_age, ages_norm[:, None])):
            coupled = disc(zr, code)
            independent = disc(zr, code[perm])
            logits = torch.cat([coupled, independent]).float()
            labels = torch.cat([torch.ones_like(coupled), torch.zeros_like(independent)]).float()
            d_terms[name] = F.binary_cross_entropy_with_logits(logits, labels)
            acc = ((logits > 0).float() == labels).float().mean()
            stats[f"{name}_acc"] = acc.detach()
        total = total + d_terms["d_exp"] + d_terms["d_age"]
        stats.update({k: v.detach() for k, v in d_terms.items()})
    stats["loss"] = total.detach()
    stats["lambda"] = lam
    return total, stats


def split_validation(corpus, train_rows: np.ndarray, n_identities: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(training rows, validation rows): `n_identities` seeded training identities become the validation set."""
    ids = np.unique(corpus.identity[train_rows])
    if n_identities <= 0 or len(ids) <= n_identities:
        return train_rows, np.zeros(0, dtype=train_rows.dtype)
    held = np.random.default_rng([seed, 0x7A1]).choice(ids, size=n_identities, replace=False)
    is_val = np.isin(corpus.identity[train_rows], held)
    return train_rows[~is_val], train_rows[is_val]


def face_mask(corpus, rows: np.ndarray) -> np.ndarray:
    """(H, W) bool: texels that are non-zero in any of the given maps (the detail maps' face region)."""
    acc = np.zeros((corpus.size, corpus.size), bool)
    for i in rows[:: max(1, len(rows) // 64)]:
        acc |= corpus.map(int(i)) != 0
    return acc


def validate(model, corpus, rows: np.ndarray, mask: np.ndarray, batch: int = 24) -> float:
    """RMSE (mm, inside the face mask) of reconstructing maps from their posterior means and true conditions."""
    import torch

    net = model.module if hasattr(model, "module") else model
    net.eval()
    err, count = 0.0, 0
    m = torch.from_numpy(mask)
    with torch.no_grad():
        for k in range(0, len(rows), batch):
            idx = rows[k : k + batch]
            x = torch.from_numpy(corpus.maps(idx)).float()[:, None]
            codes = torch.from_numpy(corpus.code[idx]).float()
            ages = torch.from_numpy(normalise_age(corpus.age[idx].astype(np.float32)))
            mu, _ = net.encode(x)
            y = net.decode(mu, codes, ages)
            err += float(((y - x)[:, 0][:, m] ** 2).sum())
            count += int(m.sum()) * len(idx)
    net.train()
    return math.sqrt(err / max(count, 1))


def train(data, out, model_config: ModelConfig, cfg: TrainConfig, resume: bool = False) -> Iterator[dict]:
    """Train on the corpus at `data`, writing to the run folder `out`; yields statistics every step."""
    import torch

    from ..corpus.store import Corpus

    world, rank = _dist()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    corpus = Corpus(data)
    if corpus.size != model_config.size:
        raise ShapeError(
            f"the corpus holds {corpus.size}² maps but the model is configured for "
            f"{model_config.size}²: pass --size {corpus.size}"
        )
    if corpus.code.shape[1] != model_config.expressions:
        raise ShapeError(f"the corpus codes have {corpus.code.shape[1]} entries, the model {model_config.expressions}")
    train_rows = corpus.indices("train")
    train_rows, val_rows = split_validation(corpus, train_rows, cfg.val_identities, cfg.seed)
    if len(train_rows) < cfg.batch:
        raise InputFileError(f"{data}: only {len(train_rows)} training maps, fewer than one batch of {cfg.batch}")
    out = Path(out)
    ckpt_path = out / checkpoint.CHECKPOINT_FILE
    from .net import SDVAE

    torch.manual_seed(cfg.seed)
    net = SDVAE(model_config).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    start, history, elapsed0 = 0, [], 0.0
    if resume and ckpt_path.exists():
        loaded = checkpoint.load(ckpt_path, with_optimizer=True)
        if loaded.config != model_config:
            raise CheckpointError(
                f"{ckpt_path} was trained with another model configuration: resume with the same "
                "settings or train into a new folder"
            )
        net.load_state_dict(loaded.model.state_dict())
        opt.load_state_dict(loaded.optimizer_state)
        start = int(loaded.train_state["step"])
        elapsed0 = float(loaded.train_state.get("elapsed_s", 0.0))
        history = json.loads((out / "history.json").read_text()) if (out / "history.json").exists() else []
        history = [h for h in history if h["step"] <= start]
        log.info("resuming %s at step %d", out, start)
    elif ckpt_path.exists() and not resume:
        raise InputFileError(f"{out} already holds a training run: pass --resume to continue it, or use a new folder")
    model = net
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    mask = face_mask(corpus, train_rows)
    val_rows = np.sort(val_rows)[: cfg.val_maps] if len(val_rows) else np.sort(train_rows)[: cfg.val_maps]
    best = min((h["val_rmse_mm"] for h in history if "val_rmse_mm" in h), default=math.inf)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "face_mask.npy", mask)
        atomic_write_text(
            out / "config.json",
            json.dumps(
                {"model": model_config.to_dict(), "train": cfg.to_dict(), "data": str(data), "world_size": world},
                indent=2,
            ),
        )
    t0 = time.perf_counter()

    def save(at_step: int) -> None:
        _save(
            out,
            net,
            opt,
            model_config,
            cfg,
            at_step,
            elapsed0 + time.perf_counter() - t0,
            history,
            world,
            _meta(corpus, data),
        )

    def save_best(at_step: int, val: float) -> None:
        state = {"step": at_step, "val_rmse_mm": val, "samples": at_step * cfg.batch * world, "train": cfg.to_dict()}
        state["world_size"] = world
        state["elapsed_s"] = elapsed0 + time.perf_counter() - t0
        checkpoint.save(out / checkpoint.BEST_FILE, net, train_state=state, meta=_meta(corpus, data))

    net.train()
    step = start
    for step in range(start, cfg.steps):
        elapsed = elapsed0 + time.perf_counter() - t0
        if cfg.minutes and elapsed > cfg.minutes * 60:
            break
        rows = train_rows[batch_indices(step, len(train_rows), cfg.batch, world, rank, cfg.seed)]
        maps = torch.from_numpy(corpus.maps(rows)).float()[:, None].to(device)
        codes = torch.from_numpy(corpus.code[rows]).float().to(device)
        ages = torch.from_numpy(normalise_age(corpus.age[rows].astype(np.float32))).to(device)
        gen = torch.Generator(device="cpu").manual_seed(
            int(np.random.SeedSequence([cfg.seed, step, rank]).generate_state(1)[0])
        )
        if device.type != "cpu":
            gen = torch.Generator(device=device).manual_seed(int(gen.initial_seed()))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            loss, stats = losses(model, maps, codes, ages, step, cfg, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        row = {k: float(v) for k, v in stats.items()}
        row.update(step=step + 1, samples=(step + 1) * cfg.batch * world, elapsed_s=elapsed)
        done = step + 1
        if rank == 0 and (done % cfg.val_every == 0 or done == cfg.steps):
            row["val_rmse_mm"] = validate(model, corpus, val_rows, mask)
        if rank == 0:
            history.append(row)
        if rank == 0 and row.get("val_rmse_mm", math.inf) < best:
            best = row["val_rmse_mm"]
            save_best(done, best)
        if rank == 0 and (done % cfg.ckpt_every == 0 or done == cfg.steps):
            save(done)
        yield row
    else:
        step = cfg.steps
        return
    # Stopped by the time budget: checkpoint where we are, with a validation figure.
    if rank == 0:
        val = validate(model, corpus, val_rows, mask)
        history.append(
            {
                "step": step,
                "val_rmse_mm": val,
                "samples": step * cfg.batch * world,
                "elapsed_s": elapsed0 + time.perf_counter() - t0,
            }
        )
        if val < best:
            save_best(step, val)
        save(step)


def _meta(corpus, data) -> dict:
    return {
        "code_names": list(corpus.code_names),
        "expression_names": list(corpus.expression_names),
        "data": str(data),
        "corpus_meta": corpus.meta,
    }


def _save(
    out: Path, net, opt, model_config, cfg, step: int, elapsed: float, history: list, world: int, meta: dict
) -> None:
    state = {
        "step": step,
        "elapsed_s": elapsed,
        "samples": step * cfg.batch * world,
        "train": cfg.to_dict(),
        "world_size": world,
    }
    checkpoint.save(out / checkpoint.CHECKPOINT_FILE, net, optimizer=opt, train_state=state, meta=meta)
    atomic_write_text(out / "history.json", json.dumps(history))
    try:
        plot_curves(history, out / "curves.png")
    except ImportError:  # matplotlib missing: the history is still there
        pass


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history if "rec" in h]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for key in ("rec", "kl", "loss"):
        vals = [h[key] for h in history if "rec" in h]
        axes[0].plot(steps, vals, label=key, lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_title("training losses")
    axes[0].legend()
    for key in ("d_exp", "d_age"):
        vals = [h.get(key) for h in history if key in h]
        if vals:
            axes[1].plot([h["step"] for h in history if key in h], vals, label=key, lw=0.8)
    axes[1].axhline(math.log(2), color="grey", ls=":", lw=0.8, label="chance (ln 2)")
    axes[1].set_title("discriminator losses")
    axes[1].legend()
    val = [(h["step"], h["val_rmse_mm"]) for h in history if "val_rmse_mm" in h]
    if val:
        axes[2].plot(*zip(*val, strict=True), marker="o", ms=3)
    axes[2].set_title("validation RMSE (mm, held-out identities)")
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
