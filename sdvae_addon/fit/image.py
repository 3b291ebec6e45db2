"""Photos for fitting (paper §4.2): load any picture as 8-bit RGB, find the largest face's MediaPipe landmarks and
ARKit blendshape scores, and turn them into the face model's 68 landmarks and an initial expression code.

Loading copes with grey, grey+alpha, RGBA, palette, 16-bit and float, CMYK and EXIF-rotated files; a file that is
not a picture is an `InputFileError`. No face is a `LandmarkError`; so is a face narrower than `min_face_px`.
Pixel coordinates: x right, y down, continuous (the centre of the top-left pixel is (0.5, 0.5)).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputFileError, LandmarkError, MissingDependencyError, ShapeError
from .landmarks import PHOTO_TABLE_PATH, LandmarkTable, load_landmark_table
from .mediapipe_model import NUM_POINTS, locate_face_landmarker, mediapipe_missing_message

log = logging.getLogger(__name__)

MIN_FACE_PX = 100  # below this width MediaPipe's points are too coarse for a fit (issue 19)
MAX_FACES = 4  # faces MediaPipe looks for; the largest is fitted


@dataclasses.dataclass(frozen=True)
class PhotoFace:
    """The face found on a photo: MediaPipe's points and scores, and what the fit needs from them."""

    points_px: np.ndarray  # (478, 2) float64 MediaPipe points, pixels
    landmarks_px: np.ndarray  # (68, 2) float64 the face model's Multi-PIE landmarks, pixels
    blendshapes: dict[str, float]  # MediaPipe's 52 ARKit scores by camelCase name (with "_neutral"), 0..1
    face_width_px: float  # width of the 478 points' bounding box
    faces_found: int
    warnings: tuple[str, ...]


def load_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of a picture file, upright after its EXIF orientation; InputFileError when unreadable."""
    try:
        from PIL import Image, ImageOps, UnidentifiedImageError
    except ImportError:
        raise MissingDependencyError("pillow is needed to read photos: `pip install pillow`") from None
    p = Path(path).expanduser()
    if not p.is_file():
        raise InputFileError(f"{p}: photo not found: give the path of a JPEG, PNG, TIFF or WebP file")
    try:
        with Image.open(p) as im:
            im.load()  # decode now: a truncated file fails here, not later
            im = ImageOps.exif_transpose(im)
            return to_rgb8(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputFileError(
            f"{p}: not a readable picture ({type(e).__name__}: {e}); save it again as JPEG or PNG"
        ) from None


EXIF_IFD = 0x8769
EXIF_FOCAL_35MM = 0xA405  # FocalLengthIn35mmFilm
EXIF_FOCAL = 0x920A  # FocalLength, mm
FOCAL_RANGE_MM = (8.0, 2000.0)  # 35 mm-equivalent focal lengths believed; outside: a corrupt tag


@dataclasses.dataclass(frozen=True)
class ExifFocal:
    focal_mm: float | None  # 35 mm-equivalent, None when the file cannot say
    source: str  # "FocalLengthIn35mmFilm", or why there is none


def exif_focal(path: str | os.PathLike) -> ExifFocal:
    """The 35 mm-equivalent focal length a photo's EXIF records (FocalLengthIn35mmFilm). FocalLength alone is not
    used: it needs the sensor's size, and FocalPlaneXResolution refers to the sensor's pixels while editors rewrite
    the picture's size (the shared Obama portrait: 85 mm on a full-frame body, resized to 910 px wide with its
    EXIF size updated, would read as 430 mm); a wrong focal length biases depth and identity more than the 50 mm
    default does. The reason is returned instead, for the fit's warnings."""
    try:
        from PIL import Image
    except ImportError:
        return ExifFocal(None, "pillow missing")
    try:
        with Image.open(Path(path).expanduser()) as im:
            exif = im.getexif().get_ifd(EXIF_IFD)
    except (OSError, ValueError, SyntaxError):
        return ExifFocal(None, "no readable EXIF")

    def number(tag):
        try:
            v = float(exif[tag])
        except (KeyError, TypeError, ValueError, ZeroDivisionError):
            return None
        return v if np.isfinite(v) and v > 0 else None

    f35, f = number(EXIF_FOCAL_35MM), number(EXIF_FOCAL)
    if f35 is not None and FOCAL_RANGE_MM[0] <= f35 <= FOCAL_RANGE_MM[1]:
        return ExifFocal(f35, "FocalLengthIn35mmFilm")
    if f is not None:
        return ExifFocal(None, f"EXIF focal length {f:g} mm without its 35 mm equivalent")
    return ExifFocal(None, "no focal length in EXIF")


def to_rgb8(im) -> np.ndarray:
    """(H, W, 3) uint8 RGB of any PIL image mode: 16-bit and float are scaled from their range, alpha composited
    over mid grey (a transparent background must not look like skin or hair), CMYK converted by PIL."""
    from PIL import Image

    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        top = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
        if mode == "F" and a.max() <= 1.0:
            top = 1.0
        g = np.clip(np.round(a / top * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    if mode == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
    elif mode in ("LA", "La", "PA", "RGBa"):
        im = im.convert("RGBA")
    if im.mode == "RGBA":
        grey = Image.new("RGBA", im.size, (128, 128, 128, 255))
        im = Image.alpha_composite(grey, im)
    if im.mode != "RGB":
        im = im.convert("RGB")  # L, 1, CMYK, YCbCr, LAB, HSV
    rgb = np.asarray(im, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 1:
        raise InputFileError(f"picture of shape {rgb.shape} is not an RGB image")
    return np.ascontiguousarray(rgb)


def ict_expression_names_for(arkit: str, ict_names: Sequence[str]) -> list[str]:
    """The ICT expression(s) an ARKit blendshape drives: `browDownLeft` -> browDown_L; `browInnerUp` (one ARKit
    shape, split in ICT) -> browInnerUp_L and _R; `_neutral` or an unknown name -> []."""
    if arkit in ict_names:
        return [arkit]
    m = re.fullmatch(r"(.+?)(Left|Right)", arkit)
    if m:
        name = f"{m.group(1)}_{m.group(2)[0]}"
        return [name] if name in ict_names else []
    return [n for n in (f"{arkit}_L", f"{arkit}_R") if n in ict_names]


def expression_from_blendshapes(scores: dict[str, float], ict_names: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """(E,) float64 expression code in [0, 1] from ARKit scores by name, and the ICT names no score reached."""
    e = np.zeros(len(ict_names), dtype=np.float64)
    reached = set()
    for arkit, value in scores.items():
        for name in ict_expression_names_for(arkit, ict_names):
            e[ict_names.index(name)] = float(np.clip(value, 0.0, 1.0))
            reached.add(name)
    return e, [n for n in ict_names if n not in reached]


class PhotoLandmarker:
    """MediaPipe's face landmarker with blendshapes, several faces: `with PhotoLandmarker() as f: f(rgb)`.

    With `video=True` it runs in MediaPipe's VIDEO mode (frames in order, each call with its `timestamp_ms`, which
    must increase): the face found on one frame seeds the next, so the detector runs only when tracking is lost.
    """

    def __init__(self, model_path: str | os.PathLike | None = None, table: LandmarkTable | None = None,
                 min_face_px: float = MIN_FACE_PX, min_score: float = 0.3, video: bool = False):  # fmt: skip
        self.model_path = locate_face_landmarker(model_path)
        self.table = table or load_landmark_table(PHOTO_TABLE_PATH)
        self.min_face_px = float(min_face_px)
        self.min_score = float(min_score)
        self.video = bool(video)
        self._task = None

    def __enter__(self) -> PhotoLandmarker:
        try:
            import mediapipe as mp
            from mediapipe.tasks.python import BaseOptions, vision
        except ImportError:
            raise MissingDependencyError(mediapipe_missing_message()) from None
        self._mp = mp
        options = vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(self.model_path)),
            num_faces=MAX_FACES,
            output_face_blendshapes=True,
            min_face_detection_confidence=self.min_score,
            min_face_presence_confidence=self.min_score,
            running_mode=vision.RunningMode.VIDEO if self.video else vision.RunningMode.IMAGE,
        )
        self._task = vision.FaceLandmarker.create_from_options(options)
        return self

    def __exit__(self, *exc) -> None:
        if self._task is not None:
            self._task.close()
        self._task = None

    def __call__(self, rgb: np.ndarray, what: str = "the photo", timestamp_ms: int | None = None,
                 near_px: Sequence[float] | None = None) -> PhotoFace:  # fmt: skip
        """The largest face on an (H, W, 3) uint8 picture (with `near_px` (x, y): the face whose box centre is
        nearest it, to follow one face through a video); LandmarkError when there is none or it is too small.
        In VIDEO mode `timestamp_ms` is the frame's time (increasing from call to call)."""
        if self._task is None:
            raise RuntimeError("PhotoLandmarker is used outside its `with` block")
        h, w = rgb.shape[:2]
        image = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb, np.uint8))
        if self.video:
            if timestamp_ms is None:
                raise ShapeError("a VIDEO-mode landmarker needs each frame's timestamp_ms")
            r = self._task.detect_for_video(image, int(timestamp_ms))
        else:
            r = self._task.detect(image)
        if not r.face_landmarks:
            raise LandmarkError(
                f"no face found on {what} ({w}x{h} px): use a photo where the face is visible, lit and at least "
                f"{self.min_face_px:.0f} px wide"
            )
        faces = [np.array([[p.x * w, p.y * h] for p in f], dtype=np.float64) for f in r.face_landmarks]
        widths = [float(f[:, 0].max() - f[:, 0].min()) for f in faces]
        heights = [float(f[:, 1].max() - f[:, 1].min()) for f in faces]
        best = int(np.argmax(np.array(widths) * np.array(heights)))
        if near_px is not None:
            centres = np.array([(f.min(0) + f.max(0)) / 2 for f in faces])
            best = int(np.argmin(np.linalg.norm(centres - np.asarray(near_px, np.float64), axis=1)))
        warnings = []
        if len(faces) > 1 and near_px is None:
            others = ", ".join(f"{widths[i]:.0f}" for i in range(len(faces)) if i != best)
            warnings.append(
                f"{len(faces)} faces on {what}: fitted the largest ({widths[best]:.0f} px wide; others {others} px); "
                "crop the photo to fit another"
            )
        if widths[best] < self.min_face_px:
            raise LandmarkError(
                f"the face on {what} is {widths[best]:.0f} px wide, below the {self.min_face_px:.0f} px a fit needs: "
                "use a larger or closer photo"
            )
        points = faces[best]
        if points.shape != (NUM_POINTS, 2):
            raise LandmarkError(f"MediaPipe gave {points.shape[0]} points, expected {NUM_POINTS}")
        scores = {c.category_name: float(c.score) for c in r.face_blendshapes[best]} if r.face_blendshapes else {}
        return PhotoFace(points, self.table.apply(points), scores, widths[best], len(faces), tuple(warnings))
