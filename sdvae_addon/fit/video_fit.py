"""Video tracking's maths (issue 19 §7): keyframes for the identity, one identity fitted jointly on them, per-frame
pose and expression with the identity fixed (each frame started from the last), a One-Euro filter over the
parameters, and frames without a face bridged by interpolation.

Conventions are image_fit's: x_cam = R(axis_angle) @ x_model_cm + translation_cm, pixels x right, y down.
A frame's parameters are a (6 + E,) vector: axis-angle (rad, 3), translation (cm, 3), expression (E, in [0, 1]).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ..errors import FitError, ShapeError
from .image_fit import (
    EXPRESSION_PRIOR,
    IDENTITY_PRIOR,
    JAW_WEIGHT,
    Camera,
    _axis_angle,
    fit_landmarks_2d,
    minimise,
    project,
)

FRAME_ITERATIONS = 20  # Levenberg-Marquardt steps per frame at most (warm started: 15 reach the optimum ±0.01 px)
TEMPORAL_PRIOR = 2e-3  # weight of |expression - the previous frame's|² (the filter does the rest)
POSE_DIMS = 6


@dataclasses.dataclass(frozen=True)
class IdentityFit:
    """The identity shared by every frame, fitted jointly on the keyframes."""

    identity: np.ndarray  # (I,) float64
    keyframes: tuple[int, ...]  # frame numbers
    params: np.ndarray  # (K, 6 + E) float64 each keyframe's pose and expression
    rmse_px: tuple[float, ...]  # (K,) each keyframe's landmark RMSE after the joint fit
    rmse_px_single: tuple[float, ...]  # (K,) the same after its own photo fit (its own identity)
    seconds: float


@dataclasses.dataclass(frozen=True)
class FrameFit:
    params: np.ndarray  # (6 + E,) float64
    rmse_px: float
    seconds: float


def frontal_asymmetry(landmarks_px: np.ndarray) -> float:
    """How far a face turns from the camera, from its 68 landmarks: |left - right| / eye span of the nose tip's
    horizontal distances to the outer eye corners (0 frontal; about 0.6 at 45° yaw)."""
    lm = np.asarray(landmarks_px, np.float64)
    left, right, nose = lm[36, 0], lm[45, 0], lm[30, 0]
    span = abs(right - left)
    return float(abs((nose - left) - (right - nose)) / max(span, 1e-6))


def light_score(luma: np.ndarray) -> float:
    """(H, W) float luminance in [0, 1] of the face's box -> 0 best: far from mid grey, clipped, or lit from one
    side is worse (sum of |mean - 0.45|, the clipped fraction and the left/right imbalance)."""
    a = np.asarray(luma, np.float64)
    if a.size == 0:
        return math.inf
    half = a.shape[1] // 2
    imbalance = abs(a[:, :half].mean() - a[:, half:].mean()) if half else 0.0
    clipped = float(((a < 0.02) | (a > 0.98)).mean())
    return float(abs(a.mean() - 0.45) + clipped + imbalance)


def choose_keyframes(frames: np.ndarray, asymmetry: np.ndarray, light: np.ndarray, count: int) -> list[int]:
    """Up to `count` frames for the identity: the most frontal and best lit (score = asymmetry + light), spread
    over the clip (no two closer than a 1/(2 count) share of the faced frames)."""
    frames = np.asarray(frames)
    score = np.asarray(asymmetry, np.float64) + np.asarray(light, np.float64)
    if len(frames) == 0:
        return []
    gap = max(1, len(frames) // (2 * max(count, 1)))
    chosen: list[int] = []
    for i in np.argsort(score, kind="stable"):
        if all(abs(int(i) - j) >= gap for j in chosen):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return sorted(int(frames[i]) for i in chosen)


def _data_weights(landmarks_px: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """A frame's (68, 2) target (NaN rows zeroed), (68,) weights summing to 1, the scale s² and the usable rows:
    image_fit's data term, mean of w |proj - target|² / s², s the landmarks' spread / 100."""
    lm = np.asarray(landmarks_px, np.float64)
    if lm.shape != (68, 2):
        raise ShapeError(f"expected (68, 2) landmarks in pixels, got {lm.shape}")
    ok = np.isfinite(lm).all(1)
    if ok.sum() < 20:
        raise FitError(f"only {ok.sum()} of 68 landmarks are usable; the fit needs at least 20")
    wk = np.where(ok, w, 0.0)
    spread = float(np.sqrt(((lm[ok] - lm[ok].mean(0)) ** 2).sum(1).mean()))
    return np.where(ok[:, None], lm, 0.0), wk / wk.sum(), (spread / 100.0) ** 2, ok


def landmark_weights() -> np.ndarray:
    """(68,) image_fit's default weights: 1, the jaw line JAW_WEIGHT."""
    w = np.ones(68)
    w[:17] = JAW_WEIGHT
    return w


def _logit(e: np.ndarray):
    import torch

    return torch.logit(torch.from_numpy(np.clip(np.asarray(e, np.float64), 0.02, 0.98)))


def fit_identity(model, landmarks_px: list[np.ndarray], expressions0: list[np.ndarray], camera: Camera,
                 frames: list[int], iterations: int = 60) -> IdentityFit:  # fmt: skip
    """One identity for K keyframes: each keyframe's photo fit first (pose, its own identity, expression), then
    a joint LBFGS over the shared identity and every keyframe's pose and expression.

    Args:
        landmarks_px: K arrays (68, 2), pixels; expressions0: K arrays (E,) MediaPipe's scores mapped to ICT.
    Energy: Σ_k data_k + IDENTITY_PRIOR |id|² + EXPRESSION_PRIOR Σ_k |e_k - e0_k|² (image_fit's terms).
    """
    import torch

    if not landmarks_px:
        raise FitError("no keyframe with a face: the identity cannot be fitted (is there a face in the frames?)")
    t0 = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 68 points a frame: threads cost more than they give (image_fit measured 30x)
    try:
        singles = [fit_landmarks_2d(model, lm, camera, expression0=e0, iterations=iterations)
                   for lm, e0 in zip(landmarks_px, expressions0, strict=True)]  # fmt: skip
        lv = np.asarray(model.landmark_vertices, np.int64)
        neutral = torch.from_numpy(model.neutral_cm[lv].astype(np.float64))
        id_basis = torch.from_numpy(model.identity_basis_cm[:, lv].astype(np.float64))
        ex_basis = torch.from_numpy(model.expression_basis_cm[:, lv].astype(np.float64))
        data = []
        for lm in landmarks_px:
            target, wk, s2, ok = _data_weights(lm, landmark_weights())
            data.append((torch.from_numpy(target), torch.from_numpy(wk), s2, ok))
        ident = torch.from_numpy(np.mean([s.identity for s in singles], 0)).requires_grad_(True)
        rvs = [torch.from_numpy(_axis_angle(s.rotation)).requires_grad_(True) for s in singles]
        trs = [torch.from_numpy(s.translation_cm.copy()).requires_grad_(True) for s in singles]
        logits = [_logit(s.expression).clone().requires_grad_(True) for s in singles]
        e0s = [torch.from_numpy(np.clip(np.asarray(e, np.float64), 0, 1)) for e in expressions0]

        def points(k):
            from .image_fit import rodrigues

            shape = neutral + torch.einsum("i,ikd->kd", ident, id_basis)
            shape = shape + torch.einsum("e,ekd->kd", torch.sigmoid(logits[k]), ex_basis)
            return shape @ rodrigues(rvs[k]).T + trs[k]

        def energy():
            total = IDENTITY_PRIOR * (ident**2).sum()
            for k, (target, wt, s2, _) in enumerate(data):
                total = total + (wt * ((project(points(k), camera) - target) ** 2).sum(-1)).sum() / s2
                total = total + EXPRESSION_PRIOR * ((torch.sigmoid(logits[k]) - e0s[k]) ** 2).sum()
            return total

        minimise([ident, *rvs, *trs, *logits], energy, iterations, rounds=3)
        with torch.no_grad():
            rmse, params = [], []
            for k, (target, _, _, ok) in enumerate(data):
                proj = project(points(k), camera).numpy()
                rmse.append(float(np.sqrt(((proj[ok] - target.numpy()[ok]) ** 2).sum(1).mean())))
                params.append(np.concatenate([rvs[k].numpy(), trs[k].numpy(), torch.sigmoid(logits[k]).numpy()]))
        if not np.isfinite(params).all():
            raise FitError("the joint identity fit diverged: check the focal length (--focal-mm)")
    finally:
        torch.set_num_threads(threads)
    return IdentityFit(ident.detach().numpy().copy(), tuple(int(f) for f in frames), np.array(params),
                       tuple(rmse), tuple(s.rmse_px for s in singles), time.perf_counter() - t0)  # fmt: skip


class FrameFitter:
    """Per-frame pose and expression with the identity fixed: `fitter(landmarks, e0, init)` -> FrameFit.

    Levenberg-Marquardt in numpy with the analytic Jacobian (136 residuals, 6 + E unknowns): about 10 steps of
    well under a millisecond each, where LBFGS through torch spent ~3 ms of overhead per energy evaluation.
    The rotation is updated by a left multiplication exp([δw]) R; the expression is kept in [0, 1] by clipping.
    """

    def __init__(self, model, identity: np.ndarray, camera: Camera, iterations: int = FRAME_ITERATIONS):
        lv = np.asarray(model.landmark_vertices, np.int64)
        ident = np.asarray(identity, np.float64)
        self.base = model.neutral_cm[lv].astype(np.float64) + np.einsum("i,ikd->kd", ident,
                                                                         model.identity_basis_cm[:, lv])  # fmt: skip
        self.ex_basis = model.expression_basis_cm[:, lv].astype(np.float64)  # (E, 68, 3)
        self.w, self.camera, self.iterations = landmark_weights(), camera, int(iterations)
        self.num_expressions = int(model.num_expressions)

    def _residuals(self, r, t, e, target, sw, e0, eprev, jacobian: bool):
        """(R,) residuals whose squares sum to the energy, and with `jacobian` their (R, 6 + E) derivatives by
        (δw, t, e)."""
        cam = self.camera
        x = self.base + np.einsum("e,ekd->kd", e, self.ex_basis)
        rx = x @ r.T
        p = rx + t
        d = -p[:, 2]
        proj = np.stack([cam.cx_px + cam.focal_px * p[:, 0] / d, cam.cy_px - cam.focal_px * p[:, 1] / d], 1)
        res = np.concatenate([(sw[:, None] * (proj - target)).ravel(), math.sqrt(EXPRESSION_PRIOR) * (e - e0),
                              math.sqrt(TEMPORAL_PRIOR) * (e - eprev)])  # fmt: skip
        if not jacobian:
            return res, None
        f = cam.focal_px
        jp = np.zeros((len(p), 2, 3))
        jp[:, 0, 0] = f / d
        jp[:, 0, 2] = f * p[:, 0] / d**2
        jp[:, 1, 1] = -f / d
        jp[:, 1, 2] = -f * p[:, 1] / d**2
        jp *= sw[:, None, None]
        skew = np.zeros((len(p), 3, 3))  # -[rx]x: d(δw x rx)/dδw
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = rx[:, 2], -rx[:, 1], rx[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -rx[:, 2], rx[:, 1], -rx[:, 0]
        jw = jp @ skew
        je = np.einsum("kab,jkb->kaj", jp, self.ex_basis @ r.T)
        n_e = self.num_expressions
        jac = np.zeros((len(res), POSE_DIMS + n_e))
        jac[: 2 * len(p)] = np.concatenate([jw, jp, je], 2).reshape(2 * len(p), -1)
        jac[2 * len(p) : 2 * len(p) + n_e, POSE_DIMS:] = math.sqrt(EXPRESSION_PRIOR) * np.eye(n_e)
        jac[2 * len(p) + n_e :, POSE_DIMS:] = math.sqrt(TEMPORAL_PRIOR) * np.eye(n_e)
        return res, jac

    def __call__(self, landmarks_px: np.ndarray, expression0: np.ndarray, init: np.ndarray) -> FrameFit:
        """Fit one frame from `init` (6 + E,) — the previous frame's parameters — with image_fit's energy plus a
        temporal term: data + EXPRESSION_PRIOR |e - e0|² + TEMPORAL_PRIOR |e - e_init|²."""
        from scipy.spatial.transform import Rotation

        t0 = time.perf_counter()
        target, w, s2, ok = _data_weights(landmarks_px, self.w)
        init = np.asarray(init, np.float64)
        if init.shape != (POSE_DIMS + self.num_expressions,):
            raise ShapeError(f"expected ({POSE_DIMS + self.num_expressions},) initial parameters, got {init.shape}")
        sw = np.sqrt(w / s2)
        e0 = np.clip(np.asarray(expression0, np.float64), 0.0, 1.0)
        eprev = np.clip(init[POSE_DIMS:], 0.0, 1.0)
        r, t, e = Rotation.from_rotvec(init[:3]).as_matrix(), init[3:6].copy(), eprev.copy()
        res, jac = self._residuals(r, t, e, target, sw, e0, eprev, True)
        energy, lam = float(res @ res), 1e-3
        for _ in range(self.iterations):
            g = jac.T @ res
            # active set: an expression held at 0 or 1 by the gradient stays out of the step (clipping it instead
            # bends the step and LM zigzags along the bound)
            ge, ee = g[POSE_DIMS:], e
            free = np.concatenate([np.ones(POSE_DIMS, bool), ~(((ee <= 0.0) & (ge > 0)) | ((ee >= 1.0) & (ge < 0)))])
            h = jac[:, free].T @ jac[:, free]
            step = np.zeros(len(g))
            step[free] = np.linalg.solve(h + lam * (np.diag(np.diag(h)) + 1e-9 * np.eye(len(h))), -g[free])
            r1 = Rotation.from_rotvec(step[:3]).as_matrix() @ r
            t1, e1 = t + step[3:6], np.clip(e + step[POSE_DIMS:], 0.0, 1.0)
            res1, _ = self._residuals(r1, t1, e1, target, sw, e0, eprev, False)
            energy1 = float(res1 @ res1)
            if energy1 < energy:
                done = energy - energy1 < 1e-6 * energy
                r, t, e, energy, lam = r1, t1, e1, energy1, max(lam / 3.0, 1e-9)
                if done:
                    break
                res, jac = self._residuals(r, t, e, target, sw, e0, eprev, True)
            else:
                lam *= 4.0
                if lam > 1e6:  # no step along the gradient lowers the energy: converged
                    break
        params = np.concatenate([Rotation.from_matrix(r).as_rotvec(), t, e])
        if not np.isfinite(params).all():
            raise FitError("a frame's fit diverged (non-finite parameters)")
        x = (self.base + np.einsum("e,ekd->kd", e, self.ex_basis)) @ r.T + t
        proj = project(x, self.camera)
        rmse = float(np.sqrt(((proj[ok] - target[ok]) ** 2).sum(1).mean()))
        return FrameFit(params, rmse, time.perf_counter() - t0)


def one_euro(times_s: np.ndarray, values: np.ndarray, min_cutoff_hz: float = 1.0, beta: float = 0.5,
             d_cutoff_hz: float = 1.0) -> np.ndarray:  # fmt: skip
    """The One-Euro filter (Casiez et al., CHI 2012) along axis 0: (N,) times in seconds, (N, D) values -> (N, D).

    Each column is low-passed with a cutoff that rises with its filtered speed: min_cutoff_hz + beta |dx/dt|, so
    slow jitter is smoothed and fast moves keep up. Uneven times (gaps where no face was found) are handled by
    each step's own dt."""
    t = np.asarray(times_s, np.float64)
    x = np.asarray(values, np.float64)
    if x.ndim == 1:
        return one_euro(t, x[:, None], min_cutoff_hz, beta, d_cutoff_hz)[:, 0]
    if t.shape != (x.shape[0],):
        raise ShapeError(f"one_euro needs (N,) times for (N, D) values, got {t.shape} and {x.shape}")
    out = np.empty_like(x)
    if len(x) == 0:
        return out

    def alpha(cutoff, dt):
        tau = 1.0 / (2.0 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    out[0] = x[0]
    dx = np.zeros(x.shape[1])
    for i in range(1, len(x)):
        dt = max(t[i] - t[i - 1], 1e-6)
        a_d = alpha(d_cutoff_hz, dt)
        dx = a_d * (x[i] - out[i - 1]) / dt + (1.0 - a_d) * dx
        a = alpha(min_cutoff_hz + beta * np.abs(dx), dt)
        out[i] = a * x[i] + (1.0 - a) * out[i - 1]
    return out


def one_euro_zero_phase(times_s: np.ndarray, values: np.ndarray, min_cutoff_hz: float = 1.0, beta: float = 0.5,
                        d_cutoff_hz: float = 1.0) -> np.ndarray:  # fmt: skip
    """The One-Euro filter run forwards, then backwards over its output (offline: no lag, twice the smoothing)."""
    t = np.asarray(times_s, np.float64)
    forward = one_euro(t, values, min_cutoff_hz, beta, d_cutoff_hz)
    return one_euro(-t[::-1], forward[::-1], min_cutoff_hz, beta, d_cutoff_hz)[::-1].copy()


def single_thread():
    """A context in which numpy's BLAS runs on one thread: 59-unknown solves are 5-10x slower with thread
    hand-offs on a busy 2-core machine (measured 37 -> 6.5 ms a frame)."""
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(1)


def bridge(frames: np.ndarray, found: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(N, 6 + E) parameters with the rows where `found` is False filled in: rotations by spherical interpolation
    between the nearest found frames, translation and expression linearly; before the first and after the last
    found frame, held. FitError when no frame has a face."""
    from scipy.spatial.transform import Rotation, Slerp

    f = np.asarray(frames, np.float64)
    found = np.asarray(found, bool)
    p = np.array(params, np.float64)
    if not found.any():
        raise FitError("no frame has a face: nothing to track")
    if found.all():
        return p
    known = f[found]
    q = np.clip(f, known[0], known[-1])
    for d in range(3, p.shape[1]):
        p[:, d] = np.interp(q, known, p[found, d])
    if found.sum() == 1:
        p[:, :3] = p[found, :3][0]
    else:
        p[:, :3] = Slerp(known, Rotation.from_rotvec(p[found, :3]))(q).as_rotvec()
    return p


def posed_landmarks_px(model, identity: np.ndarray, params: np.ndarray, camera: Camera) -> np.ndarray:
    """(68, 2) the model's landmarks projected for one frame's parameters."""
    from scipy.spatial.transform import Rotation

    lv = np.asarray(model.landmark_vertices, np.int64)
    shape = (model.neutral_cm[lv].astype(np.float64) + np.einsum("i,ikd->kd", identity, model.identity_basis_cm[:, lv])
             + np.einsum("e,ekd->kd", params[POSE_DIMS:], model.expression_basis_cm[:, lv]))  # fmt: skip
    cam = shape @ Rotation.from_rotvec(params[:3]).as_matrix().T + params[3:6]
    return project(cam, camera)
