"""A linear face model (ICT-FaceKit): neutral + identity basis @ identity + expression basis @ expression."""

from __future__ import annotations

import dataclasses

import numpy as np

from .base import FaceModel, check_coefficients, is_torch


def blend_linear(neutral, identity_basis, expression_basis, identity, expression):
    """Pure maths of a linear model; works on numpy arrays or torch tensors (then differentiable).

    Args:
        neutral: (V, 3) cm.
        identity_basis: (I, V, 3) cm per unit coefficient.
        expression_basis: (E, V, 3) cm per unit coefficient.
        identity: (..., k <= I) or None.
        expression: (..., k <= E) or None.
    Returns:
        (..., V, 3) cm.
    """
    out = neutral
    if identity is not None:
        k = identity.shape[-1]
        out = out + _contract(identity, identity_basis[:k])
    if expression is not None:
        k = expression.shape[-1]
        out = out + _contract(expression, expression_basis[:k])
    if identity is None and expression is None:
        out = out * 1  # a copy, never the stored array
    return out


def _contract(coeffs, basis):
    # (..., K) x (K, V, 3) -> (..., V, 3) through a matrix product (fast on CPU for both libraries).
    k, v, _ = basis.shape
    flat = basis.reshape(k, v * 3)
    lead = coeffs.shape[:-1]
    return (coeffs.reshape(-1, k) @ flat).reshape(*lead, v, 3)


@dataclasses.dataclass(frozen=True, eq=False)
class LinearFaceModel(FaceModel):
    identity_basis_cm: np.ndarray = None  # (I, V, 3) float32
    expression_basis_cm: np.ndarray = None  # (E, V, 3) float32
    _torch_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def num_identities(self) -> int:
        return int(self.identity_basis_cm.shape[0])

    def vertices(self, identity=None, expression=None):
        identity = check_coefficients(identity, self.num_identities, "identity")
        expression = check_coefficients(expression, self.num_expressions, "expression")
        if is_torch(identity) or is_torch(expression):
            return self._vertices_torch(identity, expression)
        return blend_linear(self.neutral_cm, self.identity_basis_cm, self.expression_basis_cm, identity, expression)

    def torch_buffers(self, device=None, dtype=None):
        """(neutral, identity_basis, expression_basis) as torch tensors, cached per device and dtype."""
        import torch

        dtype = dtype or torch.float32
        key = (str(device), dtype)
        if key not in self._torch_cache:
            self._torch_cache[key] = tuple(
                torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)
                for a in (self.neutral_cm, self.identity_basis_cm, self.expression_basis_cm)
            )
        return self._torch_cache[key]

    def _vertices_torch(self, identity, expression):
        import torch

        ref = identity if isinstance(identity, torch.Tensor) else expression
        identity = _as_tensor(identity, ref)
        expression = _as_tensor(expression, ref)
        neutral, id_basis, exp_basis = self.torch_buffers(ref.device, ref.dtype)
        return blend_linear(neutral, id_basis, exp_basis, identity, expression)


def _as_tensor(x, ref):
    import torch

    if x is None or isinstance(x, torch.Tensor):
        return x
    return torch.as_tensor(np.asarray(x), device=ref.device, dtype=ref.dtype)
