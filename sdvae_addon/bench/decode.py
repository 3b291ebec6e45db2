"""`bench decode`: ms per 256² map at batch 1 for the decoder on torch (float32, bf16 autocast) and onnxruntime,
its FLOPs, and each path's share of a matrix-multiply peak measured in the same run; the CPU's features and the
measured bf16 decision (bf16 is timed once only where it is emulated: a decode takes seconds there); and the
decoder's cost at wider fine stages (the capacity knob `--fine-channels`)."""

from __future__ import annotations

import contextlib
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TARGET_MS = 10
MATMUL_N = 2048
MATMUL_N_EMULATED = 512  # bf16 matmul size where bf16 is emulated (2048³ would take tens of seconds)
FINE_CHANNELS = (None, 16, 24)  # decoder widths of the 128² and 256² stages compared (None: the default 16, 8)


def time_path(fn: Callable[[], object], repeat: int, warmup: int = 3) -> float:
    """Median wall time of `fn()` in ms over `repeat` calls, after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000.0)
    return statistics.median(times)


def _matmul_peaks(repeat: int, bf16_fast: bool) -> dict[str, float]:
    """GFLOP/s of an N×N float32 matmul in torch and numpy, and bfloat16 in torch (AMX/AVX-512 BF16 where present;
    a smaller N, timed once, where bf16 is emulated)."""
    import torch

    n, flop = MATMUL_N, 2.0 * MATMUL_N**3
    a, b = torch.randn(n, n), torch.randn(n, n)
    an, bn = a.numpy(), b.numpy()
    reps = max(3, repeat // 2)
    out = {
        "torch_fp32": flop / time_path(lambda: torch.mm(a, b), reps) / 1e6,
        "numpy_fp32": flop / time_path(lambda: an @ bn, reps) / 1e6,
    }
    m = n if bf16_fast else MATMUL_N_EMULATED
    a16, b16 = a[:m, :m].bfloat16(), b[:m, :m].bfloat16()
    ms = time_path(lambda: torch.mm(a16, b16), reps if bf16_fast else 1, warmup=3 if bf16_fast else 1)
    out["torch_bf16"] = 2.0 * m**3 / ms / 1e6
    return out


def _decoder_flops(decoder, args) -> int:
    """FLOPs of one forward pass (convolutions and matmuls, 2 per multiply-add; norms and activations not counted)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        decoder(*args)
    return int(counter.get_total_flops())


@contextlib.contextmanager
def _torch_threads(n: int):
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _model():
    from ..errors import CheckpointError
    from ..model import checkpoint
    from ..model.net import SDVAE, ModelConfig

    try:
        loaded = checkpoint.load("default")
        if loaded.config.size == 256:
            return loaded.model, f"default ({loaded.path})"
        log.info("the default checkpoint is %d²; benchmarking a random 256² model", loaded.config.size)
    except CheckpointError as e:
        log.info("no default checkpoint (%s); benchmarking a randomly initialised model", e)
    import torch

    torch.manual_seed(0)
    return SDVAE(ModelConfig()).eval(), "random (no checkpoint named 'default')"


def _entry(ms: float, gflop: float, peak: float, **extra) -> dict:
    gflops = gflop / (ms / 1000.0)
    return {"median_ms": round(ms, 2), "gflops": round(gflops, 1), "fraction_of_peak": round(gflops / peak, 4), **extra}


def _capacity(peak: float, repeat: int, threads: int, spinning: bool) -> dict[str, dict]:
    """Decoder GFLOP and onnxruntime ms at batch 1 for each width of the two finest stages, with the session options
    that decoded fastest (random weights: the time does not depend on them)."""
    import torch

    from ..model.net import SDVAE, ModelConfig
    from ..model.onnx_decode import OrtDecoder, export_onnx

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fine in FINE_CHANNELS:
            torch.manual_seed(0)
            cfg = ModelConfig() if fine is None else ModelConfig().with_fine_channels(fine)
            model = SDVAE(cfg).eval()
            rng = np.random.default_rng(0)
            z = rng.standard_normal((1, cfg.latent)).astype(np.float32)
            e = rng.uniform(0, 1, (1, cfg.expressions)).astype(np.float32)
            a = np.zeros(1, np.float32)
            gflop = _decoder_flops(model.decoder, tuple(torch.from_numpy(x) for x in (z, e, a))) / 1e9
            ort = OrtDecoder(
                export_onnx(model, Path(tmp) / f"fine{fine}.onnx"), threads=threads, allow_spinning=spinning
            )
            ms = time_path(lambda o=ort, z=z, e=e, a=a: o.decode(z, e, a), max(repeat, 10))
            key = "default" if fine is None else f"fine_channels={fine}"
            out[key] = _entry(
                ms,
                gflop,
                peak,
                gflop_per_map=round(gflop, 3),
                decoder_mparams=round(model.parameter_count("decoder") / 1e6, 2),
                decoder_widths=list(cfg.decoder_widths),
            )
            del ort
    return out


def _key(threads: int, spinning: bool) -> str:
    return f"threads={threads},spinning={int(spinning)}"


def run(repeat: int = 20) -> dict:
    import torch

    from ..model.onnx_decode import OrtDecoder, export_onnx
    from ..model.precision import cpu_info, decide_bf16

    threads = os.cpu_count() or 1
    model, which = _model()
    cfg = model.config
    rng = np.random.default_rng(0)
    z = rng.standard_normal((1, cfg.latent)).astype(np.float32)
    e = rng.uniform(0, 1, (1, cfg.expressions)).astype(np.float32)
    a = np.zeros(1, np.float32)
    args = tuple(torch.from_numpy(x) for x in (z, e, a))
    decoder = model.decoder.float().eval()
    gflop = _decoder_flops(decoder, args) / 1e9
    paths: dict[str, dict] = {}
    with _torch_threads(threads):
        bf16 = decide_bf16("auto")
    with _torch_threads(threads), torch.no_grad():
        peaks = _matmul_peaks(repeat, bf16.enabled)
        peak = max(peaks["torch_fp32"], peaks["numpy_fp32"])
        paths["torch_fp32"] = _entry(time_path(lambda: decoder(*args), repeat), gflop, peak)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            if bf16.enabled:
                ms = time_path(lambda: decoder(*args), repeat)
            else:  # emulated: one call after one warm-up says enough
                ms = time_path(lambda: decoder(*args), 1, warmup=1)
        paths["torch_bf16"] = _entry(
            ms,
            gflop,
            peak,
            fraction_of_bf16_peak=round(gflop / (ms / 1000.0) / peaks["torch_bf16"], 4),
            used_by_auto=bf16.enabled,
            **({} if bf16.enabled else {"note": "bf16 is emulated or slower here: timed once; auto uses fp32"}),
        )
    sweep = {}
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = export_onnx(model, Path(tmp) / "decoder.onnx")
        ort = OrtDecoder(onnx_path, threads=threads)
        reference = decoder(*args).detach().numpy()[:, 0]
        max_diff_mm = float(np.abs(ort.decode(z, e, a) - reference).max())
        paths["onnxruntime"] = _entry(
            time_path(lambda: ort.decode(z, e, a), repeat), gflop, peak, max_abs_diff_vs_torch_mm=max_diff_mm
        )
        # Session options that matter on few cores: intra-op threads and spin-waiting (execution is sequential).
        for n in sorted({1, 2, threads}):
            for spin in (True, False):
                dec = OrtDecoder(onnx_path, threads=n, allow_spinning=spin)
                sweep[_key(n, spin)] = round(time_path(lambda d=dec: d.decode(z, e, a), repeat), 2)
        del ort, dec
    best = min(sweep, key=sweep.get)
    paths["onnxruntime_best"] = _entry(sweep[best], gflop, peak, options=best)
    best_options = next((n, bool(spin)) for n in sorted({1, 2, threads}) for spin in (1, 0) if best == _key(n, spin))
    ort_ms = paths["onnxruntime"]["median_ms"]
    return {
        "checkpoint": which,
        "size": cfg.size,
        "latent": cfg.latent,
        "batch": 1,
        "cpu": cpu_info().to_dict(),
        "bf16_auto": bf16.to_dict(),
        "gflop_per_map": round(gflop, 3),
        "matmul_peak_gflops": round(peak, 1),
        "matmul_gflops": {k: round(v, 1) for k, v in peaks.items()}
        | {"n": MATMUL_N, "n_bf16": MATMUL_N if bf16.enabled else MATMUL_N_EMULATED},
        "paths": paths,
        "onnxruntime_options_ms": sweep,
        "decoder_capacity_onnxruntime": _capacity(peak, repeat, *best_options),
        "threads": threads,
        "target_ms": TARGET_MS,
        # The target as a share of this run's peak: on a slower CPU, 10 ms may be out of reach at the same share.
        "target_fraction_of_peak": round(gflop / (TARGET_MS / 1000.0) / peak, 4),
        "meets_target": ort_ms <= TARGET_MS,
    }
