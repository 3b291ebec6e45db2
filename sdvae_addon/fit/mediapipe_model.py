"""MediaPipe Face Landmarker: find its model bundle (fetched once and verified), and run it on RGB pictures.

`FaceFinder` is a context manager holding MediaPipe's face detector (its score ranks views) and landmarker (478
points) from the one `face_landmarker.task` bundle; MediaPipe is imported only when one is opened.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np

from ..errors import AssetError, MissingDependencyError
from ..paths import sha256_file, user_cache_dir

log = logging.getLogger(__name__)

MEDIAPIPE_VERSION = "1.2.3"  # keep in step with requirements.txt
ENV_VAR = "SDVAE_MEDIAPIPE_MODEL"
MODEL_NAME = "face_landmarker.task"
MODEL_URL = (
    "https://storage.googleapis.com/mediapipe-models/face_landmarker/face_landmarker/float16/1/face_landmarker.task"
)
MODEL_SHA256 = "64184e229b263107bc2b804c6625db1341ff2bb731874b0bcc2fe6544e0bc9ff"  # float16 v1, 3,758,596 bytes
NUM_POINTS = 478

HOW_TO_GET = (
    "run `python -m sdvae_addon fetch mediapipe` (downloads and verifies Google's face_landmarker.task), or "
    f"`python -m sdvae_addon fetch mediapipe --from-file {MODEL_NAME}` for a copy you have, or set {ENV_VAR} to it"
)


def installed_model() -> Path:
    """Where `fetch mediapipe` installs the verified bundle."""
    return user_cache_dir() / "mediapipe" / MODEL_NAME


sha256_of = sha256_file


def locate_face_landmarker(path: str | os.PathLike | None = None) -> Path:
    """The bundle: `path` › $SDVAE_MEDIAPIPE_MODEL › the user cache; AssetError saying how to get it otherwise."""
    for given, how in ((path, "argument"), (os.environ.get(ENV_VAR) or None, f"${ENV_VAR}")):
        if given is not None:
            p = Path(given).expanduser()
            if not p.is_file():
                raise AssetError(f"MediaPipe face landmarker not found at {p} (from the {how}): {HOW_TO_GET}")
            return p
    p = installed_model()
    if p.is_file():
        return p
    raise AssetError(f"MediaPipe face landmarker not found (no argument, no ${ENV_VAR}, nothing at {p}): {HOW_TO_GET}")


def fetch_face_landmarker(from_file: str | os.PathLike | None = None, url: str = MODEL_URL, progress=None,
                          force: bool = False) -> Path:  # fmt: skip
    """Install the verified bundle into the user cache (download, or copy `from_file`) and return its path."""
    from ..facemodel.fetch import download

    target = installed_model()
    if from_file is not None and not Path(from_file).expanduser().is_file():
        raise AssetError(f"{Path(from_file).expanduser()}: file not found (expected MediaPipe's {MODEL_NAME})")
    if target.is_file() and not force and sha256_of(target) == MODEL_SHA256:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".fetch")
    try:
        if from_file is None:
            download(
                url, part, progress, offline_hint=f"`python -m sdvae_addon fetch mediapipe --from-file {MODEL_NAME}`"
            )
        else:
            shutil.copyfile(Path(from_file).expanduser(), part)
        got = sha256_of(part)
        if got != MODEL_SHA256:
            raise AssetError(
                f"{from_file or url}: SHA-256 {got} is not the pinned {MODEL_SHA256} of {MODEL_NAME} (float16 v1); "
                "the file is damaged or another version: download it again"
            )
        os.replace(part, target)
    finally:
        part.unlink(missing_ok=True)
    log.info("installed the MediaPipe face landmarker into %s", target)
    return target


def mediapipe_missing_message() -> str:
    return (
        "mediapipe is not installed; it is needed for automatic scan landmarks. "
        f"Install mediapipe=={MEDIAPIPE_VERSION} "
        "(`pip install mediapipe==1.2.3`, or the add-on preferences in Blender), or give the landmarks as a file "
        "(`--landmarks FILE`, 68 x 3 points in the scan's space)"
    )


@dataclasses.dataclass(frozen=True)
class Detection:
    """MediaPipe's answer on one picture."""

    score: float  # the face detector's best score, 0..1 (0: no face)
    points_px: np.ndarray | None  # (478, 2) float64 pixel coordinates (x right, y down, continuous), or None


class FaceFinder:
    """MediaPipe's face detector and landmarker, opened once for many pictures: `with FaceFinder() as f: f(rgb)`."""

    def __init__(self, model_path: str | os.PathLike | None = None, min_score: float = 0.3):
        self.model_path = locate_face_landmarker(model_path)
        self.min_score = float(min_score)
        self._detector = self._landmarker = None

    def __enter__(self) -> FaceFinder:
        try:
            import mediapipe as mp
            from mediapipe.tasks.python import BaseOptions, vision
        except ImportError:
            raise MissingDependencyError(mediapipe_missing_message()) from None
        self._mp = mp
        try:
            with zipfile.ZipFile(self.model_path) as z:
                detector_model = z.read("face_detector.tflite")
        except (zipfile.BadZipFile, KeyError, OSError) as e:
            raise AssetError(f"{self.model_path}: not a MediaPipe face landmarker bundle ({e}): {HOW_TO_GET}") from None
        det = vision.FaceDetectorOptions(
            base_options=BaseOptions(model_asset_buffer=detector_model), min_detection_confidence=self.min_score
        )
        lmk = vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(self.model_path)),
            num_faces=1,
            min_face_detection_confidence=self.min_score,
            min_face_presence_confidence=self.min_score,
        )
        self._detector = vision.FaceDetector.create_from_options(det)
        try:
            self._landmarker = vision.FaceLandmarker.create_from_options(lmk)
        except BaseException:
            self._detector.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        for task in (self._landmarker, self._detector):
            if task is not None:
                task.close()
        self._detector = self._landmarker = None

    def score(self, rgb: np.ndarray) -> float:
        """The face detector's best score on an (H, W, 3) uint8 picture (0 when it sees no face)."""
        r = self._detector.detect(self._image(rgb))
        return max((d.categories[0].score for d in r.detections), default=0.0)

    def landmarks_px(self, rgb: np.ndarray) -> np.ndarray | None:
        """(478, 2) pixel coordinates of the face's points on an (H, W, 3) uint8 picture, or None."""
        r = self._landmarker.detect(self._image(rgb))
        if not r.face_landmarks:
            return None
        h, w = rgb.shape[:2]
        return np.array([[p.x * w, p.y * h] for p in r.face_landmarks[0]], dtype=np.float64)

    def __call__(self, rgb: np.ndarray) -> Detection:
        s = self.score(rgb)
        return Detection(s, self.landmarks_px(rgb) if s > 0 else None)

    def _image(self, rgb: np.ndarray):
        if self._detector is None:
            raise RuntimeError("FaceFinder is used outside its `with` block")
        return self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb, dtype=np.uint8))
