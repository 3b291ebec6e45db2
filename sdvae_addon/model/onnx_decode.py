"""Decode and encode detail maps with onnxruntime alone: export the SDVAE's decoder or encoder to ONNX (needs torch),
then run it in Blender without torch (`OrtDecoder`, `OrtEncoder` import only numpy and onnxruntime).

An exported file is self-describing: the model configuration travels as JSON in the ONNX model's own metadata
(`ModelProto.metadata_props`, read back with `session.get_modelmeta().custom_metadata_map`), next to the format name
and the exported part. Shapes: B batch, Z identity latent, E expression coefficients, H = W = the map size.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import CheckpointError, MissingDependencyError, ShapeError
from ..paths import atomic_path

log = logging.getLogger(__name__)

FORMAT = "sdvae-onnx"
FORMAT_VERSION = "1"
DECODER_INPUTS = ("z_id", "expression", "age_norm")
DECODER_OUTPUTS = ("map_mm",)
ENCODER_INPUTS = ("map_mm",)
ENCODER_OUTPUTS = ("mu", "logvar")
PARTS = {"decoder": (DECODER_INPUTS, DECODER_OUTPUTS), "encoder": (ENCODER_INPUTS, ENCODER_OUTPUTS)}


# --- export (torch) ---------------------------------------------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _length_delimited(field: int, data: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(data)) + data


def metadata_props_bytes(props: dict[str, str]) -> bytes:
    """Serialised `ModelProto.metadata_props` entries (field 14; StringStringEntryProto key = 1, value = 2).

    Protobuf merges concatenated messages and appends repeated fields, so appending these bytes to a serialised
    ModelProto adds metadata without the `onnx` package.
    """
    return b"".join(
        _length_delimited(14, _length_delimited(1, k.encode()) + _length_delimited(2, v.encode()))
        for k, v in props.items()
    )


@contextlib.contextmanager
def _without_onnx_package():
    """Let the TorchScript exporter run without the `onnx` package.

    torch's `dynamo=False` exporter imports `onnx` only to insert onnx-script custom functions into the model; with
    no custom opsets (ours) that step returns the bytes unchanged, so it is skipped when `onnx` is missing.
    """
    try:
        import onnx  # noqa: F401
    except ImportError:
        pass
    else:
        yield
        return
    try:
        from torch.onnx._internal.torchscript_exporter import onnx_proto_utils
    except ImportError:
        raise MissingDependencyError(
            "this torch version cannot export ONNX without the onnx package: pip install onnx"
        ) from None
    original = getattr(onnx_proto_utils, "_add_onnxscript_fn", None)
    if original is None:
        raise MissingDependencyError("this torch version cannot export ONNX without the onnx package: pip install onnx")

    def passthrough(model_bytes, custom_opsets):
        if custom_opsets:
            return original(model_bytes, custom_opsets)
        return model_bytes

    onnx_proto_utils._add_onnxscript_fn = passthrough
    try:
        yield
    finally:
        onnx_proto_utils._add_onnxscript_fn = original


def export_onnx(
    model,
    path: str | os.PathLike,
    part: str = "decoder",
    opset: int = 17,
    metadata: dict[str, str] | None = None,
    half_basis: bool = True,
) -> Path:
    """Write `model.decoder` or `model.encoder` (an SDVAE) as float32 ONNX with a dynamic batch axis, atomically.

    decoder: z_id (B, Z), expression (B, E), age_norm (B,) float32 -> map_mm (B, 1, H, W) float32 mm.
    encoder: map_mm (B, 1, H, W) float32 mm -> mu (B, Z), logvar (B, Z).
    The caller's model is not changed (a float32 copy in eval mode is exported).

    `half_basis`: the linear path's basis (K maps of H × W, 80 % of a basis model's bytes) is stored in float16 and
    cast to float32 in the graph, as the half-precision checkpoint stores it; the computation stays float32.
    Constant folding is then left to onnxruntime's session (it would fold the cast back into float32 bytes).
    """
    import copy

    import torch

    if part not in PARTS:
        raise ShapeError(f"part must be one of {sorted(PARTS)}, got {part!r}")
    cfg = model.config
    module = copy.deepcopy(getattr(model, part)).cpu().float().eval()
    if hasattr(module, "freeze_refine"):  # the output stage's per-texel weights as a constant of the graph
        module.freeze_refine()
    half = bool(half_basis) and getattr(module, "basis", None) is not None
    if half:  # (re-registered persistent: the encoder's tied copy is not, and would be traced as a folded constant)
        basis = module.basis.half()
        del module.basis
        module.register_buffer("basis", basis)
    inputs, outputs = PARTS[part]
    b = 2  # a batch of 2 when tracing, so nothing specialises on B = 1
    if part == "decoder":
        args = (torch.zeros(b, cfg.latent), torch.zeros(b, cfg.expressions), torch.zeros(b))
    else:
        args = (torch.zeros(b, 1, cfg.size, cfg.size),)
    buf = io.BytesIO()
    with warnings.catch_warnings(), _without_onnx_package(), torch.no_grad():
        # The TorchScript exporter is deprecated in favour of dynamo (which needs onnxscript): silence that here.
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # InstanceNorm2d without running statistics normalises by the input's statistics in eval mode too, which is
        # what the exporter's "train=True" instance_norm means: the warning does not apply.
        warnings.filterwarnings("ignore", message=".*'instance_norm' is set to train=True", category=UserWarning)
        torch.onnx.export(
            module,
            args,
            buf,
            dynamo=False,
            opset_version=opset,
            input_names=list(inputs),
            output_names=list(outputs),
            dynamic_axes={name: {0: "B"} for name in inputs + outputs},
            do_constant_folding=not half,
        )
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "part": part,
        "config": json.dumps(cfg.to_dict()),
        "opset": str(opset),
        "torch": torch.__version__,
        **(metadata or {}),
    }
    path = Path(path)
    with atomic_path(path, suffix=".onnx") as tmp:
        Path(tmp).write_bytes(buf.getvalue() + metadata_props_bytes(meta))
    log.debug("exported the %s to %s (%d bytes)", part, path, path.stat().st_size)
    return path


# --- inference (numpy + onnxruntime, never torch) -----------------------------------------------------------------


def _import_onnxruntime():
    try:
        import onnxruntime
    except ImportError:
        raise MissingDependencyError(
            "onnxruntime is not installed: pip install onnxruntime (into Blender's Python; an extension build that "
            "bundles the onnxruntime wheel needs nothing more)"
        ) from None
    return onnxruntime


def session_options(threads: int | None = None, allow_spinning: bool | None = None, ort=None):
    """CPU session options: all graph optimisations, sequential execution, `threads` intra-op threads (None: all
    cores), and intra-op spin-waiting on or off (None: onnxruntime's default, on)."""
    ort = ort or _import_onnxruntime()
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(threads) if threads else (os.cpu_count() or 1)
    so.inter_op_num_threads = 1
    if allow_spinning is not None:
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return so


def _as_float32(name: str, x: Any, rank: int, trailing: tuple[int, ...], what: str) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise ShapeError(f"{name} must be a numpy array ({what}), got {type(x).__name__}")
    if x.dtype != np.float32:
        raise ShapeError(f"{name} must be float32 ({what}), got {x.dtype}: pass np.asarray({name}, np.float32)")
    if x.ndim != rank:
        raise ShapeError(f"{name} must have {rank} dimension{'s' * (rank != 1)} ({what}), got shape {x.shape}")
    if x.shape[1:] != trailing:
        raise ShapeError(f"{name} must have shape {what}, got {x.shape}")
    if x.shape[0] < 1:
        raise ShapeError(f"{name} is empty (batch 0): pass at least one row")
    if not np.isfinite(x).all():
        raise ShapeError(f"{name} holds NaN or infinite values")
    return np.ascontiguousarray(x)


class _OrtModel:
    part = ""

    def __init__(self, path: str | os.PathLike, threads: int | None = None, *, allow_spinning: bool | None = None):
        ort = _import_onnxruntime()
        self.path = Path(path)
        if not self.path.is_file():
            raise CheckpointError(
                f"ONNX {self.part} not found at {self.path}: export it with "
                f"sdvae_addon.model.onnx_decode.export_onnx(model, path, part={self.part!r})"
            )
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        try:
            self.session = ort.InferenceSession(
                str(self.path),
                session_options(self.threads, allow_spinning, ort),
                providers=["CPUExecutionProvider"],
            )
            meta = dict(self.session.get_modelmeta().custom_metadata_map)
        except Exception as e:  # onnxruntime raises its own InvalidProtobuf / Fail / InvalidGraph
            raise CheckpointError(
                f"{self.path} is not a readable ONNX model ({type(e).__name__}: {str(e).strip()[:200]}); it is "
                f"truncated or corrupt: re-export it with export_onnx(model, path, part={self.part!r})"
            ) from None
        if meta.get("format") != FORMAT:
            raise CheckpointError(
                f"{self.path} is an ONNX model but not an SDVAE export (no '{FORMAT}' metadata): "
                f"re-export it with export_onnx(model, path, part={self.part!r})"
            )
        if meta.get("part") != self.part:
            raise CheckpointError(
                f"{self.path} holds the SDVAE's {meta.get('part')!r}, not its {self.part}: "
                f"open it with the matching class or re-export with part={self.part!r}"
            )
        try:
            self.config: dict = json.loads(meta["config"])  # ModelConfig.to_dict(); ModelConfig itself needs torch
            self.size = int(self.config["size"])
            self.latent = int(self.config["latent"])
            self.expressions = int(self.config["expressions"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{self.path}: its configuration cannot be read ({e}); re-export it") from None
        self.metadata = meta
        inputs, outputs = PARTS[self.part]
        got_in = tuple(i.name for i in self.session.get_inputs())
        got_out = tuple(o.name for o in self.session.get_outputs())
        if got_in != inputs or got_out != outputs:
            raise CheckpointError(
                f"{self.path}: inputs {got_in} and outputs {got_out}, expected {inputs} and "
                f"{outputs}: re-export it with this version"
            )

    def _run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(None, feed)


class OrtDecoder(_OrtModel):
    """The exported decoder G_f on onnxruntime's CPU provider: codes -> detail maps in mm, without torch."""

    part = "decoder"

    def decode(self, z_id: np.ndarray, expression: np.ndarray, age_norm: np.ndarray) -> np.ndarray:
        """z_id (B, Z), expression (B, E), age_norm (B,) float32 (age in [-1, 1]: `normalise_age`)
        -> maps (B, H, W) float32 mm."""
        z_id = _as_float32("z_id", z_id, 2, (self.latent,), f"(B, {self.latent})")
        expression = _as_float32("expression", expression, 2, (self.expressions,), f"(B, {self.expressions})")
        age_norm = _as_float32("age_norm", age_norm, 1, (), "(B,)")
        batches = {len(z_id), len(expression), len(age_norm)}
        if len(batches) != 1:
            raise ShapeError(
                f"z_id, expression and age_norm must share the batch size, got {len(z_id)}, "
                f"{len(expression)} and {len(age_norm)}"
            )
        (map_mm,) = self._run({"z_id": z_id, "expression": expression, "age_norm": age_norm})
        return map_mm[:, 0]  # (B, H, W) mm


class Posterior(NamedTuple):
    mu: np.ndarray  # (B, Z) float32
    logvar: np.ndarray  # (B, Z) float32


class OrtEncoder(_OrtModel):
    """The exported encoder E on onnxruntime's CPU provider: detail maps in mm -> identity posterior, without torch."""

    part = "encoder"

    def encode(self, map_mm: np.ndarray) -> Posterior:
        """map_mm (B, H, W) or (B, 1, H, W) float32 mm -> Posterior(mu (B, Z), logvar (B, Z)) float32."""
        s = self.size
        if isinstance(map_mm, np.ndarray) and map_mm.ndim == 3:
            map_mm = map_mm[:, None]
        map_mm = _as_float32("map_mm", map_mm, 4, (1, s, s), f"(B, {s}, {s}) or (B, 1, {s}, {s})")
        mu, logvar = self._run({"map_mm": map_mm})
        return Posterior(mu, logvar)
