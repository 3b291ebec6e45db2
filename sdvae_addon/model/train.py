"""Training the SDVAE (paper §3.2): reconstruction + KL (weight 0.01) + expression and age discriminators behind a
gradient-reversal layer whose factor is annealed 0 -> λ_max (9), Adam 1e-4, batch permutation for the independent
pairs.

`train()` is a generator of per-step statistics. Everything random is a function of (seed, step, rank): the batch
order, the reparameterisation noise and the permutation. So a run resumed from its last checkpoint continues at the
same step with the same result. The batches come from the corpus' training split or, with `stream`, from identities
generated without end (stream.py: also a function of the step); the corpus' held-out identities validate either.
bf16 autocast is decided by a measured probe (precision.py) unless forced. Runs unchanged under
`torchrun --nproc-per-node N` (DistributedDataParallel: gloo on CPU, NCCL with CUDA); rank 0 writes checkpoints,
curves and the history.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections import deque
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
    # bfloat16 autocast: "auto" measures it against fp32 once (precision.py) and uses it only where it is faster
    # (AMX: about 2x; emulated on AVX2-only CPUs: several times slower); "on" / "off" (or True / False) force it.
    bf16: str = "auto"
    seed: int = 0
    val_every: int = 500
    ckpt_every: int = 500
    val_maps: int = 240
    # Identities held out of the training split for validation and model selection (the test split stays unseen:
    # `eval` reports on it). The checkpoint with the lowest validation RMSE is kept as best.safetensors.
    val_identities: int = 30
    # Train on identities generated without end (stream.py) instead of the corpus' training split; the corpus
    # still validates and selects the model, and lends its generator settings (size, misalign_px, align).
    stream: bool = False
    stream_seed: int | None = None  # generator seed of the stream (None: 1000 + the corpus seed; never a corpus seed)
    stream_reuse: int = 4  # uses of each generated map before its identity leaves
    stream_window: int = 16  # identities in training at once
    stream_workers: int = 1  # generator processes (0: generate in the training process)
    # torch threads (0: torch's default, less the stream's workers). On a loaded machine fewer threads than cores
    # run far faster (measured here with other jobs running: 0.19 s a step on 1 thread, 1.1 s on 2).
    threads: int = 0
    # With a linear path (ModelConfig.basis): keep its PCA maps fixed (the encoder's projection and the decoder's
    # identity-to-coefficient weights), so training adds to PCA-K and cannot drift from it; the conditions' share of
    # the coefficients, the convolutions and everything else train. Adam moves every weight by about lr a step
    # whatever its gradient, which walked the PCA path off its optimum (validation rose from step 250 on).
    freeze_basis: bool = True

    def __post_init__(self):
        from .precision import normalise_setting

        object.__setattr__(self, "bf16", normalise_setting(self.bf16))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def stream_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("stream", "stream_seed", "stream_reuse", "stream_window")}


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


def rmse_mm(model, batches, mask: np.ndarray) -> float:
    """RMSE (mm, inside the face mask) of reconstructing maps from their posterior means and true conditions.

    `batches` yields (maps (n, H, W) float32 mm, codes (n, E) float32, ages (n,) float32 years).
    """
    import torch

    net = model.module if hasattr(model, "module") else model
    net.eval()
    err, count = 0.0, 0
    m = torch.from_numpy(mask)
    with torch.no_grad():
        for maps, codes, ages in batches:
            x = torch.from_numpy(np.asarray(maps, np.float32))[:, None]
            mu, _ = net.encode(x)
            age_norm = torch.from_numpy(normalise_age(np.asarray(ages, np.float32)))
            y = net.decode(mu, torch.from_numpy(np.asarray(codes, np.float32)), age_norm)
            err += float(((y - x)[:, 0][:, m] ** 2).sum())
            count += int(m.sum()) * len(x)
    net.train()
    return math.sqrt(err / max(count, 1))


def validate(model, corpus, rows: np.ndarray, mask: np.ndarray, batch: int = 24) -> float:
    """Validation RMSE (mm, inside the face mask) on corpus rows (see `rmse_mm`)."""

    def batches():
        for k in range(0, len(rows), batch):
            idx = rows[k : k + batch]
            yield corpus.maps(idx), corpus.code[idx], corpus.age[idx]

    return rmse_mm(model, batches(), mask)


class CorpusBatches:
    """The batches of the corpus' training rows: a seeded permutation per epoch (`batch_indices`)."""

    def __init__(self, corpus, rows: np.ndarray, cfg: TrainConfig, world: int, rank: int):
        self.corpus, self.rows, self.cfg, self.world, self.rank = corpus, rows, cfg, world, rank

    def batch(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(maps (B, H, W) float32 mm, codes (B, E) float32, ages (B,) float32 years)."""
        rows = self.rows[batch_indices(step, len(self.rows), self.cfg.batch, self.world, self.rank, self.cfg.seed)]
        return self.corpus.maps(rows), self.corpus.code[rows], self.corpus.age[rows]

    def stats(self, steps: int, elapsed_s: float) -> dict:
        return {}

    def close(self) -> None:
        pass


def _stream_batches(corpus, cfg: TrainConfig, world: int, rank: int, face_model):
    from .stream import GeneratorSettings, IdentityStream, StreamBatches, StreamSchedule, stream_seed

    seed = stream_seed(corpus, cfg.stream_seed)
    settings = GeneratorSettings.of_corpus(corpus, seed, face_model)
    schedule = StreamSchedule(
        cfg.seed, cfg.batch, len(corpus.expression_names), cfg.stream_window, cfg.stream_reuse, world, rank
    )
    return StreamBatches(schedule, IdentityStream(settings, cfg.stream_workers)), settings


def _init_basis(net, corpus, train_rows, mask, seed: int) -> None:
    """The linear path from a PCA of (up to CORPUS_PCA_MAPS of) the training maps: the untrained SDVAE is PCA-K."""
    from .baselines import CORPUS_PCA_MAPS, corpus_pca
    from .net import init_from_pca

    k = net.config.basis
    if min(len(train_rows), CORPUS_PCA_MAPS) <= k:
        raise InputFileError(f"a {k}-map basis needs more than {k} training maps, the corpus has {len(train_rows)}")
    t = time.perf_counter()
    pca, n = corpus_pca(corpus, train_rows, k, mask, seed=seed)
    std = pca.singular_values_mm / math.sqrt(n - 1)
    init_from_pca(net, pca.mean_mm, pca.components, std, pca.mask if pca.mask is not None else mask)
    log.info("linear path: PCA-%d of %d training maps in %.1f s", k, n, time.perf_counter() - t)


def freeze_linear_path(net) -> None:
    """Zero the gradients of the linear path's PCA weights (the encoder's projection and the decoder's columns for
    z_id), so Adam never moves them (its update is 0 where the gradient has always been 0)."""
    latent = net.config.latent

    def identity_columns(grad):
        grad = grad.clone()
        grad[:, :latent] = 0
        return grad

    net.encoder.project.weight.register_hook(lambda grad: grad.new_zeros(grad.shape))
    net.decoder.coef.weight.register_hook(identity_columns)


def train(
    data, out, model_config: ModelConfig, cfg: TrainConfig, resume: bool = False, face_model: str | None = None
) -> Iterator[dict]:
    """Train on the corpus at `data` (or, with cfg.stream, on generated identities, validating on the corpus),
    writing to the run folder `out`; yields statistics every step. `face_model`: the generator's ICT-FaceKit."""
    import torch

    from ..corpus.store import Corpus
    from .precision import cpu_info, decide_bf16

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
    if len(train_rows) < cfg.batch and not cfg.stream:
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
        before = TrainConfig.from_dict(loaded.train_state.get("train", {})).stream_dict()
        if before != cfg.stream_dict():
            raise CheckpointError(
                f"{ckpt_path} was trained with the data settings {before}, not {cfg.stream_dict()}: resume "
                "with the same --stream flags or train into a new folder"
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
    mask = face_mask(corpus, train_rows if len(train_rows) else corpus.indices("train"))
    if model_config.basis and start == 0:
        _init_basis(net, corpus, train_rows, mask, cfg.seed)
    if model_config.basis and cfg.freeze_basis:
        freeze_linear_path(net)
    val_rows = np.sort(val_rows)[: cfg.val_maps] if len(val_rows) else np.sort(train_rows)[: cfg.val_maps]
    best = min((h["val_rmse_mm"] for h in history if "val_rmse_mm" in h), default=math.inf)
    threads_before = torch.get_num_threads()
    threads = cfg.threads or max(1, threads_before - (cfg.stream_workers if cfg.stream else 0))
    precision = decide_bf16(cfg.bf16, device.type)
    data_info: dict = {"source": "corpus", "train_maps": int(len(train_rows))}
    if cfg.stream:
        source, settings = _stream_batches(corpus, cfg, world, rank, face_model)
        data_info = {"source": "stream", **dataclasses.asdict(settings)}
        log.info("training on a stream of generated identities (seed %d)", settings.seed)
    else:
        source = CorpusBatches(corpus, train_rows, cfg, world, rank)
    run_info = {"bf16": precision.to_dict(), "cpu": cpu_info().to_dict(), "data_source": data_info, "threads": threads}
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        np.save(out / "face_mask.npy", mask)
        atomic_write_text(
            out / "config.json",
            json.dumps(
                {
                    "model": model_config.to_dict(),
                    "train": cfg.to_dict(),
                    "data": str(data),
                    "world_size": world,
                    **run_info,
                },
                indent=2,
            ),
        )
    t0 = time.perf_counter()
    # The maps of the last batches, for the training RMSE beside the validation RMSE (the generalisation gap).
    recent: deque = deque(maxlen=max(1, math.ceil(cfg.val_maps / cfg.batch)))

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
            run_info,
        )

    def save_best(at_step: int, val: float) -> None:
        state = {"step": at_step, "val_rmse_mm": val, "samples": at_step * cfg.batch * world, "train": cfg.to_dict()}
        state.update(world_size=world, elapsed_s=elapsed0 + time.perf_counter() - t0, **run_info)
        checkpoint.save(out / checkpoint.BEST_FILE, net, train_state=state, meta=_meta(corpus, data))

    def validation(row: dict) -> None:
        row["val_rmse_mm"] = validate(model, corpus, val_rows, mask)
        if recent:
            row["train_rmse_mm"] = rmse_mm(model, list(recent), mask)
            row["gap_mm"] = row["val_rmse_mm"] - row["train_rmse_mm"]

    net.train()
    step = start
    torch.set_num_threads(threads)
    if model_config.basis and start == 0 and rank == 0:
        # The untrained model is PCA-K: its validation figure is the one training must beat, and it stays a
        # candidate for the best checkpoint (a run that never beats PCA ships PCA, not something worse).
        row = {"step": 0, "samples": 0, "elapsed_s": elapsed0}
        validation(row)
        history.append(row)
        best = row["val_rmse_mm"]
        save_best(0, best)
    try:
        for step in range(start, cfg.steps):
            elapsed = elapsed0 + time.perf_counter() - t0
            if cfg.minutes and elapsed > cfg.minutes * 60:
                break
            maps_np, codes_np, ages_np = source.batch(step)
            recent.append((maps_np.astype(np.float16), codes_np, ages_np))
            maps = torch.from_numpy(maps_np).float()[:, None].to(device)
            codes = torch.from_numpy(np.asarray(codes_np, np.float32)).to(device)
            ages = torch.from_numpy(normalise_age(ages_np.astype(np.float32))).to(device)
            gen = torch.Generator(device="cpu").manual_seed(
                int(np.random.SeedSequence([cfg.seed, step, rank]).generate_state(1)[0])
            )
            if device.type != "cpu":
                gen = torch.Generator(device=device).manual_seed(int(gen.initial_seed()))
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision.enabled):
                loss, stats = losses(model, maps, codes, ages, step, cfg, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            row = {k: float(v) for k, v in stats.items()}
            row.update(step=step + 1, samples=(step + 1) * cfg.batch * world, elapsed_s=elapsed)
            row.update(source.stats(step + 1, time.perf_counter() - t0))
            done = step + 1
            if rank == 0 and (done % cfg.val_every == 0 or done == cfg.steps):
                validation(row)
            if rank == 0:
                history.append(row)
            if rank == 0 and row.get("val_rmse_mm", math.inf) < best:
                best = row["val_rmse_mm"]
                save_best(done, best)
            if rank == 0 and (done % cfg.ckpt_every == 0 or done == cfg.steps):
                save(done)
            yield row
        else:
            return
        # Stopped by the time budget: checkpoint where we are, with a validation figure.
        if rank == 0:
            if not (history and history[-1]["step"] == step and "val_rmse_mm" in history[-1]):
                now = time.perf_counter() - t0
                row = {"step": step, "samples": step * cfg.batch * world, "elapsed_s": elapsed0 + now}
                row.update(source.stats(step, now))
                validation(row)
                history.append(row)
                if row["val_rmse_mm"] < best:
                    save_best(step, row["val_rmse_mm"])
            save(step)
    finally:
        source.close()
        torch.set_num_threads(threads_before)


def _meta(corpus, data) -> dict:
    return {
        "code_names": list(corpus.code_names),
        "expression_names": list(corpus.expression_names),
        "data": str(data),
        "corpus_meta": corpus.meta,
    }


def _save(
    out: Path,
    net,
    opt,
    model_config,
    cfg,
    step: int,
    elapsed: float,
    history: list,
    world: int,
    meta: dict,
    run_info: dict,
) -> None:
    state = {
        "step": step,
        "elapsed_s": elapsed,
        "samples": step * cfg.batch * world,
        "train": cfg.to_dict(),
        "world_size": world,
        **run_info,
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
    curves = (("val_rmse_mm", "validation (held-out identities)"), ("train_rmse_mm", "training (last batches)"))
    for key, label in curves:
        pts = [(h["step"], h[key]) for h in history if key in h]
        if pts:
            axes[2].plot(*zip(*pts, strict=True), marker="o", ms=3, label=label)
    axes[2].set_title("RMSE (mm, face mask): the gap")
    if axes[2].lines:
        axes[2].legend()
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
