"""Automatic scan landmarks: render the scan (Blender), find MediaPipe's 478 points, map them to the face model's
68 landmark vertices with the project's table, lift them onto the scan by ray casting.

Any pose: the scan is rendered from the six axis directions (and, if no face is found there, the eight cube
diagonals); each picture is tried at four roll angles (the picture turned by 90°, which is the camera rolled about
its axis). Every view whose face-detector score passes is landmarked, lifted to 3D and checked for plausibility
against the face model's own landmark layout (a similarity fit: residual, facing the camera, enough points).
The best plausible view gives the head's pose; the scan is rendered once more from the face's own frontal,
upright direction, framed on the face, and that view's landmarks are the answer when they are plausible too.

The rendering is the Blender layer's (`bridge/scan_render.py`, passed in as `renderer` or loaded by path): this
module never imports bpy. Units: whatever the scan's are (points come back in the scan's space).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..errors import LandmarkError, MissingDependencyError, ShapeError
from .mediapipe_model import NUM_POINTS, FaceFinder
from .raycast import first_hits_along_minus_z

log = logging.getLogger(__name__)

TABLE_PATH = Path(__file__).with_name("mediapipe_to_ict68.json")  # scans: grey renders, frontal
PHOTO_TABLE_PATH = Path(__file__).with_name("mediapipe_to_ict68_photo.json")  # photos: eyes, brows, any pose
NUM_LANDMARKS = 68
SIZE_PX = 512
SEARCH_SIZE_PX = 256  # the search views only give the pose: half the render time of 512²
FACE_HALF_EXTENT_CM = 15.0  # the refined view frames the face ±15 cm around its landmarks' centre
MAX_RESIDUAL_CM = 1.2  # plausibility: RMS distance to the model's landmark layout after a similarity fit
MAX_FINAL_RESIDUAL_CM = 1.0  # the same for the frontal view (measured on faces: 0.3-0.6 cm)
MIN_FACING = 0.5  # plausibility: cos(angle) between the face's forward axis and the direction to the camera
MIN_FOUND = 48  # plausibility: landmarks whose ray hit the scan
HYPOTHESES_PER_STAGE = 6  # views landmarked per search stage (best detector scores first)
COARSE_TRIM = 0.4  # a search view's pose comes from the 60 % of landmarks that fit best (profiles hide the rest)
COARSE_MIN_FACING = 0.0  # a search view may see the face from the side: the frontal re-render fixes that
FINAL_TRIM = 0.15  # the frontal view's pose: from the 85 % of landmarks that fit best
MIN_HIT_COS = 0.2  # a jaw-line landmark whose ray grazes the surface (beyond 78°) is dropped: its depth is unreliable
JAW_LINE = np.arange(68) < 17  # Multi-PIE 0-16
OUTLIER_CM = 2.0  # a lifted landmark this far from the fitted layout is dropped (found False)
REFINEMENTS = 3  # search hypotheses refined at most, best score first
REFINE_AGAIN_DEG = 8.0  # a frontal view whose landmarks turn the face by more than this is rendered again

# A renderer: (vertices (N, 3), triangles (F, 3), views, size_px) -> one (S, S, 3) uint8 RGB picture per view.
Renderer = Callable[[np.ndarray, np.ndarray, Sequence["OrthoView"], int], list[np.ndarray]]
NO_FACE_ADVICE = (
    "give the landmarks as a file instead (`--landmarks FILE`: 68 x 3 points in the scan's space, Multi-PIE order; "
    "in Blender, the operator's Landmarks File)"
)


@dataclasses.dataclass(frozen=True)
class OrthoView:
    """An orthographic camera: view = R @ scan + t (x right, y up, the camera on +z looking along -z)."""

    view_from_scan: np.ndarray  # (4, 4) float64, rigid
    half_extent: float  # the picture spans x, y in [-half_extent, half_extent], scan units
    size_px: int
    name: str

    @property
    def direction(self) -> np.ndarray:
        """(3,) unit vector from the scan towards the camera, scan coordinates."""
        return self.view_from_scan[2, :3].copy()

    def rolled(self, quarter_turns: int) -> OrthoView:
        """The camera rolled so that its picture is `np.rot90(picture, quarter_turns)` of this one's."""
        c, s = np.round(np.cos(np.pi / 2 * quarter_turns)), np.round(np.sin(np.pi / 2 * quarter_turns))
        roll = np.eye(4)
        roll[:2, :2] = [[c, -s], [s, c]]  # rot90 maps picture coordinates by +90° about the view axis per turn
        name = f"{self.name}, roll {90 * (quarter_turns % 4)}°" if quarter_turns % 4 else self.name
        return OrthoView(roll @ self.view_from_scan, self.half_extent, self.size_px, name)

    def pixels_to_view_xy(self, px: np.ndarray) -> np.ndarray:
        """(K, 2) continuous pixel coordinates (x right, y down) -> (K, 2) view x, y in scan units."""
        px = np.asarray(px, dtype=np.float64)
        scale = 2.0 * self.half_extent / self.size_px
        return np.stack([px[:, 0] * scale - self.half_extent, self.half_extent - px[:, 1] * scale], axis=1)

    def to_view(self, points: np.ndarray) -> np.ndarray:
        m = self.view_from_scan
        return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]

    def to_scan(self, points_view: np.ndarray) -> np.ndarray:
        m = self.view_from_scan
        return (np.asarray(points_view, dtype=np.float64) - m[:3, 3]) @ m[:3, :3]

    def as_dict(self) -> dict:
        return {"name": self.name, "direction": self.direction.tolist(), "half_extent": self.half_extent,
                "size_px": self.size_px, "view_from_scan": self.view_from_scan.tolist()}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ScanLandmarks:
    """The 68 Multi-PIE landmarks found on a scan."""

    points: np.ndarray  # (68, 3) float64, the scan's space and units; NaN where not found
    found: np.ndarray  # (68,) bool
    score: float  # MediaPipe's face-detector score on the view used, 0..1
    view: OrthoView  # the view whose landmarks these are
    model_to_scan: tuple[float, np.ndarray, np.ndarray]  # similarity (scale: scan units per cm, R (3, 3), t (3,))
    residual_cm: float  # RMS distance to the model's landmark layout after that similarity, cm
    views_tried: int  # pictures scored (renders x rolls)
    seconds: float


@dataclasses.dataclass(frozen=True)
class LandmarkTable:
    """MediaPipe's 478 points -> the model's 68 landmark vertices: each landmark is a weighted sum of J points."""

    landmark_vertices: np.ndarray  # (68,) int, the model's vertex of each landmark
    mediapipe_indices: np.ndarray  # (68, J) int, into the 478 points
    weights: np.ndarray  # (68, J) float, in the picture (each row sums to 1)
    model_landmarks_cm: np.ndarray  # (68, 3) the neutral model's landmark vertices, cm (plausibility reference)
    meta: dict

    def apply(self, points_px: np.ndarray) -> np.ndarray:
        """(478, 2) MediaPipe pixel coordinates -> (68, 2) landmark pixel coordinates."""
        if points_px.shape != (NUM_POINTS, 2):
            raise ShapeError(f"expected ({NUM_POINTS}, 2) MediaPipe points, got {points_px.shape}")
        return np.einsum("kj,kjd->kd", self.weights, points_px[self.mediapipe_indices])


def load_landmark_table(path: str | Path = TABLE_PATH) -> LandmarkTable:
    """The committed table (rebuilt by `scripts/build_landmark_table.py`)."""
    d = json.loads(Path(path).read_text())
    t = LandmarkTable(
        landmark_vertices=np.asarray(d["landmark_vertices"], dtype=np.int64),
        mediapipe_indices=np.asarray(d["mediapipe_indices"], dtype=np.int64),
        weights=np.asarray(d["weights"], dtype=np.float64),
        model_landmarks_cm=np.asarray(d["model_landmarks_cm"], dtype=np.float64),
        meta=d.get("meta", {}),
    )
    shapes = (t.landmark_vertices.shape, t.mediapipe_indices.shape, t.weights.shape, t.model_landmarks_cm.shape)
    j = t.weights.shape[-1]
    if shapes != ((68,), (68, j), (68, j), (68, 3)) or t.mediapipe_indices.max() >= NUM_POINTS:
        raise ShapeError(f"{path}: not a 68-landmark table ({shapes}): rebuild it with scripts/build_landmark_table.py")
    return t


def model_render_triangles(model) -> np.ndarray:
    """(F, 3) triangles of the face model's opaque parts (skin, eyes, mouth, teeth): how a scan of it would look.
    The lashes and the transparent eye overlays are left out."""
    tris = model.topology.triangles()
    keep = np.zeros(len(model.neutral_cm), dtype=bool)
    for part in ("face", "head_and_neck", "mouth_socket", "eye_socket_left", "eye_socket_right",
                 "gums_and_tongue", "teeth", "eyeball_left", "eyeball_right"):  # fmt: skip
        a, b = model.parts[part]
        keep[a : b + 1] = True
    return tris[keep[tris].all(axis=1)]


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R src + t - dst|² (`align.umeyama`) as a tuple; s = 0 for
    coincident source points. src, dst: (K, 3)."""
    from .align import umeyama as fit

    if not (np.square(src - src.mean(0)).sum() > 0):
        return 0.0, np.eye(3), dst.mean(0)
    sim = fit(src, dst)
    return sim.scale, sim.rotation, sim.translation


def blender_renderer() -> Renderer:
    """`render_views` of the Blender layer: the extension's own module inside Blender, else `bridge/scan_render.py`
    beside this package loaded by path (the `bpy` module is Blender)."""
    parts = __package__.split(".")
    if len(parts) > 2:  # inside the extension: bl_ext.<repo>.<id>.sdvae_addon.fit
        return importlib.import_module(".".join(parts[:-2]) + ".bridge.scan_render").render_views
    name = "_sdvae_bridge_scan_render"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[2] / "bridge" / "scan_render.py"
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or not path.is_file():
            raise MissingDependencyError(
                f"{path} is missing: automatic landmarks need the Blender layer; {NO_FACE_ADVICE}"
            )
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except ImportError as e:
            raise MissingDependencyError(
                f"rendering the scan for automatic landmarks needs Blender's bpy module ({e}): "
                f"install bpy==5.0.1 or run inside Blender, or {NO_FACE_ADVICE}"
            ) from None
        sys.modules[name] = module
    return sys.modules[name].render_views


def _look_from(direction: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """(3, 3) rows x, y, z of a camera on `direction` (z) with y as close to `up_hint` as it can be."""
    z = direction / np.linalg.norm(direction)
    y = up_hint - (up_hint @ z) * z
    if np.linalg.norm(y) < 1e-6:
        y = np.eye(3)[np.argmin(np.abs(z))]
        y = y - (y @ z) * z
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z])


def _view(rot: np.ndarray, centre: np.ndarray, half_extent: float, size_px: int, name: str) -> OrthoView:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ centre
    return OrthoView(m, float(half_extent), size_px, name)


def search_views(vertices: np.ndarray, stage: int, size_px: int = SIZE_PX) -> list[OrthoView]:
    """Stage 0: the six axis directions; stage 1: the eight cube diagonals. Each framed on the whole scan."""
    if stage == 0:
        dirs = [(s * np.eye(3)[i], f"{'+-'[s < 0]}{'xyz'[i]}") for i in range(3) for s in (1.0, -1.0)]
    else:
        dirs = [(np.array([a, b, c]) / np.sqrt(3), f"({a:+.0f},{b:+.0f},{c:+.0f})")
                for a in (1, -1) for b in (1, -1) for c in (1, -1)]  # fmt: skip
    lo, hi = vertices.min(0), vertices.max(0)
    centre = (lo + hi) / 2
    views = []
    for d, name in dirs:
        up = np.eye(3)[1] if abs(d[1]) < 0.9 else np.eye(3)[2]
        rot = _look_from(d, up)
        xy = (vertices - centre) @ rot[:2].T
        views.append(_view(rot, centre, 1.05 * float(np.abs(xy).max()), size_px, f"from {name}"))
    return views


@dataclasses.dataclass(frozen=True)
class _Hypothesis:
    view: OrthoView
    score: float
    points: np.ndarray
    found: np.ndarray
    similarity: tuple[float, np.ndarray, np.ndarray]
    residual_cm: float  # RMS over the inliers of the similarity fit (all found points when `trim` is 0)
    facing: float

    def plausible(self, min_facing: float = MIN_FACING, max_residual_cm: float = MAX_RESIDUAL_CM) -> bool:
        return (self.found.sum() >= MIN_FOUND and self.residual_cm <= max_residual_cm and self.facing >= min_facing
                and self.similarity[0] > 0)  # fmt: skip


def lift(view: OrthoView, points_px: np.ndarray, vertices_view: np.ndarray, faces: np.ndarray):
    """(K, 2) pixels -> ((K, 3) scan points, NaN on a miss; (K,) bool hit; (K,) |cos| of each ray against the
    surface it hit, NaN on a miss) by casting rays along -z in view space."""
    xy = view.pixels_to_view_xy(points_px)
    z, cos = first_hits_along_minus_z(vertices_view, faces, xy, return_cos=True)
    hit = np.isfinite(z)
    pts = np.full((len(xy), 3), np.nan)
    pts[hit] = view.to_scan(np.column_stack([xy[hit], z[hit]]))
    return pts, hit, cos


def robust_similarity(model_cm: np.ndarray, points: np.ndarray, trim: float):
    """Umeyama on all points, then (trim > 0) twice again on the (1 - trim) share that fits best.
    Returns ((s, R, t), inlier mask, RMS residual over the inliers in cm)."""
    inl = np.ones(len(points), dtype=bool)
    for _ in range(3 if trim > 0 else 1):
        s, r, t = umeyama(model_cm[inl], points[inl])
        if s <= 0:
            return (s, r, t), inl, np.inf
        resid = np.linalg.norm(s * model_cm @ r.T + t - points, axis=1) / s
        if trim > 0:
            inl = resid <= np.quantile(resid, 1.0 - trim)
    return (s, r, t), inl, float(np.sqrt((resid[inl] ** 2).mean()))


def _hypothesis(view, score, points_px, vertices, faces, table, trim: float = FINAL_TRIM) -> _Hypothesis | None:
    pts, hit, cos = lift(view, table.apply(points_px), view.to_view(vertices), faces)
    hit &= ~(JAW_LINE & (np.nan_to_num(cos) < MIN_HIT_COS))
    pts[~hit] = np.nan
    if hit.sum() < 8:
        return None
    (s, r, t), _, rms_cm = robust_similarity(table.model_landmarks_cm[hit], pts[hit], trim)
    facing = float((r @ np.array([0.0, 0.0, 1.0])) @ view.direction)
    if s > 0:
        # A ray that passed the face (beyond the jaw's silhouette, into the open mouth) lands far from where the
        # model's layout puts that landmark: not found rather than wrong.
        far = np.linalg.norm(s * table.model_landmarks_cm @ r.T + t - pts, axis=1) > s * OUTLIER_CM
        hit = hit & ~far
        pts[~hit] = np.nan
    return _Hypothesis(view, score, pts, hit, (s, r, t), rms_cm, facing)


def frontal_view(similarity, table: LandmarkTable, size_px: int = SIZE_PX) -> OrthoView:
    """The face's own frontal, upright view (from the model's +z, its +y up), framed on its landmarks."""
    s, r, t = similarity
    centre = s * r @ table.model_landmarks_cm.mean(0) + t
    rot = _look_from(r @ np.array([0.0, 0.0, 1.0]), r @ np.array([0.0, 1.0, 0.0]))
    return _view(rot, centre, s * FACE_HALF_EXTENT_CM, size_px, "frontal")


def _check_scan(scan) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(scan.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.isfinite(v).all():
        raise ShapeError(f"scan vertices must be a finite (N, 3) array with N >= 3, got shape {v.shape}")
    if scan.faces is None or len(scan.faces) == 0:
        raise LandmarkError(
            f"the scan is a point cloud ({len(v)} points, no faces): automatic landmarks render a surface; "
            f"{NO_FACE_ADVICE}"
        )
    f = np.asarray(scan.faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
        raise ShapeError(f"scan faces must be (F, 3) vertex indices below {len(v)}, got shape {f.shape}")
    return v, f


def detect_scan_landmarks(scan, *, renderer: Renderer | None = None, model_path=None, size_px: int = SIZE_PX,
                          table: LandmarkTable | None = None, progress=None) -> ScanLandmarks:  # fmt: skip
    """The 68 landmarks of the face in `scan` (`.vertices` (N, 3), `.faces` (F, 3) or None), in its space.

    Raises LandmarkError (no face found, or a point cloud) with what to do instead. `progress("landmarks",
    fraction)` is called as views are rendered (the fit's progress signature).
    """
    t0 = time.perf_counter()
    vertices, faces = _check_scan(scan)
    render = renderer or blender_renderer()
    table = table or load_landmark_table()
    tried, answer, best_score = 0, None, 0.0
    with FaceFinder(model_path) as finder:
        for stage in (0, 1):
            views = search_views(vertices, stage, SEARCH_SIZE_PX)
            scored = []
            for view, picture in zip(views, render(vertices, faces, views, SEARCH_SIZE_PX), strict=True):
                for k in range(4):
                    img = np.rot90(picture, k)
                    scored.append((finder.score(img), view.rolled(k), img))
            tried += len(scored)
            if progress:
                progress("landmarks", 0.35 * (stage + 1))
            scored.sort(key=lambda c: -c[0])
            best_score = max(best_score, scored[0][0])
            coarse = []
            for score, view, img in scored[:HYPOTHESES_PER_STAGE]:
                px = finder.landmarks_px(img) if score > 0 else None
                h = _hypothesis(view, score, px, vertices, faces, table, COARSE_TRIM) if px is not None else None
                if h is not None and h.plausible(COARSE_MIN_FACING):
                    coarse.append(h)
            for h in coarse[:REFINEMENTS]:
                answer, n = _refine(h, vertices, faces, table, render, finder, size_px)
                tried += n
                if answer is not None:
                    break
            if answer is not None:
                break
    if answer is None:
        raise LandmarkError(
            f"no face found on the scan ({tried} views: the 6 axis and 8 diagonal directions, 4 rolls each, and "
            f"frontal re-renders; best face-detector score {best_score:.2f}); {NO_FACE_ADVICE}"
        )
    if progress:
        progress("landmarks", 1.0)
    return ScanLandmarks(
        points=answer.points,
        found=answer.found,
        score=float(answer.score),
        view=answer.view,
        model_to_scan=answer.similarity,
        residual_cm=answer.residual_cm,
        views_tried=tried,
        seconds=time.perf_counter() - t0,
    )


def _refine(h: _Hypothesis, vertices, faces, table, render, finder, size_px) -> tuple[_Hypothesis | None, int]:
    """Re-render from the face's frontal, upright direction as `h` estimates it (again when that moves it more than
    REFINE_AGAIN_DEG); the last plausible frontal hypothesis, or None. Also returns the number of renders.

    The picture is also tried turned upside down: an upside-down face can pass for an upright one to MediaPipe
    (eyes where the mouth is), and a search view may have given the pose that way round. Of the two, the one that
    fits the model's layout better wins.
    """
    answer, n = None, 0
    for _ in range(2):
        view = frontal_view(h.similarity, table, size_px)
        (picture,) = render(vertices, faces, [view], size_px)
        n += 1
        best = None
        for k in (0, 2):
            img = np.rot90(picture, k)
            score = finder.score(img)
            px = finder.landmarks_px(img) if score > 0 else None
            new = _hypothesis(view.rolled(k), score, px, vertices, faces, table) if px is not None else None
            if new is not None and new.plausible(max_residual_cm=MAX_FINAL_RESIDUAL_CM):
                if best is None or new.residual_cm < best.residual_cm:
                    best = new
        if best is None:
            break
        answer = best
        # Upright and frontal: done. Turned (the flipped picture won, or the face moved): render from its pose.
        cos = (best.similarity[1] @ np.array([0.0, 0.0, 1.0])) @ best.view.direction
        if best.view.name == "frontal" and cos >= np.cos(np.radians(REFINE_AGAIN_DEG)):
            break
        h = best
    return answer, n
