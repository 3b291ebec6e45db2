"""Linear baselines of the SDVAE paper's comparison (Ling et al. 2022, Table 1 / Fig. 4): PCA and a bilinear
identity × expression model (HOSVD / Tucker, as FaceWarehouse builds its bilinear face model), at the VAE's latent
sizes, and the RMSE the comparison reports.

Shapes: N maps, H W pixels, P = H·W (P_m inside the mask), Z latent, I identities, E expressions (index 0 = neutral),
R_id / R_exp Tucker ranks. Maps are float32 millimetres; pixels outside the mask are ignored (they may be NaN) and
predicted 0. Data are read in chunks of rows or pixels: apart from PCA's one float32 copy of the centred data
(randomized solver only), no working array is N×P.
"""

from __future__ import annotations

import dataclasses
import logging
import operator
from typing import Literal

import numpy as np
import scipy.linalg
from sklearn.utils.extmath import randomized_svd

from ..errors import ShapeError

log = logging.getLogger(__name__)

CHUNK_ELEMENTS = 1 << 22  # elements of one working chunk (16 MiB as float32, 32 MiB as float64)
EXACT_MAX_SIDE = 2048  # PCA is exact when min(N, P_m) <= this: a Gram matrix of at most 32 MiB
OVERSAMPLES = 10  # randomized SVD: extra random directions (sklearn's default)


# ---------------------------------------------------------------------------------------------- validation helpers


def _count(value, what: str, low: int, high: int, hint: str) -> int:
    """A positive integer in [low, high], or ShapeError."""
    if isinstance(value, bool):
        raise ShapeError(f"{what} must be an integer, got {value!r}")
    try:
        n = operator.index(value)
    except TypeError:
        raise ShapeError(f"{what} must be an integer, got {value!r}") from None
    if not low <= n <= high:
        raise ShapeError(f"{what} {n} is outside {low}..{high}: {hint}")
    return n


def _maps(maps, ndim: int, layout: str, hw: tuple[int, int] | None = None) -> np.ndarray:
    """`maps` as an array of `ndim` dimensions ending in (H, W), real numbers, not empty (values checked later)."""
    a = np.asarray(maps)
    if a.ndim != ndim:
        raise ShapeError(f"maps must be {layout} in mm, got shape {a.shape}; pass a stack of maps (e.g. maps[None])")
    if a.dtype.kind not in "iuf":
        raise ShapeError(f"maps must hold real numbers (mm), got dtype {a.dtype}; pass a float32 array")
    if 0 in a.shape:
        raise ShapeError(f"maps {layout} is empty (shape {a.shape}); expected at least one map of at least 1x1 pixels")
    if hw is not None and a.shape[-2:] != hw:
        raise ShapeError(
            f"maps are {a.shape[-2]}x{a.shape[-1]} (HxW), the model was fitted on {hw[0]}x{hw[1]}; "
            "resample them or fit a model at this resolution"
        )
    return a


def _pixels(mask, hw: tuple[int, int]) -> tuple[np.ndarray | None, slice | np.ndarray, int]:
    """(mask as (H, W) bool or None, index of the used pixels in a flattened map, their count P_m)."""
    if mask is None:
        return None, slice(None), hw[0] * hw[1]
    m = np.asarray(mask)
    if m.dtype != bool or m.shape != hw:
        raise ShapeError(
            f"mask must be an (H, W) = {hw} bool array, got {m.dtype} of shape {m.shape}; pass e.g. face_mask > 0.5"
        )
    idx = np.flatnonzero(m)
    if idx.size == 0:
        raise ShapeError("mask selects no pixel; expected True over the face region")
    return m.copy(), idx, int(idx.size)


def _row_chunks(n: int, width: int):
    step = max(1, CHUNK_ELEMENTS // max(1, width))
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


def _require_finite(chunk: np.ndarray, first: int, what: str, values: str = "pixels inside the mask") -> None:
    """ShapeError naming the first non-finite row of `chunk` (rows numbered from `first`)."""
    if chunk.dtype.kind == "f" and not np.isfinite(chunk).all():
        row = first + int(np.flatnonzero(~np.isfinite(chunk).reshape(len(chunk), -1).all(axis=1))[0])
        hint = "leave them out of the mask" if "mask" in values else "pass finite numbers"
        raise ShapeError(f"{what} {row} has NaN or infinite {values}; fix them (np.nan_to_num) or {hint}")


def _flat(a: np.ndarray, lead: int) -> np.ndarray:
    """(..., H, W) → (rows, P) without copying where numpy can."""
    return a.reshape(lead, -1)


def _finite_rows(x2: np.ndarray, pix, what: str, values: str = "pixels inside the mask") -> None:
    for r in _row_chunks(len(x2), x2.shape[1]):
        _require_finite(x2[r][:, pix], r.start, what, values)


def _flip_rows(v: np.ndarray) -> np.ndarray:
    """Sign convention: each row's largest-magnitude entry is positive (SVD signs are otherwise arbitrary)."""
    signs = np.sign(v[np.arange(len(v)), np.argmax(np.abs(v), axis=1)])
    signs[signs == 0] = 1
    return v * signs[:, None].astype(v.dtype)


def _top_eigh(gram: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest eigenvalues (descending, clipped at 0) and eigenvectors (columns) of a symmetric matrix."""
    n = len(gram)
    w, v = scipy.linalg.eigh(gram, subset_by_index=[n - k, n - 1])
    return np.clip(w[::-1], 0.0, None), v[:, ::-1]


# ------------------------------------------------------------------------------------------------------------ PCA


@dataclasses.dataclass(frozen=True, eq=False)
class PCABaseline:
    """Mean + the top-Z principal components of detail maps: code = components·(map - mean), map = mean + codeᵀ·comps.

    Build it with `PCABaseline.fit`. Arrays cover the used pixels P_m only (all pixels when `mask` is None).
    """

    mean_mm: np.ndarray  # (P_m,) float32, mm
    components: np.ndarray  # (Z, P_m) float32, orthonormal rows, largest variance first
    singular_values_mm: np.ndarray  # (Z,) float64: singular values of the centred (N, P_m) training matrix, mm
    shape: tuple[int, int]  # (H, W)
    mask: np.ndarray | None  # (H, W) bool, or None for every pixel
    solver: str  # "exact" or "randomized": how the components were found

    @property
    def latent(self) -> int:
        return len(self.components)

    @classmethod
    def fit(
        cls,
        maps,
        latent: int,
        mask=None,
        *,
        solver: Literal["auto", "exact", "randomized"] = "auto",
        n_iter: int | Literal["auto"] = "auto",
        seed: int = 0,
    ) -> PCABaseline:
        """Fit on maps (N, H, W) mm, optionally over the pixels where `mask` (H, W) bool is True.

        Solvers. "exact" eigendecomposes the Gram matrix of the centred data on its smaller side (N×N or P_m×P_m,
        float64, accumulated in chunks, so memory stays O(min(N, P_m)²)); it matches a full SVD to rounding.
        "randomized" is Halko et al.'s randomized SVD (`sklearn.utils.extmath.randomized_svd`, `OVERSAMPLES` extra
        directions, `n_iter` power iterations, seeded by `seed`) on one float32 copy of the centred data. It costs
        2·(n_iter + 1) products of the (N, P_m) data with a (P_m, Z + 10) block, where the exact Gram route would
        cost N·P_m·min(N, P_m): N=12,000, P=65,536, Z=256 took 62 s on 2 cores with "auto" (sklearn's rule: 7
        iterations when Z < min(N, P_m) / 10, else 4) and 61 s with n_iter=4, peak memory 2× the input. On a synthetic
        3000×4096 set with a 1/k spectrum its reconstruction error exceeded the exact one by 0.2 % (7 iterations),
        0.5 % (4) and 1 % (2). "auto" is exact when min(N, P_m) <= EXACT_MAX_SIDE, else randomized; the seed makes
        the randomized result reproducible.
        Raises ShapeError for a bad shape, NaN/inf inside the mask or latent > min(N - 1, P_m).
        """
        a = _maps(maps, 3, "(N, H, W)")
        n, hw = a.shape[0], (a.shape[1], a.shape[2])
        mask, pix, pm = _pixels(mask, hw)
        most = min(n - 1, pm)
        if most < 1:
            raise ShapeError(f"PCA needs at least 2 maps, got {n}; fit on more maps")
        latent = _count(
            latent,
            "latent",
            1,
            most,
            f"{n} maps of {pm} pixels allow at most min(N - 1, pixels) = {most} principal components; "
            "use a smaller latent or fit on more maps",
        )
        if solver not in ("auto", "exact", "randomized"):
            raise ValueError(f"solver must be 'auto', 'exact' or 'randomized', got {solver!r}")
        x2 = _flat(a, n)

        total = np.zeros(pm, np.float64)
        for r in _row_chunks(n, x2.shape[1]):
            c = x2[r][:, pix]
            _require_finite(c, r.start, "map")
            total += c.sum(axis=0, dtype=np.float64)
        mean = total / n
        mean32 = mean.astype(np.float32)

        exact = solver == "exact" or (solver == "auto" and min(n, pm) <= EXACT_MAX_SIDE)
        if exact:
            s, comps = _pca_exact(x2, pix, mean, latent)
        else:
            xc = np.empty((n, pm), np.float32)  # the one float32 copy of the centred data
            for r in _row_chunks(n, pm):
                np.subtract(x2[r][:, pix], mean32, out=xc[r], casting="unsafe")
            _, s, comps = randomized_svd(
                xc,
                latent,
                n_oversamples=min(OVERSAMPLES, min(n, pm) - latent),
                n_iter=n_iter,
                random_state=seed,
            )
            del xc
            s = s.astype(np.float64)
        log.debug("PCA fit: %d maps, %d pixels, latent %d, %s solver", n, pm, latent, "exact" if exact else "rand")
        return cls(
            mean_mm=mean32,
            components=np.ascontiguousarray(_flip_rows(comps), dtype=np.float32),
            singular_values_mm=s,
            shape=hw,
            mask=mask,
            solver="exact" if exact else "randomized",
        )

    def _pix(self):
        return slice(None) if self.mask is None else np.flatnonzero(self.mask)

    def encode(self, maps) -> np.ndarray:
        """Maps (N, H, W) mm → codes (N, Z) float32 (projections of map - mean on the components)."""
        a = _maps(maps, 3, "(N, H, W)", self.shape)
        x2, pix = _flat(a, len(a)), self._pix()
        out = np.empty((len(a), self.latent), np.float32)
        for r in _row_chunks(len(a), x2.shape[1]):
            c = x2[r][:, pix]
            _require_finite(c, r.start, "map")
            out[r] = (c.astype(np.float32, copy=False) - self.mean_mm) @ self.components.T
        return out

    def decode(self, codes) -> np.ndarray:
        """Codes (N, Z) → maps (N, H, W) float32 mm; pixels outside the mask are 0."""
        z = np.asarray(codes)
        if z.ndim != 2 or z.shape[1] != self.latent or z.dtype.kind not in "iuf":
            raise ShapeError(
                f"codes must be (N, Z) = (N, {self.latent}) real numbers, got {z.dtype} of shape {z.shape}; "
                "pass the output of encode()"
            )
        _finite_rows(z, slice(None), "code", "values")
        pix, pm = self._pix(), len(self.mean_mm)
        out = np.zeros((len(z), self.shape[0] * self.shape[1]), np.float32)
        for r in _row_chunks(len(z), pm):
            out[r][:, pix] = z[r].astype(np.float32) @ self.components + self.mean_mm
        return out.reshape(len(z), *self.shape)

    def reconstruct(self, maps) -> np.ndarray:
        """Maps (N, H, W) mm → their projection on the model, (N, H, W) float32 mm (0 outside the mask)."""
        return self.decode(self.encode(maps))


def _pca_exact(x2: np.ndarray, pix, mean: np.ndarray, latent: int) -> tuple[np.ndarray, np.ndarray]:
    """Top singular values (Z,) and right singular vectors (Z, P_m) of the centred data through its Gram matrix."""
    n, pm = len(x2), len(mean)
    if n <= pm:
        # G = Xc·Xcᵀ (N×N), columns in chunks; V = Xcᵀ·U orthonormalised by QR (exact for s > 0, and an
        # orthonormal completion where the data have fewer than Z independent directions).
        gram = np.zeros((n, n))
        for cs in _row_chunks(pm, n):
            c = _cols(x2, pix, cs) - mean[cs]
            gram += c @ c.T
        w, u = _top_eigh(gram, latent)
        proj = np.empty((pm, latent))
        for cs in _row_chunks(pm, n):
            proj[cs] = (_cols(x2, pix, cs) - mean[cs]).T @ u
        q, rr = np.linalg.qr(proj)
        q *= np.where(np.diag(rr) < 0, -1.0, 1.0)
        return np.sqrt(w), q.T
    gram = np.zeros((pm, pm))
    for r in _row_chunks(n, x2.shape[1]):
        c = x2[r][:, pix] - mean
        gram += c.T @ c
    w, v = _top_eigh(gram, latent)
    return np.sqrt(w), v.T


def _cols(x2: np.ndarray, pix, cs: slice) -> np.ndarray:
    """Used pixels `cs` (a slice of the P_m used pixels) of every row, as float64."""
    return (x2[:, cs] if isinstance(pix, slice) else x2[:, pix[cs]]).astype(np.float64)


# ------------------------------------------------------------------------------------------------------- bilinear


@dataclasses.dataclass(frozen=True, eq=False)
class BilinearBaseline:
    """Mean + Tucker core: map(w_id, w_exp) = mean + C ×₁ w_id ×₂ w_exp, i.e. mean_p + Σ_ab w_id[a]·w_exp[b]·C[a,b,p].

    The identity latent (the code compared with PCA's and the VAE's Z) is w_id, R_id long. Expressions are the fixed
    E of the training corpus, so an expression's weights are its row of `expression_basis`; a new identity is fitted
    by linear least squares on w_id alone. Build it with `BilinearBaseline.fit`.
    """

    mean_mm: np.ndarray  # (P_m,) float32: mean over every identity and expression, mm
    core: np.ndarray  # (R_id, R_exp, P_m) float32, mm
    identity_basis: np.ndarray  # (I, R_id) float64 U_id: row i = training identity i's weights
    expression_basis: np.ndarray  # (E, R_exp) float64 U_exp: row e = expression e's weights
    shape: tuple[int, int]  # (H, W)
    mask: np.ndarray | None  # (H, W) bool, or None for every pixel
    expression_gram: np.ndarray = dataclasses.field(repr=False)  # (E, R_id, R_id) float64: M_e·M_eᵀ, see below

    @property
    def latent(self) -> int:
        return self.core.shape[0]

    @classmethod
    def fit(cls, maps, identity_rank: int, expression_rank: int | None = None, mask=None) -> BilinearBaseline:
        """HOSVD of maps (I, E, H, W) mm, identities × expressions, mean-subtracted (the pixel mode is kept full).

        U_id (I, R_id) and U_exp (E, R_exp) are the leading left singular vectors of the mode-1 (I × E·P_m) and
        mode-2 (E × I·P_m) unfoldings, found as eigenvectors of their Gram matrices accumulated over pixel chunks
        (I×I and E×E, float64); the core is C = D ×₁ U_idᵀ ×₂ U_expᵀ. `expression_rank` defaults to min(E, 20).
        The mean is one map, so the identity rank counts the "average identity" direction too: data
        mean + Σ_k a_ik·A_k + Σ_l b_el·B_l + Σ_kl a_ik·b_el·C_kl have ranks (K + 1, L + 1).
        Memory: the input, the core (R_id·R_exp·P_m float32) and chunks of ~32 MiB; I=545, E=20, P=65,536,
        R_id=256 holds 2.9 GB of input and a 1.3 GB core.
        Raises ShapeError for a bad shape, NaN/inf inside the mask or a rank outside 1..I (1..E).
        """
        a = _maps(maps, 4, "(I, E, H, W)")
        ni, ne, hw = a.shape[0], a.shape[1], (a.shape[2], a.shape[3])
        mask, pix, pm = _pixels(mask, hw)
        r_id = _count(identity_rank, "identity_rank", 1, ni, f"{ni} identities allow ranks 1..{ni}")
        r_exp = min(ne, 20) if expression_rank is None else expression_rank
        r_exp = _count(r_exp, "expression_rank", 1, ne, f"{ne} expressions allow ranks 1..{ne}")
        x3 = a.reshape(ni, ne, -1)
        step = max(1, CHUNK_ELEMENTS // (ni * ne))
        chunks = [slice(s, min(pm, s + step)) for s in range(0, pm, step)]

        def block(cs: slice) -> np.ndarray:  # (I, E, pc) float64 of the used pixels cs
            return (x3[:, :, cs] if isinstance(pix, slice) else x3[:, :, pix[cs]]).astype(np.float64)

        mean = np.empty(pm)
        for cs in chunks:
            b = block(cs)
            if not np.isfinite(b).all():
                bad = np.flatnonzero(~np.isfinite(b).all(axis=2).ravel())[0]
                raise ShapeError(
                    f"map of identity {bad // ne}, expression {bad % ne} has NaN or infinite pixels inside the "
                    "mask; expected finite millimetres: fix them (np.nan_to_num) or leave them out of the mask"
                )
            mean[cs] = b.mean(axis=(0, 1))
        g_id, g_exp = np.zeros((ni, ni)), np.zeros((ne, ne))
        for cs in chunks:
            d = block(cs) - mean[cs]
            d1 = d.reshape(ni, -1)  # mode-1 unfolding (I, E·pc)
            d2 = d.transpose(1, 0, 2).reshape(ne, -1)  # mode-2 unfolding (E, I·pc)
            g_id += d1 @ d1.T
            g_exp += d2 @ d2.T
        u_id = _flip_rows(_top_eigh(g_id, r_id)[1].T).T
        u_exp = _flip_rows(_top_eigh(g_exp, r_exp)[1].T).T
        core = np.empty((r_id, r_exp, pm), np.float32)
        for cs in chunks:
            t = np.einsum("ia,iep->aep", u_id, block(cs) - mean[cs], optimize=True)
            core[:, :, cs] = np.einsum("eb,aep->abp", u_exp, t, optimize=True)
        # M_e = C ×₂ U_exp[e] (R_id, P_m) maps identity weights to expression e's map; its Gram M_e·M_eᵀ is all
        # least squares needs besides M_e·(x - mean).
        gram = np.zeros((ne, r_id, r_id))
        step = max(1, CHUNK_ELEMENTS // (ne * r_id))
        for s in range(0, pm, step):
            m = np.einsum("abp,eb->eap", core[:, :, s : s + step].astype(np.float64), u_exp, optimize=True)
            gram += m @ m.transpose(0, 2, 1)
        log.debug("bilinear fit: %d identities x %d expressions, %d pixels, ranks (%d, %d)", ni, ne, pm, r_id, r_exp)
        return cls(
            mean_mm=mean.astype(np.float32),
            core=core,
            identity_basis=u_id,
            expression_basis=u_exp,
            shape=hw,
            mask=mask,
            expression_gram=gram,
        )

    def _pix(self):
        return slice(None) if self.mask is None else np.flatnonzero(self.mask)

    def _expressions(self, expression_indices, count: int | str) -> np.ndarray:
        e = np.asarray(expression_indices)
        ne = len(self.expression_basis)
        if e.dtype.kind not in "iu" or e.shape != (count,):
            raise ShapeError(
                f"expression_indices must be {count} integers (one per map), got {e.dtype} of shape {e.shape}; "
                f"pass indices 0..{ne - 1} of the training expressions"
            )
        if e.size and (e.min() < 0 or e.max() >= ne):
            bad = int(e[(e < 0) | (e >= ne)][0])
            raise ShapeError(f"expression index {bad} is outside 0..{ne - 1}: the model knows {ne} expressions")
        return e.astype(np.intp)

    def expression_weights(self, expression_indices) -> np.ndarray:
        """Expression indices (K,) → their weights w_exp (K, R_exp) float64 (rows of U_exp)."""
        e = np.asarray(expression_indices)
        return self.expression_basis[self._expressions(e, len(e) if e.ndim == 1 else "K")]

    def _expression_matrix(self, e: int) -> np.ndarray:
        """M_e = C ×₂ U_exp[e], (R_id, P_m) float32: identity weights → expression e's map minus the mean."""
        return (self.expression_basis[e].astype(np.float32) @ self.core).astype(np.float32)

    def _project(self, x2: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Rows (N, P) mm with expressions (N,) → M_e·(x - mean), (N, R_id) float64."""
        pix, out = self._pix(), np.empty((len(x2), self.latent))
        _finite_rows(x2, pix, "map")
        for ex in np.unique(e):
            rows = np.flatnonzero(e == ex)
            m = self._expression_matrix(int(ex))
            for r in _row_chunks(len(rows), x2.shape[1]):
                c = x2[rows[r]][:, pix].astype(np.float32, copy=False)
                out[rows[r]] = (c - self.mean_mm) @ m.T
        return out

    def _decode_indexed(self, w_id: np.ndarray, e: np.ndarray) -> np.ndarray:
        """Identity weights (N, R_id) with expressions (N,) → maps (N, H, W) float32 mm, 0 outside the mask."""
        pix, out = self._pix(), np.zeros((len(w_id), self.shape[0] * self.shape[1]), np.float32)
        for ex in np.unique(e):
            rows = np.flatnonzero(e == ex)
            m = self._expression_matrix(int(ex))
            for r in _row_chunks(len(rows), m.shape[1]):
                at = rows[r] if isinstance(pix, slice) else np.ix_(rows[r], pix)
                out[at] = w_id[rows[r]].astype(np.float32) @ m + self.mean_mm
        return out.reshape(len(w_id), *self.shape)

    def _solve(self, counts: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Least squares normal equations (Σ_e counts_e·M_e·M_eᵀ) w = rhs; minimum-norm where singular."""
        lhs = np.tensordot(counts.astype(np.float64), self.expression_gram, axes=1)
        return np.linalg.lstsq(lhs, rhs, rcond=None)[0]

    def decode(self, identity_weights, expression_weights) -> np.ndarray:
        """w_id (N, R_id) and w_exp (N, R_exp) → maps (N, H, W) float32 mm: mean + C ×₁ w_id ×₂ w_exp."""
        wi, we = np.asarray(identity_weights), np.asarray(expression_weights)
        r_id, r_exp = self.core.shape[:2]
        if (
            wi.ndim != 2
            or wi.shape[1] != r_id
            or we.shape != (len(wi), r_exp)
            or {wi.dtype.kind, we.dtype.kind} - {*"iuf"}
        ):
            raise ShapeError(
                f"decode needs identity_weights (N, {r_id}) and expression_weights (N, {r_exp}), got "
                f"{wi.shape} and {we.shape}; use expression_weights() for the training expressions"
            )
        _finite_rows(np.concatenate([wi, we], axis=1), slice(None), "weight row", "values")
        pix, flat = self._pix(), self.core.reshape(r_id * r_exp, -1)
        out = np.zeros((len(wi), self.shape[0] * self.shape[1]), np.float32)
        for r in _row_chunks(len(wi), flat.shape[1]):
            outer = (wi[r, :, None] * we[r, None, :]).reshape(-1, r_id * r_exp).astype(np.float32)
            out[r][:, pix] = outer @ flat + self.mean_mm
        return out.reshape(len(wi), *self.shape)

    def fit_identity(self, maps, expression_indices) -> np.ndarray:
        """Identity weights w_id (R_id,) float64 of one new identity from its maps (K, H, W) mm in expressions (K,).

        Linear least squares over every used pixel of every map, min ‖mean + M_{e_k}ᵀ·w - x_k‖², with the known
        expression weights (the training expressions' rows of U_exp), solved through the R_id×R_id normal equations.
        """
        a = _maps(maps, 3, "(K, H, W)", self.shape)
        e = self._expressions(expression_indices, len(a))
        rhs = self._project(_flat(a, len(a)), e).sum(axis=0)
        return self._solve(np.bincount(e, minlength=len(self.expression_basis)), rhs)

    def reconstruct(self, maps, expression_indices) -> np.ndarray:
        """Held-out identities' maps (I', K, H, W) mm → (I', K, H, W) float32 mm.

        For each identity, w_id is fitted on all its K maps together (`fit_identity`) and each of its expressions
        decoded from it: the error of the model given the identity's whole expression set. `expression_indices` is
        (K,), shared by every identity, or (I', K).
        """
        a = _maps(maps, 4, "(I', K, H, W)", self.shape)
        ni, k = a.shape[:2]
        e = np.asarray(expression_indices)
        if e.ndim == 1:
            e = np.broadcast_to(e, (ni, len(e)))
        if e.shape != (ni, k):
            raise ShapeError(
                f"expression_indices must be (K,) = ({k},) or (I', K) = ({ni}, {k}) for maps of shape {a.shape}, "
                f"got shape {e.shape}; give one expression index per map"
            )
        e = self._expressions(e.reshape(-1), ni * k).reshape(ni, k)
        rhs = self._project(_flat(a, ni * k), e.reshape(-1)).reshape(ni, k, -1).sum(axis=1)
        ne = len(self.expression_basis)
        w = np.stack([self._solve(np.bincount(e[i], minlength=ne), rhs[i]) for i in range(ni)])
        return self._decode_indexed(np.repeat(w, k, axis=0), e.reshape(-1)).reshape(a.shape)

    def reconstruct_each(self, maps, expression_indices) -> np.ndarray:
        """Maps (N, H, W) mm in expressions (N,) → (N, H, W) float32 mm, w_id fitted on each map alone."""
        a = _maps(maps, 3, "(N, H, W)", self.shape)
        e = self._expressions(expression_indices, len(a))
        rhs = self._project(_flat(a, len(a)), e)
        w = np.empty_like(rhs)
        for ex in np.unique(e):
            rows = e == ex
            w[rows] = np.linalg.lstsq(self.expression_gram[ex], rhs[rows].T, rcond=None)[0].T
        return self._decode_indexed(w, e)

    def reconstruct_single(self, map_mm, expression_index: int) -> np.ndarray:
        """One map (H, W) mm in a known expression → (H, W) float32 mm, w_id fitted from this map alone.

        This is how the test RMSE of single maps is measured (the paper encodes one map at a time): the model must
        explain a map without the identity's other expressions. `reconstruct_each` does it for a batch.
        """
        m = _maps(map_mm, 2, "(H, W)", self.shape)
        return self.reconstruct_each(m[None], np.array([expression_index]))[0]


# ------------------------------------------------------------------------------------------------------------ RMSE


CORPUS_PCA_MAPS = 8000  # stored maps a PCA of a corpus is fitted on at most (7,200 training maps in corpus v3)


def corpus_pca(corpus, rows, latent: int, mask, seed: int = 0, max_maps: int = CORPUS_PCA_MAPS):
    """PCA-`latent` of a corpus' maps at `rows` (a seeded random `max_maps` of them when there are more), randomized
    SVD: the linear path of `train --basis` and the PCA baselines of `eval-fit`. Returns (PCABaseline, maps used)."""
    rows = np.sort(np.random.default_rng(seed).permutation(np.asarray(rows))[:max_maps])
    return PCABaseline.fit(corpus.maps(rows), latent, mask, solver="randomized", seed=seed), len(rows)


def per_map_rmse(pred, target, mask=None) -> np.ndarray:
    """RMSE (mm) of each map over the used pixels: pred, target (..., H, W) mm → (...,) float64."""
    p, t = np.asarray(pred), np.asarray(target)
    if p.shape != t.shape or p.ndim < 2 or p.dtype.kind not in "iuf" or t.dtype.kind not in "iuf" or 0 in p.shape:
        raise ShapeError(
            f"pred and target must be real (..., H, W) maps of the same shape, got {p.dtype} {p.shape} and "
            f"{t.dtype} {t.shape}; compare maps of the same size"
        )
    hw = (p.shape[-2], p.shape[-1])
    _, pix, pm = _pixels(mask, hw)
    lead = int(np.prod(p.shape[:-2], dtype=np.int64))
    p2, t2 = p.reshape(lead, -1), t.reshape(lead, -1)
    sq = np.empty(lead)
    for r in _row_chunks(lead, p2.shape[1]):
        d = p2[r][:, pix].astype(np.float64) - t2[r][:, pix]
        _require_finite(d, r.start, "pred - target of map", "values inside the mask")
        sq[r] = np.einsum("np,np->n", d, d)
    return np.sqrt(sq / pm).reshape(p.shape[:-2])


def rmse_mm(pred, target, mask=None) -> float:
    """RMSE (mm) of all used pixels of all maps pooled: sqrt(mean over maps and pixels of (pred - target)²).

    Every map has the same pixel count, so this is sqrt(mean of the per-map MSEs) — not the mean of
    `per_map_rmse`, which weighs the well-fitted maps more (it is <= this by Jensen's inequality).
    """
    return float(np.sqrt(np.mean(np.square(per_map_rmse(pred, target, mask)))))
