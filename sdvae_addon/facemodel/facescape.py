"""The FaceScape bilinear model (v1.6 `.npz`, licence holders only): an identity x expression core tensor.

The file holds `shape_bm_core` (3V, 52, I) in millimetres, x/y/z interleaved per vertex; expression 0 is the neutral
face and identity weights `w` have a mean `id_mean`. FaceScape's toolkit evaluates
`core.dot(w).dot([1, e_1, ..., e_51])` after subtracting expression 0 from the others (the residual form). Here the
identity argument is the offset from the mean (`w = id_mean + identity`, so zeros give the mean face), expression is
`e_1..e_51`, and everything is in centimetres. Face indices in the file are 1-based (OBJ style).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import InputFileError, ShapeError
from .base import FaceModel, FaceTopology, check_coefficients, is_torch
from .linear import blend_linear

log = logging.getLogger(__name__)

REQUIRED_KEYS = ("shape_bm_core", "fv_indices", "ft_indices", "texcoords", "lm_list_v16", "id_mean", "id_var")
NUM_EXPRESSION_DIMS = 52  # expression 0 (neutral) + 51 blend weights
NUM_LANDMARKS = 68
_GET_IT = "FaceScape models (facescape_bm_v1.6_*.npz) are given to licence holders at https://facescape.nju.edu.cn/"


def blend_bilinear(neutral, identity_basis, expression_basis_mean, expression_core, identity, expression):
    """Pure maths of the bilinear model; numpy arrays or torch tensors (then differentiable in both arguments).

    With w = mean + identity, sum_i w_i (N_i + sum_k e_k R_ik) expands into
    neutral + identity . N + expression . R(mean) + sum_ik identity_i expression_k R_ik,
    so the zero-identity or zero-expression cases never touch the full core.

    Args:
        neutral: (V, 3) cm, the mean-identity neutral face.
        identity_basis: (I, V, 3) cm per unit identity weight (N_i, the neutral of identity direction i).
        expression_basis_mean: (E, V, 3) cm per unit expression weight at the mean identity.
        expression_core: (I, E, V, 3) cm, residual expression shapes R_ik.
        identity: (..., k <= I) offset of the identity weights from their mean, or None (the mean).
        expression: (..., k <= E) expression weights, or None (neutral).
    Returns:
        (..., V, 3) cm; the leading shapes of identity and expression broadcast.
    """
    out = blend_linear(neutral, identity_basis, expression_basis_mean, identity, expression)
    if identity is not None and expression is not None:
        out = out + _cross_term(expression_core, identity, expression)
    return out


def expression_basis_at(expression_basis_mean, expression_core, identity):
    """(..., E, V, 3) cm expression blendshapes of the face whose identity weights are mean + identity.

    Args:
        expression_basis_mean: (E, V, 3) cm.
        expression_core: (I, E, V, 3) cm.
        identity: (..., k <= I) offset from the mean identity weights (numpy or torch).
    """
    _, n_exp, v, _ = expression_core.shape
    k = identity.shape[-1]
    lead = identity.shape[:-1]
    flat = expression_core[:k].reshape(k, n_exp * v * 3)  # a view: the leading axis is sliced
    return expression_basis_mean + (identity.reshape(-1, k) @ flat).reshape(*lead, n_exp, v, 3)


def _cross_term(core, identity, expression):
    # sum_ik identity_i expression_k core[i, k] -> (..., V, 3). A single identity or a single expression is
    # contracted first (per-frame fitting shares one identity); otherwise one matrix product of the outer product.
    n_id, n_exp, v, _ = core.shape
    ki, ke = identity.shape[-1], expression.shape[-1]
    core = core[:ki]
    if math.prod(identity.shape[:-1]) == 1:
        basis = (identity.reshape(1, ki) @ core.reshape(ki, n_exp * v * 3)).reshape(n_exp, v * 3)  # (E, 3V)
        return _matvec(expression, basis[:ke], v)
    if math.prod(expression.shape[:-1]) == 1:
        e = _pad_last(expression.reshape(ke), n_exp)  # (E,)
        basis = e @ core.reshape(ki, n_exp, v * 3)  # (I', 3V)
        return _matvec(identity, basis, v)
    e = _pad_last(expression, n_exp)
    outer = identity[..., :, None] * e[..., None, :]  # (..., I', E)
    lead = outer.shape[:-2]
    flat = outer.reshape(-1, ki * n_exp) @ core.reshape(ki * n_exp, v * 3)
    return flat.reshape(*lead, v, 3)


def _matvec(coeffs, flat, v):
    # (..., K) x (K, 3V) -> (..., V, 3)
    k = coeffs.shape[-1]
    return (coeffs.reshape(-1, k) @ flat).reshape(*coeffs.shape[:-1], v, 3)


def _pad_last(x, n):
    k = x.shape[-1]
    if k == n:
        return x
    if is_torch(x):
        import torch

        return torch.nn.functional.pad(x, (0, n - k))
    return np.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, n - k)])


@dataclasses.dataclass(frozen=True, eq=False)
class BilinearFaceModel(FaceModel):
    """A bilinear face model: identity (offset from the mean identity weights) x expression (exp01..exp51)."""

    identity_mean: np.ndarray = None  # (I,) float32, FaceScape's `id_mean` (unitless weights)
    identity_variance: np.ndarray = None  # (I,) float32, FaceScape's `id_var`: prior variance of each weight
    identity_basis_cm: np.ndarray = None  # (I, V, 3) float32, neutral shape per unit identity weight (vs. the mean)
    expression_basis_mean_cm: np.ndarray = None  # (E, V, 3) float32, expression shapes at the mean identity
    expression_core_cm: np.ndarray = None  # (I, E, V, 3) float32, residual expression shapes per identity weight
    _torch_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def num_identities(self) -> int:
        return int(self.identity_basis_cm.shape[0])

    def vertices(self, identity=None, expression=None):
        """Vertices in cm (..., V, 3).

        Args:
            identity: (..., k <= I) offset from `identity_mean` (FaceScape's `id_vec` is identity_mean + identity),
                or None (the mean face).
            expression: (..., k <= 51) weights of exp01..exp51 (FaceScape's `exp_vec[1:]`; its `exp_vec[0]` is
                always 1), or None (neutral).
        Returns:
            numpy float32 for numpy input; a torch tensor on the input's device and dtype, differentiable in both
            arguments, when either is a tensor. Leading shapes broadcast.
        """
        identity = check_coefficients(identity, self.num_identities, "identity")
        expression = check_coefficients(expression, self.num_expressions, "expression")
        _check_broadcast(identity, expression)
        if is_torch(identity) or is_torch(expression):
            identity, expression, buffers = self._torch_args(identity, expression)
            return blend_bilinear(*buffers, identity, expression)
        return blend_bilinear(
            self.neutral_cm,
            self.identity_basis_cm,
            self.expression_basis_mean_cm,
            self.expression_core_cm,
            identity,
            expression,
        )

    def expression_basis_cm_at(self, identity=None):
        """(..., E, V, 3) cm expression blendshapes for identity (..., k <= I) offsets; None gives the mean's.

        vertices(identity, e) == vertices(identity, None) + sum_k e_k basis[k], so fitting can solve for the
        expression linearly once the identity is fixed. torch input gives a differentiable tensor.
        """
        identity = check_coefficients(identity, self.num_identities, "identity")
        if identity is None:
            return self.expression_basis_mean_cm.copy()
        if is_torch(identity):
            _, _, buffers = self._torch_args(identity, None)
            return expression_basis_at(buffers[2], buffers[3], identity)
        return expression_basis_at(self.expression_basis_mean_cm, self.expression_core_cm, identity)

    def torch_buffers(self, device=None, dtype=None):
        """(neutral, identity_basis, expression_basis_mean, expression_core) as tensors, cached per device/dtype."""
        import torch

        dtype = dtype or torch.float32
        key = (str(device), dtype)
        if key not in self._torch_cache:
            arrays = (self.neutral_cm, self.identity_basis_cm, self.expression_basis_mean_cm, self.expression_core_cm)
            self._torch_cache[key] = tuple(
                torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype) for a in arrays
            )
        return self._torch_cache[key]

    def _torch_args(self, identity, expression):
        import torch

        ref = identity if isinstance(identity, torch.Tensor) else expression
        identity, expression = (
            x if x is None or isinstance(x, torch.Tensor) else torch.as_tensor(x, device=ref.device, dtype=ref.dtype)
            for x in (identity, expression)
        )
        return identity, expression, self.torch_buffers(ref.device, ref.dtype)


def _check_broadcast(identity, expression):
    if identity is None or expression is None:
        return
    try:
        np.broadcast_shapes(tuple(identity.shape[:-1]), tuple(expression.shape[:-1]))
    except ValueError:
        raise ShapeError(
            f"identity coefficients of shape {tuple(identity.shape)} and expression coefficients of shape "
            f"{tuple(expression.shape)} have leading (batch) shapes that do not broadcast; give both the same batch "
            "shape, or one of them without a batch dimension"
        ) from None


def load_facescape_bilinear(path, length_unit_cm: float = 0.1, landmark_base: int | None = None) -> BilinearFaceModel:
    """Load a FaceScape bilinear model `.npz` (v1.6 schema) as a `BilinearFaceModel` in centimetres.

    Args:
        path: the `.npz` file.
        length_unit_cm: centimetres per file unit (FaceScape models are in millimetres: 0.1).
        landmark_base: 0 or 1 for the indexing of `lm_list_v16`, or None to decide from the file: 1-based when an
            index equals V (impossible 0-based), otherwise 0-based (FaceScape's own toolkit indexes its vertex arrays
            with `lm_list_v16` directly). The rule used is recorded in `meta["landmark_base"]`.
    Raises:
        InputFileError: the file is missing, not an npz, corrupt, lacks keys, or holds arrays of the wrong shape.
        ShapeError: length_unit_cm or landmark_base is invalid.
    """
    path = Path(path)
    if not (math.isfinite(length_unit_cm) and length_unit_cm > 0):
        raise ShapeError(
            f"length_unit_cm must be a positive number of centimetres per file unit, got {length_unit_cm!r}; "
            "FaceScape models are in millimetres: use 0.1"
        )
    if landmark_base not in (None, 0, 1):
        raise ShapeError(f"landmark_base must be 0, 1 or None (detect from the file), got {landmark_base!r}")
    arrays, extra, skipped = _read_npz(path)

    raw = _check_core(arrays["shape_bm_core"], path)
    n3, n_exp, n_id = raw.shape
    v = n3 // 3
    id_mean = _vector(arrays["id_mean"], n_id, "id_mean", path)
    id_var = _vector(arrays["id_var"], n_id, "id_var", path)
    if (id_var < 0).any():
        raise InputFileError(
            f"{path}: id_var has negative entries (min {id_var.min():g}); expected the variances of the identity "
            "weights (>= 0): the file is damaged or not a FaceScape bilinear model"
        )
    topology = _build_topology(arrays["fv_indices"], arrays["ft_indices"], arrays["texcoords"], v, path)
    landmarks, base, rule = _landmarks(arrays["lm_list_v16"], v, landmark_base, path)
    identity_basis, expression_core, neutral, expression_mean = _core_to_cm(raw, id_mean, length_unit_cm, path)
    del raw, arrays

    log.info("loaded FaceScape bilinear model %s: %d vertices, %d identity, %d expression dims", path, v, n_id, n_exp)
    meta = {"length_unit_cm": float(length_unit_cm), "landmark_base": base, "landmark_base_rule": rule, **extra}
    if skipped:
        meta["skipped_keys"] = skipped
    return BilinearFaceModel(
        name="FaceScape bilinear",
        neutral_cm=neutral,
        topology=topology,
        expression_names=tuple(f"exp{k:02d}" for k in range(1, n_exp)),
        landmark_vertices=landmarks,
        skin_vertices=np.arange(v, dtype=np.int32),  # a face-only mesh: every vertex is skin
        parts={"face": (0, v - 1)},
        source=str(path),
        meta=meta,
        identity_mean=id_mean.astype(np.float32),
        identity_variance=id_var.astype(np.float32),
        identity_basis_cm=identity_basis,
        expression_basis_mean_cm=expression_mean,
        expression_core_cm=expression_core,
    )


def _read_npz(path: Path):
    """(required arrays, exp_gmm_* arrays, names of optional keys that could not be read)."""
    if not path.is_file():
        what = "is a folder, not a file," if path.is_dir() else "not found"
        raise InputFileError(f"FaceScape bilinear model {what} at {path}: pass the path of the .npz file; {_GET_IT}")
    if not zipfile.is_zipfile(path):
        raise InputFileError(
            f"{path} is not an .npz archive (no zip directory found): expected a FaceScape bilinear model "
            "facescape_bm_v1.6_*.npz; if the download was interrupted, download it again"
        )
    try:
        npz = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise InputFileError(f"{path} is a corrupt .npz archive ({e}): download the FaceScape model again") from e
    with npz:
        missing = [k for k in REQUIRED_KEYS if k not in npz.files]
        if missing:
            raise InputFileError(
                f"{path} lacks the FaceScape bilinear model keys {', '.join(missing)} (it has "
                f"{', '.join(npz.files) or 'no arrays'}): expected a facescape_bm_v1.6_*.npz; {_GET_IT}"
            )
        arrays = {k: _read_key(npz, k, path) for k in REQUIRED_KEYS}
        extra, skipped = {}, []
        for k in sorted(k for k in npz.files if k.startswith("exp_gmm_")):
            try:
                extra[k] = _read_key(npz, k, path)
            except InputFileError as e:  # optional: the model works without the expression prior
                log.warning("skipping optional key %s: %s", k, e)
                skipped.append(k)
    return arrays, extra, skipped


def _read_key(npz, key: str, path: Path) -> np.ndarray:
    try:
        return npz[key]
    except ValueError as e:
        if "pickle" in str(e):
            raise InputFileError(
                f"{path}: key {key!r} holds pickled Python objects, which are not loaded (allow_pickle=False, for "
                "safety): expected a plain numeric array; re-save the file with plain numpy arrays"
            ) from None
        raise InputFileError(f"{path}: key {key!r} cannot be read ({e}): download the FaceScape model again") from e
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as e:
        raise InputFileError(
            f"{path} is corrupt: key {key!r} cannot be read ({e}); download the FaceScape model again"
        ) from e


def _check_core(raw: np.ndarray, path: Path) -> np.ndarray:
    if raw.dtype.kind not in "fiu":
        raise InputFileError(f"{path}: shape_bm_core has dtype {raw.dtype}; expected real numbers (millimetres)")
    if raw.ndim != 3:
        raise InputFileError(f"{path}: shape_bm_core has shape {raw.shape}; expected (3V, 52, n_id)")
    n3, n_exp, n_id = raw.shape
    if n3 == 0 or n3 % 3:
        raise InputFileError(
            f"{path}: shape_bm_core's first dimension is {n3}, not divisible by 3; expected 3V coordinates "
            "(x, y, z interleaved per vertex): the file is damaged or not a FaceScape bilinear model"
        )
    if n_exp != NUM_EXPRESSION_DIMS or n_id == 0:
        raise InputFileError(
            f"{path}: shape_bm_core has shape {raw.shape}; expected (3V, {NUM_EXPRESSION_DIMS}, n_id) with "
            f"{NUM_EXPRESSION_DIMS} expression dimensions (0 = neutral) in the middle: an array stored as "
            "(3V, n_id, 52) must have its last two axes swapped"
        )
    return raw


def _vector(a: np.ndarray, n: int, key: str, path: Path) -> np.ndarray:
    """(n,) float64 from an (n,), (n, 1) or (1, n) numeric array."""
    if a.dtype.kind not in "fiu" or a.size != n or sum(d != 1 for d in a.shape) > 1:
        raise InputFileError(
            f"{path}: {key} has shape {a.shape} and dtype {a.dtype}; expected ({n},) numbers, one per identity "
            "dimension of shape_bm_core"
        )
    a = a.reshape(n).astype(np.float64)
    if not np.isfinite(a).all():
        raise InputFileError(f"{path}: {key} contains NaN or infinity; expected finite numbers: the file is damaged")
    return a


def _index_array(a: np.ndarray, key: str, path: Path) -> np.ndarray:
    """int64 copy of an integer array (or of floats that hold whole numbers, as MATLAB exports do)."""
    if a.dtype.kind in "iu":
        return a.astype(np.int64)
    if a.dtype.kind == "f" and np.isfinite(a).all() and (a == np.round(a)).all():
        return a.astype(np.int64)
    raise InputFileError(f"{path}: {key} has dtype {a.dtype}; expected integer indices")


def _build_topology(fv, ft, texcoords, num_vertices: int, path: Path) -> FaceTopology:
    """Blender-layout topology from 1-based (F, 3) or (F, 4) index arrays.

    In an (F, 4) array a row is a triangle when its 4th vertex index is <= 0 (padding) or repeats one of the
    first three corners; its 4th texcoord index is then ignored too.
    """
    fv = _index_array(fv, "fv_indices", path)
    ft = _index_array(ft, "ft_indices", path)
    if fv.ndim != 2 or fv.shape[1] not in (3, 4) or fv.shape[0] == 0:
        raise InputFileError(
            f"{path}: fv_indices has shape {fv.shape}; expected (F, 3) triangles or (F, 4) quads, F >= 1"
        )
    if ft.shape != fv.shape:
        raise InputFileError(
            f"{path}: ft_indices has shape {ft.shape}; expected the shape of fv_indices {fv.shape} "
            "(one texcoord index per polygon corner)"
        )
    if texcoords.ndim != 2 or texcoords.shape[1] != 2 or texcoords.shape[0] == 0 or texcoords.dtype.kind not in "fiu":
        raise InputFileError(
            f"{path}: texcoords has shape {texcoords.shape} and dtype {texcoords.dtype}; expected (T, 2) UV numbers"
        )
    uvs = texcoords.astype(np.float32)
    if not np.isfinite(uvs).all():
        raise InputFileError(f"{path}: texcoords contain NaN or infinity; expected finite UVs: the file is damaged")

    used = np.ones(fv.shape, dtype=bool)
    if fv.shape[1] == 4:
        last = fv[:, 3]
        used[:, 3] = (last > 0) & (last != fv[:, 0]) & (last != fv[:, 1]) & (last != fv[:, 2])
    corner_v, corner_t = fv[used], ft[used]  # row-major: corners stay in polygon order
    _check_range(corner_v, num_vertices, "fv_indices", "vertex", path)
    _check_range(corner_t, len(uvs), "ft_indices", "texcoord", path)
    offsets = np.zeros(fv.shape[0] + 1, dtype=np.int32)
    offsets[1:] = np.cumsum(used.sum(axis=1))
    return FaceTopology(
        corner_verts=(corner_v - 1).astype(np.int32),
        poly_offsets=offsets,
        uvs=uvs,
        corner_uvs=(corner_t - 1).astype(np.int32),
    )


def _check_range(idx: np.ndarray, n: int, key: str, what: str, path: Path) -> None:
    bad = (idx < 1) | (idx > n)
    if bad.any():
        hint = " (a 0 suggests 0-based indices; FaceScape files are 1-based)" if (idx == 0).any() else ""
        raise InputFileError(
            f"{path}: {key} has {int(bad.sum())} indices out of range (min {idx.min()}, max {idx.max()}); "
            f"expected 1-based {what} indices in 1..{n}{hint}: the file is damaged or belongs to another model"
        )


def _landmarks(lm, num_vertices: int, base: int | None, path: Path):
    """((68,) int32 0-based vertex indices, the base used, how it was chosen)."""
    lm = _index_array(lm, "lm_list_v16", path).reshape(-1)
    if lm.size != NUM_LANDMARKS:
        raise InputFileError(
            f"{path}: lm_list_v16 has {lm.size} entries; expected {NUM_LANDMARKS} Multi-PIE landmark vertex indices"
        )
    has_zero, has_v = bool((lm == 0).any()), bool((lm == num_vertices).any())
    if base is not None:
        rule = "given by the caller"
    elif has_zero and has_v:
        raise InputFileError(
            f"{path}: lm_list_v16 holds both 0 and V={num_vertices}, so it is neither 0-based nor 1-based for this "
            "mesh: the landmarks belong to another model or the file is damaged"
        )
    elif has_v:
        base, rule = 1, f"an index equals V={num_vertices}, so the list is 1-based"
    elif has_zero:
        base, rule = 0, "an index is 0, so the list is 0-based"
    else:
        base, rule = 0, "no index is 0 or V; 0-based assumed, as FaceScape's toolkit indexes with it directly"
    idx = lm - base
    if (idx < 0).any() or (idx >= num_vertices).any():
        raise InputFileError(
            f"{path}: lm_list_v16 holds indices {lm.min()}..{lm.max()}, outside the {base}-based vertex range "
            f"{base}..{num_vertices - 1 + base} ({rule}): the file belongs to another model or is damaged"
        )
    return idx.astype(np.int32), base, rule


def _core_to_cm(raw: np.ndarray, id_mean: np.ndarray, scale: float, path: Path):
    """(identity_basis (I, V, 3), expression_core (I, E, V, 3), neutral (V, 3), expression_mean (E, V, 3)), cm.

    One identity dimension at a time, in float64, so the residual subtraction is exact to float32 and the
    file's array is never copied whole in float64 (3V x 52 x I values: 0.8 GB in float32 for I = 50).
    """
    n3, n_exp, n_id = raw.shape
    v = n3 // 3
    identity_basis = np.empty((n_id, n3), dtype=np.float32)
    expression_core = np.empty((n_id, n_exp - 1, n3), dtype=np.float32)
    neutral = np.zeros(n3, dtype=np.float64)
    expression_mean = np.zeros((n_exp - 1, n3), dtype=np.float64)
    bad = []
    for i in range(n_id):
        block = raw[:, :, i].T.astype(np.float64) * scale  # (52, 3V) cm: expression 0 = neutral, then 51 others
        if not np.isfinite(block).all():
            bad.append(i)
            continue
        residual = block[1:] - block[0]
        identity_basis[i] = block[0]
        expression_core[i] = residual
        neutral += id_mean[i] * block[0]
        expression_mean += id_mean[i] * residual
    if bad:
        shown = ", ".join(map(str, bad[:10])) + (", ..." if len(bad) > 10 else "")
        raise InputFileError(
            f"{path}: shape_bm_core contains NaN or infinite values in {len(bad)} of {n_id} identity dimensions "
            f"({shown}); expected finite coordinates: the file is damaged, download it again"
        )
    return (
        identity_basis.reshape(n_id, v, 3),
        expression_core.reshape(n_id, n_exp - 1, v, 3),
        neutral.reshape(v, 3).astype(np.float32),
        expression_mean.reshape(n_exp - 1, v, 3).astype(np.float32),
    )
