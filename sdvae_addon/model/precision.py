"""Which precision to compute in: the CPU's features, a measured bf16-against-fp32 probe (once per process) and
the auto / on / off decision that training and the benchmarks take from it.

bfloat16 autocast is twice as fast as float32 where the CPU has it in hardware (AMX, AVX-512 BF16) and up to a
hundred times slower where oneDNN emulates it (AVX2-only CPUs): flags alone do not say which, a timing does.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import platform
import statistics
import time
from pathlib import Path

log = logging.getLogger(__name__)

BF16_SETTINGS = ("auto", "on", "off")
RELEVANT_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
# auto turns bf16 on only where it is clearly faster (a 10 % margin against timing noise on a shared machine).
MIN_SPEEDUP = 1.1


@dataclasses.dataclass(frozen=True)
class CpuInfo:
    model: str  # e.g. "AMD EPYC 7B13" ("" where unknown)
    flags: dict[str, bool]  # RELEVANT_FLAGS from /proc/cpuinfo; empty where the OS does not list them
    torch_capability: str  # torch.backends.cpu.get_cpu_capability(): "AVX2", "AVX512", "DEFAULT", ...
    machine: str  # platform.machine()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Bf16Probe:
    """Median ms of one convolution's forward and backward pass (a training step's typical layer)."""

    fp32_ms: float
    bf16_ms: float
    shape: tuple[int, ...]  # the probe's input (B, C, H, W)

    @property
    def speedup(self) -> float:
        """fp32 time over bf16 time: > 1 where bf16 is faster."""
        return self.fp32_ms / self.bf16_ms if self.bf16_ms > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "fp32_ms": round(self.fp32_ms, 3),
            "bf16_ms": round(self.bf16_ms, 3),
            "speedup": round(self.speedup, 3),
            "shape": list(self.shape),
        }


@dataclasses.dataclass(frozen=True)
class Bf16Decision:
    setting: str  # "auto", "on" or "off" as asked
    enabled: bool  # what the run does
    reason: str
    probe: Bf16Probe | None  # the timing behind an "auto" decision on the CPU

    def to_dict(self) -> dict:
        d = {"setting": self.setting, "enabled": self.enabled, "reason": self.reason}
        if self.probe is not None:
            d["probe"] = self.probe.to_dict()
        return d


def _cpuinfo_text() -> str:
    try:
        return Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""


def parse_cpuinfo(text: str) -> tuple[str, dict[str, bool]]:
    """(model name, RELEVANT_FLAGS present) from the text of /proc/cpuinfo (first processor)."""
    model, flags = "", None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "Features") and flags is None:  # x86 / ARM
            flags = set(value.split())
    if flags is None:
        return model, {}
    return model, {f: f in flags for f in RELEVANT_FLAGS}


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    import torch

    model, flags = parse_cpuinfo(_cpuinfo_text())
    try:
        capability = str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):
        capability = "unknown"
    return CpuInfo(model or platform.processor(), flags, capability, platform.machine())


def _time_ms(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1000.0)
    return out


@functools.lru_cache(maxsize=4)
def probe_bf16(device_type: str = "cpu") -> Bf16Probe:
    """Time a 3×3 convolution (forward + backward, 32 channels as in the decoder) in fp32 and under bf16 autocast.

    Interleaved rounds, so that load from other processes hits both alike; when bf16 is more than 3× slower
    after one round (emulated) the probe stops there: it never costs more than about a second.
    """
    import torch

    shape = (2, 32, 32, 32)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(shape, generator=gen).to(device_type)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1).to(device_type)

    def step(bf16: bool):
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            y = conv(x)
        y.float().square().mean().backward()
        if device_type == "cuda":
            torch.cuda.synchronize()

    step(False)
    step(True)  # warm-up: primitive creation
    fp32, bf16 = [], []
    for round_ in range(3):
        fp32 += _time_ms(lambda: step(False), 2)
        bf16 += _time_ms(lambda: step(True), 1 if round_ == 0 else 2)
        if round_ == 0 and min(bf16) > 3 * statistics.median(fp32):
            break
    return Bf16Probe(statistics.median(fp32), statistics.median(bf16), shape)


def decide_bf16(setting: str | bool, device_type: str = "cpu") -> Bf16Decision:
    """Resolve "auto" / "on" / "off" (or a bool: on / off) for a device type ("cpu", "cuda")."""
    setting = normalise_setting(setting)
    if setting == "on":
        return Bf16Decision(setting, True, "asked for (--bf16 on)", None)
    if setting == "off":
        return Bf16Decision(setting, False, "asked for (--bf16 off)", None)
    if device_type == "cuda":
        import torch

        ok = bool(torch.cuda.is_bf16_supported())
        return Bf16Decision(setting, ok, f"CUDA device {'supports' if ok else 'lacks'} bf16", None)
    probe = probe_bf16(device_type)
    enabled = probe.speedup >= MIN_SPEEDUP
    info = cpu_info()
    native = [f for f in ("amx_bf16", "avx512_bf16") if info.flags.get(f)]
    reason = (
        f"measured: a conv step takes {probe.bf16_ms:.2f} ms in bf16 against {probe.fp32_ms:.2f} ms in fp32 "
        f"({probe.speedup:.2f}x) on {info.model or info.machine} (torch {info.torch_capability}"
        f"{', ' + ', '.join(native) if native else ', no native bf16 flags'})"
    )
    if not enabled:
        reason += f": bf16 is not {MIN_SPEEDUP}x faster here (emulated or no gain), computing in fp32"
    log.info("bf16 auto: %s", reason)
    return Bf16Decision(setting, enabled, reason, probe)


def normalise_setting(setting: str | bool) -> str:
    if setting is True:
        return "on"
    if setting is False:
        return "off"
    if setting not in BF16_SETTINGS:
        from ..errors import ShapeError

        raise ShapeError(f"bf16 must be one of {', '.join(BF16_SETTINGS)}, got {setting!r}")
    return str(setting)
