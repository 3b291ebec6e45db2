"""The similarity between the face model (cm) and a scan (its own unit): Umeyama with outlier rejection, and the
scan's unit read off the fitted scale."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import FitError, UnitsError

# Scan units per face-model centimetre for each unit a scan may come in.
UNITS_PER_CM = {"mm": 10.0, "cm": 1.0, "m": 0.01}
# A real face may be this much larger or smaller than the face model's mean before a unit guess is refused.
UNIT_TOLERANCE = 1.45
MIN_LANDMARKS = 6


@dataclasses.dataclass(frozen=True)
class Similarity:
    """x_scan = scale · rotation @ x_model + translation (model in cm, scan in its own unit)."""

    scale: float  # scan units per cm
    rotation: np.ndarray  # (3, 3) proper rotation
    translation: np.ndarray  # (3,) scan units

    def apply(self, x_cm: np.ndarray) -> np.ndarray:
        """(..., 3) model-space cm -> scan space."""
        return self.scale * np.asarray(x_cm) @ self.rotation.T + self.translation

    def inverse_apply(self, x_scan: np.ndarray) -> np.ndarray:
        """(..., 3) scan space -> model-space cm."""
        return (np.asarray(x_scan) - self.translation) @ self.rotation / self.scale

    def compose(self, inner: Similarity) -> Similarity:
        """self ∘ inner: apply `inner` first."""
        return Similarity(
            self.scale * inner.scale,
            self.rotation @ inner.rotation,
            self.scale * self.rotation @ inner.translation + self.translation,
        )

    def to_dict(self) -> dict:
        return {"scale_units_per_cm": float(self.scale), "rotation": self.rotation.tolist(),
                "translation_units": self.translation.tolist()}  # fmt: skip


def umeyama(src: np.ndarray, dst: np.ndarray, weights=None, with_scale: bool = True) -> Similarity:
    """Least-squares similarity dst ≈ s R src + t (Umeyama 1991), optionally weighted: src, dst (K, 3)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a  # (3, 3)
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[-1] = -1.0
    rot = u @ np.diag(e) @ vt
    var_s = float(w @ (a * a).sum(axis=1))
    scale = float((d * e).sum() / var_s) if with_scale else 1.0
    return Similarity(scale, rot, mu_d - scale * rot @ mu_s)


@dataclasses.dataclass(frozen=True)
class RobustAlignment:
    similarity: Similarity
    inliers: np.ndarray  # (K,) bool over the given landmarks (False for unknown ones)
    residual_cm: np.ndarray  # (K,) distance after alignment in model cm (NaN for unknown)


def robust_similarity(model_cm: np.ndarray, scan_pts: np.ndarray, seed: int = 0) -> RobustAlignment:
    """Similarity from corresponding landmarks with outlier rejection: the best of random minimal subsets
    (RANSAC on 4 points, scored by a truncated loss), then iteratively reweighted Umeyama on the inliers.

    model_cm (K, 3) cm; scan_pts (K, 3) in the scan's unit, NaN rows unknown. Raises FitError with fewer than
    MIN_LANDMARKS known points or when no consistent subset exists.
    """
    known = np.isfinite(scan_pts).all(axis=1)
    if known.sum() < MIN_LANDMARKS:
        raise FitError(
            f"only {int(known.sum())} of 68 landmarks are known; the fit needs at least {MIN_LANDMARKS} "
            "(eye corners, nose tip, mouth corners, chin): give a landmarks file with --landmarks"
        )
    idx = np.flatnonzero(known)
    src, dst = model_cm[idx], scan_pts[idx]
    face_size_cm = float(np.linalg.norm(np.ptp(src, axis=0)))
    thresh = 0.08 * face_size_cm  # an inlier lies within about 1.5-2 cm of its model point after alignment
    rng = np.random.default_rng(seed)
    best, best_cost = None, math.inf
    for trial in range(200):
        pick = np.arange(len(idx)) if trial == 0 else rng.choice(len(idx), size=4, replace=False)
        if np.linalg.matrix_rank(src[pick] - src[pick].mean(0), tol=1e-3 * face_size_cm) < 3:
            continue
        sim = umeyama(src[pick], dst[pick])
        if not (sim.scale > 0 and np.isfinite(sim.scale)):
            continue
        r = np.linalg.norm(sim.inverse_apply(dst) - src, axis=1)
        cost = np.minimum(r, thresh).sum()
        if cost < best_cost:
            best, best_cost = sim, cost
    if best is None:
        raise FitError("the landmarks are degenerate (collinear or coincident): check the landmarks file")
    sim = best
    for _ in range(5):
        r = np.linalg.norm(sim.inverse_apply(dst) - src, axis=1)
        inl = r < max(thresh, 2.5 * 1.4826 * float(np.median(r)))
        inl = inl if inl.sum() >= MIN_LANDMARKS else r <= np.sort(r)[MIN_LANDMARKS - 1]
        sim = umeyama(src[inl], dst[inl])
    r = np.linalg.norm(sim.inverse_apply(dst) - src, axis=1)
    inliers = np.zeros(len(model_cm), bool)
    inliers[idx] = r < thresh
    if inliers.sum() < MIN_LANDMARKS:
        raise FitError(
            f"only {int(inliers.sum())} landmarks agree with a face shape (median misfit {np.median(r):.2f} cm): "
            "the landmarks are wrong or in another order than Multi-PIE's 68; give a corrected landmarks file"
        )
    residual = np.full(len(model_cm), np.nan)
    residual[idx] = r
    return RobustAlignment(sim, inliers, residual)


@dataclasses.dataclass(frozen=True)
class Units:
    name: str  # "mm", "cm", "m" or "face"
    mm_per_unit: float  # millimetres per scan unit
    metric: bool  # True: the scale is known (the fit keeps it); False ("face"): the face model's size sets it
    guessed: bool


def resolve_units(scale_units_per_cm: float, units: str = "auto") -> Units:
    """The scan's unit from the landmark similarity's scale (scan units per model cm).

    "auto" picks mm, cm or m when the implied face is within UNIT_TOLERANCE of the model's size, else raises
    UnitsError; a declared metric unit is checked the same way; "face" trusts the face model's size.
    """
    s = float(scale_units_per_cm)
    if units == "face":
        return Units("face", 10.0 / s, False, False)
    ratios = {u: s / per_cm for u, per_cm in UNITS_PER_CM.items()}  # face size relative to the model's, per unit
    if units == "auto":
        fits = [u for u, r in ratios.items() if 1 / UNIT_TOLERANCE <= r <= UNIT_TOLERANCE]
        if fits:
            return Units(fits[0], 10.0 / UNITS_PER_CM[fits[0]], True, True)
        shown = ", ".join(f"{r:.3g}× in {u}" for u, r in ratios.items())
        raise UnitsError(
            f"cannot guess the scan's unit: its face would be {shown} the size of a real face; pass --units "
            "mm|cm|m, or --units face for a scan without a real unit (the face model's size then sets the scale)"
        )
    r = ratios[units]
    if not 1 / (2 * UNIT_TOLERANCE) <= r <= 2 * UNIT_TOLERANCE:
        raise UnitsError(
            f"with --units {units} the scan's face would be {r:.3g}× the size of a real face: check the unit "
            "(or use --units auto, or --units face for a scan without a real unit)"
        )
    return Units(units, 10.0 / UNITS_PER_CM[units], True, False)
