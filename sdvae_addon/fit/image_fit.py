"""The large-scale photo fit (paper §4.2): a perspective camera, the head's pose, 100 identity and 53 expression
coefficients of the face model from 68 landmarks in pixels, by LBFGS in torch.

Camera convention (OpenGL-like): x_cam = R @ x_model_cm + t, the camera at the origin looking along -z, x right,
y up; a point projects to u = cx + f x / -z, v = cy - f y / -z (pixels, x right, y down). R comes from an
axis-angle vector. The focal length in pixels is focal_mm / 36 mm × the picture's longer side (a full-frame
sensor's width); without EXIF or an option, 50 mm-equivalent.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np

from ..errors import FitError, ShapeError

log = logging.getLogger(__name__)

SENSOR_MM = 36.0
DEFAULT_FOCAL_MM = 50.0
JAW_WEIGHT = 0.5  # Multi-PIE 0-16 follow the cheek's silhouette, which fixed vertices only approximate
IDENTITY_PRIOR = 1e-3  # weight of |identity|² (ICT's identity coefficients are unit-variance)
EXPRESSION_PRIOR = 2e-3  # weight of |expression - MediaPipe's initial scores|²
START_YAWS_DEG = (-35.0, 0.0, 35.0)  # pose-only starts; the best is kept


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera in pixels (x right, y down) for a picture of width × height."""

    focal_px: float
    cx_px: float
    cy_px: float
    width: int
    height: int

    @classmethod
    def for_picture(cls, width: int, height: int, focal_mm: float | None = None) -> Camera:
        f_mm = DEFAULT_FOCAL_MM if focal_mm is None else float(focal_mm)
        if not (math.isfinite(f_mm) and 1.0 <= f_mm <= 2000.0):
            raise ShapeError(f"focal length {f_mm} mm is outside 1-2000 mm (36 mm-sensor equivalent)")
        return cls(f_mm / SENSOR_MM * max(width, height), width / 2.0, height / 2.0, int(width), int(height))

    @property
    def focal_mm(self) -> float:
        return self.focal_px / max(self.width, self.height) * SENSOR_MM

    def as_dict(self) -> dict:
        return {"focal_px": self.focal_px, "focal_mm_36": self.focal_mm, "cx_px": self.cx_px, "cy_px": self.cy_px,
                "width": self.width, "height": self.height}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class LandmarkFit:
    """The large-scale fit: camera, pose, identity, expression, and how well the landmarks agree."""

    camera: Camera
    rotation: np.ndarray  # (3, 3) float64, model -> camera
    translation_cm: np.ndarray  # (3,) float64
    identity: np.ndarray  # (I,) float64
    expression: np.ndarray  # (E,) float64 in [0, 1]
    landmarks_px: np.ndarray  # (68, 2) the fitted model's projected landmarks
    rmse_px_before: float  # the neutral face in the best rigid start pose
    rmse_px: float
    seconds: dict[str, float]


def minimise(params, energy, iterations: int, rounds: int = 1):
    """LBFGS (strong Wolfe, 20 pairs of history) on `energy()` over the tensors `params`, `rounds` restarts of
    `iterations` iterations each (a restart drops the curvature pairs, which helps after large early steps)."""
    import torch

    opt = torch.optim.LBFGS(params, lr=1, max_iter=iterations, line_search_fn="strong_wolfe", history_size=20)

    def closure():
        opt.zero_grad()
        loss = energy()
        loss.backward()
        return loss

    for _ in range(rounds):
        opt.step(closure)


def rodrigues(w):
    """(3,) axis-angle torch tensor (radians) -> (3, 3) rotation, differentiable also at w = 0."""
    import torch

    theta2 = (w * w).sum()
    theta = torch.sqrt(theta2 + 1e-12)
    k = torch.zeros(3, 3, dtype=w.dtype)
    k = torch.stack([torch.stack([k[0, 0], -w[2], w[1]]), torch.stack([w[2], k[1, 1], -w[0]]),
                     torch.stack([-w[1], w[0], k[2, 2]])])  # fmt: skip
    a = torch.where(theta2 > 1e-8, torch.sin(theta) / theta, 1.0 - theta2 / 6.0)
    b = torch.where(theta2 > 1e-8, (1.0 - torch.cos(theta)) / theta2, 0.5 - theta2 / 24.0)
    return torch.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def project(points_cam, camera: Camera):
    """(..., 3) camera-space points (cm, torch or numpy) -> (..., 2) pixels."""
    depth = -points_cam[..., 2]
    u = camera.cx_px + camera.focal_px * points_cam[..., 0] / depth
    v = camera.cy_px - camera.focal_px * points_cam[..., 1] / depth
    lib = np if isinstance(points_cam, np.ndarray) else __import__("torch")
    return lib.stack([u, v], -1)


def rotation_about_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _axis_angle(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def fit_landmarks_2d(model, landmarks_px: np.ndarray, camera: Camera, expression0: np.ndarray | None = None,
                     landmark_vertices: np.ndarray | None = None, iterations: int = 60,
                     weights: np.ndarray | None = None) -> LandmarkFit:  # fmt: skip
    """Fit pose, identity and expression so that the model's landmark vertices project onto `landmarks_px`.

    Args:
        model: the face model (its identity and expression bases, cm).
        landmarks_px: (68, 2) float pixels (x right, y down); NaN rows are ignored.
        camera: the picture's camera (focal fixed).
        expression0: (E,) initial expression in [0, 1] (MediaPipe's blendshape scores), also the prior's centre.
        landmark_vertices: (68,) the model's vertices (default: the model's own landmark vertices).
        weights: (68,) per-landmark weights (default: 1, the jaw line JAW_WEIGHT).
    Energy: mean over landmarks of w |proj - target|² / s² + IDENTITY_PRIOR |id|² + EXPRESSION_PRIOR |e - e0|²,
    s the landmarks' spread / 100 (the data term is in hundredths of the face's size, so the priors weigh the
    same on any resolution); expression = sigmoid of free variables, so it stays in [0, 1].
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 68 points: thread hand-offs cost 30x the arithmetic (measured 85 -> 2.6 ms a step)
    try:
        return _fit(model, landmarks_px, camera, expression0, landmark_vertices, iterations, weights)
    finally:
        torch.set_num_threads(threads)


def _fit(model, landmarks_px, camera, expression0, landmark_vertices, iterations, weights) -> LandmarkFit:
    import torch

    lm = np.asarray(landmarks_px, dtype=np.float64)
    if lm.shape != (68, 2):
        raise ShapeError(f"expected (68, 2) landmarks in pixels, got {lm.shape}")
    ok = np.isfinite(lm).all(axis=1)
    if ok.sum() < 20:
        raise FitError(f"only {ok.sum()} of 68 landmarks are usable; the fit needs at least 20")
    lv = np.asarray(model.landmark_vertices if landmark_vertices is None else landmark_vertices, dtype=np.int64)
    w = np.ones(68) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights is None:
        w[:17] = JAW_WEIGHT
    w = np.where(ok, w, 0.0)
    w = w / w.sum()
    e0 = np.zeros(model.num_expressions) if expression0 is None else np.asarray(expression0, dtype=np.float64)
    if e0.shape != (model.num_expressions,):
        raise ShapeError(f"expected ({model.num_expressions},) initial expression, got {e0.shape}")
    e0 = np.clip(e0, 0.0, 1.0)

    dt = torch.float64
    neutral = torch.from_numpy(model.neutral_cm[lv].astype(np.float64))
    id_basis = torch.from_numpy(model.identity_basis_cm[:, lv].astype(np.float64))  # (I, 68, 3)
    ex_basis = torch.from_numpy(model.expression_basis_cm[:, lv].astype(np.float64))  # (E, 68, 3)
    target = torch.from_numpy(np.where(ok[:, None], lm, 0.0))
    wt = torch.from_numpy(w)
    spread = float(np.sqrt(((lm[ok] - lm[ok].mean(0)) ** 2).sum(1).mean()))
    s2 = (spread / 100.0) ** 2
    e0_t = torch.from_numpy(e0)

    def shape(identity, expression):
        return neutral + torch.einsum("i,ikd->kd", identity, id_basis) + torch.einsum("e,ekd->kd", expression, ex_basis)

    def data_term(points):
        return (wt * ((project(points, camera) - target) ** 2).sum(-1)).sum() / s2

    times = {}
    t0 = time.perf_counter()
    # Rigid starts: the neutral-plus-initial-expression face at the depth that matches the landmarks' spread.
    base = shape(torch.zeros(model.num_identities, dtype=dt), e0_t).detach()
    centred = base - base.mean(0)
    model_spread = float(torch.sqrt((centred[:, :2] ** 2).sum(1).mean()))
    depth = camera.focal_px * model_spread / spread
    centre = lm[ok].mean(0)
    xy = [(centre[0] - camera.cx_px) * depth / camera.focal_px, -(centre[1] - camera.cy_px) * depth / camera.focal_px]
    best = None
    for yaw in START_YAWS_DEG:
        rv = torch.tensor(_axis_angle(rotation_about_y(yaw)), dtype=dt, requires_grad=True)
        tr = torch.tensor([xy[0], xy[1], -depth], dtype=dt) - torch.tensor(rotation_about_y(yaw)) @ base.mean(0)
        tr = tr.clone().requires_grad_(True)
        opt = torch.optim.LBFGS([rv, tr], lr=1, max_iter=30, line_search_fn="strong_wolfe")

        def rigid(opt=opt, rv=rv, tr=tr):
            opt.zero_grad()
            loss = data_term(base @ rodrigues(rv).T + tr)
            loss.backward()
            return loss

        opt.step(rigid)
        with torch.no_grad():
            loss = float(data_term(base @ rodrigues(rv).T + tr))
        if best is None or loss < best[0]:
            best = (loss, rv.detach().clone(), tr.detach().clone())
    _, rv0, tr0 = best
    with torch.no_grad():
        before = _rmse(project(base @ rodrigues(rv0).T + tr0, camera).numpy(), lm, ok)
    times["pose"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rv = rv0.clone().requires_grad_(True)
    tr = tr0.clone().requires_grad_(True)
    ident = torch.zeros(model.num_identities, dtype=dt, requires_grad=True)
    logit = torch.logit(torch.from_numpy(np.clip(e0, 0.02, 0.98))).clone().requires_grad_(True)

    def energy():
        expr = torch.sigmoid(logit)
        pts = shape(ident, expr) @ rodrigues(rv).T + tr
        return data_term(pts) + IDENTITY_PRIOR * (ident**2).sum() + EXPRESSION_PRIOR * ((expr - e0_t) ** 2).sum()

    minimise([rv, tr, ident, logit], energy, iterations, rounds=3)
    with torch.no_grad():
        expr = torch.sigmoid(logit)
        pts = shape(ident, expr) @ rodrigues(rv).T + tr
        proj = project(pts, camera).numpy()
        r = rodrigues(rv).numpy()
    if not np.isfinite(proj).all():
        raise FitError("the landmark fit diverged (non-finite projection): check the focal length and landmarks")
    times["shape"] = time.perf_counter() - t0
    return LandmarkFit(
        camera=camera, rotation=r, translation_cm=tr.detach().numpy().copy(), identity=ident.detach().numpy().copy(),
        expression=expr.numpy().copy(), landmarks_px=proj, rmse_px_before=before, rmse_px=_rmse(proj, lm, ok),
        seconds=times,
    )  # fmt: skip


def _rmse(a: np.ndarray, b: np.ndarray, ok: np.ndarray) -> float:
    return float(np.sqrt(((a[ok] - b[ok]) ** 2).sum(1).mean()))


def posed_vertices(model, fit: LandmarkFit) -> np.ndarray:
    """(V, 3) float64 the fitted face in camera space, cm."""
    v = np.asarray(model.vertices(fit.identity.astype(np.float32), fit.expression.astype(np.float32)), np.float64)
    return v @ fit.rotation.T + fit.translation_cm
