"""Self-describing, pickle-free checkpoints: weights (and optionally the optimizer and the latent prior) in
safetensors, the model configuration and training state as JSON metadata, so a model is rebuilt from the file alone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CheckpointError, SdvaeError
from ..paths import atomic_path

FORMAT = "sdvae-checkpoint"
FORMAT_VERSION = "2"  # 2: `half` files store the QUANTIZED tensors as int8 rows
CHECKPOINT_FILE = "checkpoint.safetensors"  # a run's latest state (resume from it)
BEST_FILE = "best.safetensors"  # a run's best validation checkpoint (what a run folder means elsewhere)
PACKAGE_CHECKPOINTS = Path(__file__).resolve().parent.parent / "checkpoints"
CONTENT_HASH = "content_sha256"  # metadata key: SHA-256 of the tensors and the other metadata, set on save
_FLOAT_DTYPES = {"F16": "<f2", "F32": "<f4", "F64": "<f8", "BF16": None}  # safetensors dtype -> numpy (None: bf16)
# Shipped (`half`) checkpoints store these tensors as int8 rows (`quantize_rows`): the linear path's basis is 68 % of
# a float16 basis checkpoint's bytes. Their scales sit beside them under SCALE_PREFIX + name.
QUANTIZED = ("decoder.basis",)
FULL_PRECISION = ("decoder.refine_weights",)  # kept float32 in `half` files: 7 k numbers a map's every texel reads
SCALE_PREFIX = "q8scale."


def quantize_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int8 values and float16 power-of-two scales, one per row (last axis) of `a`: q · scale has at most 7
    significant bits, so every dequantised value is exactly a float16 (the ONNX files' float16 basis equals the
    torch model's). Relative RMS error about 1 % of a row's values."""
    a = np.asarray(a, np.float32)
    peak = np.abs(a).max(axis=-1, keepdims=True)
    exponent = np.ceil(np.log2(np.maximum(peak, 2.0**-30) / 127.0))
    scale = np.exp2(np.clip(exponent, -24, 15)).astype(np.float32)
    q = np.clip(np.rint(a / scale), -127, 127).astype(np.int8)
    return q, scale.astype(np.float16)


def dequantize_rows(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """float32 values of `quantize_rows`' (int8, float16 scale) pair."""
    return np.asarray(q, np.float32) * np.asarray(scale, np.float32)


@dataclasses.dataclass
class Loaded:
    model: Any  # SDVAE, in eval mode
    config: Any  # ModelConfig
    train_state: dict
    meta: dict
    prior: Any | None  # GaussianMixturePrior
    optimizer_state: dict | None
    path: Path


def resolve(name_or_path: str | os.PathLike) -> Path:
    """A checkpoint file from a name shipped with the package ("default"), a file, or a run folder."""
    p = Path(name_or_path).expanduser()
    if p.is_dir():
        p = p / BEST_FILE if (p / BEST_FILE).is_file() else p / CHECKPOINT_FILE
    elif not p.exists() and not p.suffix:
        shipped = PACKAGE_CHECKPOINTS / f"{name_or_path}.safetensors"
        if shipped.exists():
            return shipped
        names = (
            sorted(q.stem for q in PACKAGE_CHECKPOINTS.glob("*.safetensors") if "." not in q.stem)  # not NAME.edit
            if PACKAGE_CHECKPOINTS.is_dir()
            else []
        )
        raise CheckpointError(
            f"no checkpoint named {str(name_or_path)!r} (shipped: {', '.join(names) or 'none'}); "
            "pass a .safetensors file or a training run folder"
        )
    if not p.is_file():
        raise CheckpointError(
            f"checkpoint not found at {p}: pass a .safetensors file, a run folder holding "
            f"{CHECKPOINT_FILE}, or a shipped name such as 'default'"
        )
    return p


def save(
    path: str | os.PathLike,
    model,
    *,
    optimizer=None,
    train_state: dict | None = None,
    prior=None,
    meta: dict | None = None,
    half: bool = False,
) -> Path:
    """Write a checkpoint atomically. `half` stores floating weights as float16 (but `FULL_PRECISION`) and the
    `QUANTIZED` tensors as int8 rows (shipping; not for resuming)."""
    import torch
    from safetensors.torch import save as serialize
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if half and k in QUANTIZED:
            q, scale = quantize_rows(v.float().numpy())
            tensors[f"model.{k}"] = torch.from_numpy(q)
            tensors[f"{SCALE_PREFIX}model.{k}"] = torch.from_numpy(scale)
            continue
        halve = half and v.is_floating_point() and k not in FULL_PRECISION
        tensors[f"model.{k}"] = (v.half() if halve else v).contiguous()
    opt_meta = None
    if optimizer is not None:
        sd = optimizer.state_dict()
        for pid, st in sd["state"].items():
            for k, v in st.items():
                t = v if isinstance(v, torch.Tensor) else torch.tensor(v)
                tensors[f"opt.{pid}.{k}"] = t.detach().cpu().contiguous()
        opt_meta = sd["param_groups"]
    if prior is not None:
        for k, v in prior.to_tensors().items():
            tensors[k] = torch.from_numpy(np.ascontiguousarray(v))
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(model.config.to_dict()),
        "train_state": json.dumps(train_state or {}),
        "meta": json.dumps(meta or {}),
    }
    if opt_meta is not None:
        metadata["optimizer_param_groups"] = json.dumps(opt_meta)
    # The tensor bytes do not depend on the metadata, so the hash of a first serialisation is the final file's.
    metadata[CONTENT_HASH] = content_sha256(serialize(tensors, metadata=metadata))
    path = Path(path)
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def _layout(data: bytes) -> tuple[dict, dict, int]:
    """(tensor entries, metadata, offset of the data buffer) of safetensors bytes."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    if not isinstance(header, dict):
        raise ValueError("the header is not a JSON object")
    meta = header.pop("__metadata__", None) or {}
    return header, meta, 8 + n


def content_sha256(data: bytes) -> str:
    """SHA-256 over the metadata (but the hash itself) and every tensor's name, dtype, shape and bytes (sorted by
    name) of safetensors `data`: a flipped configuration value is caught like a flipped weight."""
    header, meta, start = _layout(data)
    h = hashlib.sha256()
    h.update(json.dumps({k: v for k, v in meta.items() if k != CONTENT_HASH}, sort_keys=True).encode())
    for name in sorted(header):
        e = header[name]
        a, b = e["data_offsets"]
        h.update(json.dumps([name, e["dtype"], e["shape"]]).encode())
        h.update(memoryview(data)[start + a : start + b])
    return h.hexdigest()


def verify(path: Path) -> None:
    """Refuse a checkpoint whose tensors were damaged after saving: they hold NaN or infinity (every checkpoint;
    said first, the more specific finding), or disagree with the stored content hash (checkpoints written since
    the hash was added)."""
    path = Path(path)
    try:
        data = path.read_bytes()
        header, meta, start = _layout(data)
        want = meta.get(CONTENT_HASH)
        got = content_sha256(data) if want is not None else None
        bad = {}
        for name in sorted(header):
            e = header[name]
            if e.get("dtype") not in _FLOAT_DTYPES:
                continue
            a, b = e["data_offsets"]
            raw = np.frombuffer(data, np.uint8, b - a, start + a)
            if e["dtype"] == "BF16":
                n = int(((raw.view("<u2") & 0x7F80) == 0x7F80).sum())  # exponent all ones: inf or NaN
            else:
                n = int((~np.isfinite(raw.view(_FLOAT_DTYPES[e["dtype"]]))).sum())
            if n:
                bad[name] = (n, (b - a) * 8 // _bits(e))
    except (OSError, KeyError, TypeError, ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"{path}: its tensor table cannot be read ({type(e).__name__}: {e}); the file is truncated or corrupt: "
            "copy it again or retrain"
        ) from None
    if bad:
        name, (n, total) = next(iter(bad.items()))
        raise CheckpointError(
            f"{path}: {len(bad)} tensor(s) hold NaN or infinite values ({name!r}: {n} of {total}): the file is "
            "damaged; copy it again, re-export it or retrain"
        )
    if got != want:
        raise CheckpointError(
            f"{path}: its tensors do not match the content hash stored when it was saved (sha256 {got[:12]}... "
            f"instead of {want[:12]}...): the file was damaged after it was written; copy it again or re-export it"
        )


def _bits(entry: dict) -> int:
    return {"F16": 16, "BF16": 16, "F32": 32, "F64": 64}[entry["dtype"]]


def load(name_or_path: str | os.PathLike, device: str = "cpu", with_optimizer: bool = False) -> Loaded:
    """Rebuild the model (and optionally the optimizer state) from a checkpoint, with clear errors."""
    import torch
    from safetensors import safe_open

    from .net import SDVAE, ModelConfig

    path = resolve(name_or_path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (OSError, ValueError, RuntimeError, Exception) as e:  # safetensors raises its own SafetensorError
        if isinstance(e, SdvaeError):
            raise
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(e).__name__}: {e}); it is truncated or "
            "corrupt: copy it again or retrain"
        ) from None
    verify(path)
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a safetensors file but not an SDVAE checkpoint (no '{FORMAT}' metadata)")
    if int(metadata.get("format_version", "1")) > int(FORMAT_VERSION):
        raise CheckpointError(f"{path} is a checkpoint from a newer version of the add-on: update the add-on")
    try:
        config = ModelConfig.from_dict(json.loads(metadata["config"]))
        train_state = json.loads(metadata.get("train_state", "{}"))
        meta = json.loads(metadata.get("meta", "{}"))
    except (KeyError, json.JSONDecodeError, TypeError, SdvaeError) as e:
        raise CheckpointError(f"{path}: its configuration cannot be read ({e}); the file is damaged") from None
    for name in [k for k in tensors if k.startswith(SCALE_PREFIX)]:  # int8 rows back to float32
        scale, key = tensors.pop(name), name[len(SCALE_PREFIX) :]
        if key not in tensors:
            raise CheckpointError(f"{path}: the scales {name!r} have no tensor {key!r}; the file is damaged")
        tensors[key] = torch.from_numpy(dequantize_rows(tensors[key].numpy(), scale.numpy()))
    model = SDVAE(config)
    want = model.state_dict()
    got = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    wrong = sorted(k for k in set(want) & set(got) if tuple(want[k].shape) != tuple(got[k].shape))
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path} does not match its own configuration (missing {missing[:3]}, unexpected {unexpected[:3]}, "
            f"wrong shapes {wrong[:3]}): it was written by another version or edited; retrain or re-export it"
        )
    model.load_state_dict({k: v.to(want[k].dtype) for k, v in got.items()})
    model.to(device).eval()
    prior = None
    if any(k.startswith("prior.") for k in tensors):
        from .prior import GaussianMixturePrior

        prior = GaussianMixturePrior.from_tensors({k: v.numpy() for k, v in tensors.items() if k.startswith("prior.")})
    opt_state = None
    if with_optimizer:
        if "optimizer_param_groups" not in metadata:
            raise CheckpointError(f"{path} holds no optimizer state (a shipped checkpoint?): cannot resume from it")
        state: dict[int, dict] = {}
        for k, v in tensors.items():
            if k.startswith("opt."):
                _, pid, name = k.split(".", 2)
                state.setdefault(int(pid), {})[name] = v
        opt_state = {"state": state, "param_groups": json.loads(metadata["optimizer_param_groups"])}
    return Loaded(model, config, train_state, meta, prior, opt_state, path)
