"""Decoding for interactive use (Blender, batch export): a checkpoint's decoder, encoder and prior behind one object
that runs on onnxruntime without torch when it can, on torch otherwise, with a cache of decoded maps.

    rt = load_runtime("default")                    # backend "onnxruntime" when it is importable
    z = rt.sample(seed=3)                           # (Z,) from the checkpoint's latent prior
    m = rt.decode(z, code, age_years=45.0)          # (H, W) float32 mm; the same inputs never decode twice
    g = rt.generate(z, code, age_years=70.0)        # a sampled identity's map: decoded at the reference state, edited
    e = rt.edit(scan_mm, z, code0, 45.0, code, 70.0)  # a residual edit: scan + G(z, target) - G(z, source)

The ONNX files live next to the checkpoint (`X.safetensors` -> `X.decoder.onnx`, `X.encoder.onnx`) and record the
checkpoint's SHA-256; missing or stale ones are exported with torch when torch is installed (into the user cache
when that folder is read-only). The
checkpoint's configuration, metadata and prior are read with safetensors' numpy API: no torch needed.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
from pathlib import Path

import numpy as np

from .errors import CheckpointError, MissingDependencyError, ShapeError
from .paths import sha256_file

log = logging.getLogger(__name__)

BACKENDS = ("auto", "onnxruntime", "torch")
EDIT_MODES = ("residual", "direct")


def residual_edit(source_map_mm, decoded_target_mm, decoded_source_mm) -> np.ndarray:
    """source + (G(z, target) - G(z, source)): a map keeps its own detail and gains the model's change.

    The difference is taken first, so at the source state (equal decodings) the result is the source itself,
    bit for bit. Shapes broadcast: (H, W) or (B, H, W), float32 mm."""
    x = np.asarray(source_map_mm, np.float32)
    change = np.asarray(decoded_target_mm, np.float32) - np.asarray(decoded_source_mm, np.float32)
    return (x + change).astype(np.float32, copy=False)


def normalise_age(age_years):
    """Age in years -> [-1, 1] over the trained range [16, 68] (linear; extrapolates outside), float32."""
    from .model import normalise_age as normalise

    return normalise(np.asarray(age_years, np.float32))


@dataclasses.dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint says about itself, read without torch."""

    path: Path
    config: dict  # ModelConfig.to_dict()
    meta: dict
    train_state: dict
    prior: object | None  # GaussianMixturePrior

    @property
    def latent(self) -> int:
        return int(self.config["latent"])

    @property
    def size(self) -> int:
        return int(self.config["size"])

    @property
    def expression_names(self) -> tuple[str, ...]:
        names = tuple(self.meta.get("code_names") or ())
        n = int(self.config["expressions"])
        return names if len(names) == n else tuple(f"e{k:02d}" for k in range(n))


def read_info(name_or_path) -> CheckpointInfo:
    """Configuration, metadata and latent prior of a checkpoint (a shipped name, a file or a run folder)."""
    from .model.checkpoint import FORMAT, resolve, verify

    path = resolve(name_or_path)
    try:
        from safetensors import safe_open
    except ImportError:
        raise MissingDependencyError(
            "safetensors is not installed: pip install safetensors (the extension zip bundles it)"
        ) from None
    try:
        with safe_open(str(path), framework="numpy") as f:
            metadata = f.metadata() or {}
            prior_tensors = {k: f.get_tensor(k) for k in f.keys() if k.startswith("prior.")}
    except Exception as e:  # safetensors raises its own SafetensorError
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(e).__name__}: {e}); it is truncated or corrupt: "
            "copy it again or retrain"
        ) from None
    verify(path)  # damaged tensor bytes behind an intact header (content hash, NaN/inf)
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a safetensors file but not an SDVAE checkpoint (no '{FORMAT}' metadata)")
    try:
        config = json.loads(metadata["config"])
        meta = json.loads(metadata.get("meta", "{}"))
        train_state = json.loads(metadata.get("train_state", "{}"))
    except (KeyError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: its configuration cannot be read ({e}); the file is damaged") from None
    prior = None
    if prior_tensors:
        from .model.prior import GaussianMixturePrior

        prior = GaussianMixturePrior.from_tensors(prior_tensors)
    return CheckpointInfo(path, config, meta, train_state, prior)


def onnx_path(checkpoint_path: Path, part: str) -> Path:
    p = Path(checkpoint_path)
    return p.with_name(f"{p.stem}.{part}.onnx")


def checkpoint_sha256(path: Path) -> str:
    """The fingerprint an exported ONNX file records of the checkpoint it came from (file mtimes do not survive
    zips and copies; this does)."""
    return sha256_file(path)


def export_metadata(path: Path) -> dict[str, str]:
    return {"checkpoint_sha256": checkpoint_sha256(Path(path))}


def _load_part(path: Path, part: str, sha: str, threads):
    """An Ort model for `path` if it exists and was exported from the checkpoint with this fingerprint, else None."""
    if not path.is_file():
        return None
    from .model.onnx_decode import OrtDecoder, OrtEncoder

    cls = OrtDecoder if part == "decoder" else OrtEncoder
    try:
        model = cls(path, threads=threads, allow_spinning=False)
    except CheckpointError as e:
        log.warning("ignoring %s: %s", path, e)
        return None
    return model if model.metadata.get("checkpoint_sha256") == sha else None


def load_onnx(info: CheckpointInfo, part: str, threads=None):
    """The checkpoint's ONNX `part` ("decoder" or "encoder") on onnxruntime: the file beside the checkpoint, or one
    in the user cache, when its recorded fingerprint matches; otherwise exported now with torch."""
    here = onnx_path(info.path, part)
    sha = checkpoint_sha256(info.path)
    from .paths import user_cache_dir

    cached = user_cache_dir() / "onnx" / f"{info.path.stem}-{sha[:16]}.{part}.onnx"
    for candidate in (here, cached):
        model = _load_part(candidate, part, sha, threads)
        if model is not None:
            return model
    try:
        import torch  # noqa: F401
    except ImportError:
        raise MissingDependencyError(
            f"{info.path} has no exported {part} ({here.name}) and torch is not installed to export it: run "
            f"`python -m sdvae_addon export` where torch is installed, or install torch (add-on preferences)"
        ) from None
    from .model import checkpoint
    from .model.onnx_decode import export_onnx

    model = checkpoint.load(info.path).model
    target = here if os.access(here.parent, os.W_OK) else cached
    target.parent.mkdir(parents=True, exist_ok=True)
    log.info("exporting the %s of %s to %s", part, info.path, target)
    export_onnx(model, target, part=part, metadata={"checkpoint_sha256": sha})
    return _load_part(target, part, sha, threads)


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


class DetailRuntime:
    """Decode and encode detail maps with one checkpoint; `backend` is "onnxruntime" or "torch"."""

    def __init__(self, info: CheckpointInfo, backend: str = "auto", threads: int | None = None, cache_size: int = 256):
        if backend not in BACKENDS:
            raise ShapeError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "auto":
            backend = "onnxruntime" if _have("onnxruntime") else "torch"
        self.info = info
        self.backend = backend
        self.threads = threads
        self._decoder = None
        self._encoder = None
        self._torch_model = None
        self._cache: collections.OrderedDict = collections.OrderedDict()
        self.cache_size = int(cache_size)
        self.decodes = 0  # decodes actually run (cache misses), for tests and benchmarks
        self._edit_head = False  # not looked for yet (`edit_head`)
        if backend == "onnxruntime":
            self._decoder = load_onnx(info, "decoder", threads)
        elif not _have("torch"):
            raise MissingDependencyError(
                "neither onnxruntime nor torch is installed: install the extension from its zip (it bundles "
                "onnxruntime) or pip install onnxruntime"
            )

    # -------------------------------------------------------------------------------------------------- properties
    @property
    def latent(self) -> int:
        return self.info.latent

    @property
    def size(self) -> int:
        return self.info.size

    @property
    def expression_names(self) -> tuple[str, ...]:
        return self.info.expression_names

    @property
    def prior(self):
        return self.info.prior

    def _torch(self):
        if self._torch_model is None:
            from .model import checkpoint

            self._torch_model = checkpoint.load(self.info.path).model
        return self._torch_model

    # ------------------------------------------------------------------------------------------------------ decode
    def _check(self, z, code, age) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = np.asarray(z, np.float32)
        code = np.asarray(code, np.float32)
        age = np.asarray(age, np.float32)
        if z.shape[-1] != self.latent:
            raise ShapeError(f"identity codes must have {self.latent} entries, got shape {z.shape}")
        if code.shape[-1] != len(self.expression_names):
            raise ShapeError(f"expression codes must have {len(self.expression_names)} entries, got {code.shape}")
        if not (np.isfinite(z).all() and np.isfinite(code).all() and np.isfinite(age).all()):
            raise ShapeError("identity, expression and age must be finite numbers")
        return z, code, age

    def decode_batch(self, z, code, age_years) -> np.ndarray:
        """z (B, Z), code (B, E), age_years (B,) -> (B, H, W) float32 mm (no cache)."""
        z, code, age = self._check(z, code, age_years)
        z, code = np.atleast_2d(z), np.atleast_2d(code)
        age = np.broadcast_to(age, (len(z),))
        self.decodes += len(z)
        if self._decoder is not None:
            return self._decoder.decode(
                np.ascontiguousarray(z), np.ascontiguousarray(code), np.ascontiguousarray(normalise_age(age))
            )
        import torch

        with torch.no_grad():
            out = self._torch().decode(
                torch.from_numpy(np.ascontiguousarray(z)),
                torch.from_numpy(np.ascontiguousarray(code)),
                torch.from_numpy(np.ascontiguousarray(normalise_age(age))),
            )
        return out[:, 0].numpy()

    def decode(self, z, code, age_years: float) -> np.ndarray:
        """(Z,), (E,), age in years -> (H, W) float32 mm, from the cache when these exact inputs were decoded."""
        z, code, age = self._check(z, code, age_years)
        key = (z.tobytes(), code.tobytes(), float(age))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        out = self.decode_batch(z[None], code[None], age[None])[0]
        out.setflags(write=False)
        self._cache[key] = out
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out

    def clear_cache(self) -> None:
        self._cache.clear()

    @property
    def edit_head(self):
        """The checkpoint's edit head (`NAME.edit.safetensors` beside it; `model/edit_head.py`), or None."""
        if self._edit_head is False:
            from .model.edit_head import load_beside

            self._edit_head = load_beside(self.info.path, self.expression_names, self.size)
        return self._edit_head

    def edit(
        self,
        source_map_mm,
        z,
        source_code,
        source_age_years: float,
        target_code,
        target_age_years: float,
        mode: str = "residual",
        local: bool = True,
        denoise: bool = False,
    ) -> np.ndarray:
        """A map at a new expression and age: (H, W) float32 mm.

        "residual" (for a map that came from a file, scan or fit): source + G(z, target) - G(z, source) + the edit
        head's change of the source itself (when the checkpoint has one and `local`: the person's own furrows and
        texture moved with the expression and age; `model/edit_head.py`), which keeps the map's own
        detail and returns it exactly at its source state; "direct": G(z, target), what the model makes of the
        identity code alone. `denoise` (residual, with a head): also take out what the head reads as the source's
        capture noise, at every state (for scans and fits, not clean maps). `z` None: the source map's own code
        (encoded). Both decodings come through the cache, so an animation decodes the source state once."""
        if mode not in EDIT_MODES:
            raise ShapeError(f"edit mode must be one of {EDIT_MODES}, got {mode!r}")
        x = np.asarray(source_map_mm, np.float32)
        if x.shape != (self.size, self.size):
            raise ShapeError(
                f"the source map is {x.shape}, this model edits ({self.size}, {self.size}) maps: resample it "
                "(runtime.resize_map) first"
            )
        if not np.isfinite(x).all():
            raise ShapeError("the source map contains NaN or infinity")
        if z is None:
            z = self.encode(x)
        target = self.decode(z, target_code, target_age_years)
        if mode == "direct":
            return target
        out = residual_edit(x, target, self.decode(z, source_code, source_age_years))
        head = self.edit_head if local else None
        if head is not None:
            out += head.change(x, source_code, target_code, source_age_years, denoise, target_age_years)
        return out

    def generate(self, z, code, age_years: float) -> np.ndarray:
        """A sampled identity's map (H, W) float32 mm at an expression code and age.

        With an edit head: the decoding at the reference state (neutral, `model.REFERENCE_AGE`) moved to (code,
        age) by the residual edit, as any source map is: G(z, ref) + G(z, target) − G(z, ref) + H(G(z, ref); ref,
        target). A decoder that folds expression and age into its identity code (the linear path of a PCA-initialised
        model) then still shows the person's furrows deepen and the skin age; at the reference state it is G(z, ref)
        itself. Without a head: G(z, code, age)."""
        if self.edit_head is None:
            return self.decode(z, code, age_years)
        from .model import REFERENCE_AGE

        neutral = np.zeros(len(self.expression_names), np.float32)
        base = self.decode(z, neutral, REFERENCE_AGE)
        return self.edit(base, z, neutral, REFERENCE_AGE, code, age_years)

    # ------------------------------------------------------------------------------------------------------ encode
    def encode(self, map_mm) -> np.ndarray:
        """(H, W) map in mm -> (Z,) posterior-mean identity code."""
        x = np.asarray(map_mm, np.float32)
        if x.shape != (self.size, self.size):
            raise ShapeError(f"the map is {x.shape}, this model encodes ({self.size}, {self.size}) maps")
        if not np.isfinite(x).all():
            raise ShapeError("the map contains NaN or infinity")
        if self.backend == "onnxruntime":
            if self._encoder is None:
                self._encoder = load_onnx(self.info, "encoder", self.threads)
            return self._encoder.encode(x[None]).mu[0]
        import torch

        with torch.no_grad():
            mu, _ = self._torch().encode(torch.from_numpy(x)[None, None])
        return mu[0].numpy()

    def sample(self, seed: int = 0) -> np.ndarray:
        """(Z,) an identity code from the latent prior (a standard normal if the checkpoint has none)."""
        if self.prior is not None:
            return self.prior.sample(1, int(seed))[0]
        return np.random.default_rng(int(seed)).standard_normal(self.latent).astype(np.float32)


def load_runtime(name_or_path="default", backend: str = "auto", threads: int | None = None) -> DetailRuntime:
    return DetailRuntime(read_info(name_or_path), backend=backend, threads=threads)


def resize_map(map_mm: np.ndarray, size: int) -> np.ndarray:
    """Box-filter a square map down by an integer factor (or return it unchanged) to the model's size."""
    m = np.asarray(map_mm, np.float32)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ShapeError(f"detail maps are square (H, W) arrays, got shape {m.shape}")
    n = m.shape[0]
    if n == size:
        return m
    if n < size or n % size:
        raise ShapeError(
            f"the map is {n}x{n}; this model needs {size}x{size} (or a whole multiple of it to be averaged down): "
            "resample it first"
        )
    f = n // size
    return m.reshape(size, f, size, f).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
