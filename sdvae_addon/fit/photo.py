"""`fit-image`: a photo to a posed, lit, detailed face model (landmarks, pose, identity, expression, SH light,
then the detail model's identity code and age from shading, paper eq. 15: `shading.py`), and what it writes:
params.json, report.json, fitted.obj (camera space, cm, no details), detailed.obj (subdivided and displaced),
detail_map.exr (mm) and overlay.png (the face over the photo beside the shading residual). Every file is written
atomically."""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from ..errors import FitCancelled, FitError, ShapeError
from ..paths import atomic_path, atomic_write_text
from .image import PhotoFace, PhotoLandmarker, exif_focal, expression_from_blendshapes, load_rgb
from .image_fit import DEFAULT_FOCAL_MM, Camera, LandmarkFit, fit_landmarks_2d, posed_vertices, project
from .image_light import Lighting, fit_lighting, shade, vertex_normals
from .landmarks import load_landmark_table
from .shading import ShadingConfig, ShadingFit, ShadingProblem

FILES = {"params": "params.json", "report": "report.json", "mesh": "fitted.obj", "overlay": "overlay.png",
         "detailed_mesh": "detailed.obj", "detail_map": "detail_map.exr"}  # fmt: skip
DEFAULT_AGE = 40.0


@dataclasses.dataclass(frozen=True)
class PhotoFitConfig:
    focal_mm: float | None = None  # 36 mm-equivalent; None: 50 mm
    age_years: float | None = None  # the detail map's age; None: fitted by the detail step, from DEFAULT_AGE
    iterations: int = 60  # LBFGS iterations per shape round
    min_face_px: float = 100.0
    mediapipe_model: str | None = None
    landmark_table: str | None = None  # a MediaPipe -> 68 table file; None: landmarks.PHOTO_TABLE_PATH
    detail: bool = True  # False: stop after the light (the detail map is zero)
    shading: ShadingConfig = ShadingConfig()


@dataclasses.dataclass(frozen=True)
class PhotoFit:
    rgb: np.ndarray  # (H, W, 3) uint8 the upright photo
    face: PhotoFace
    landmark_fit: LandmarkFit
    lighting: Lighting
    vertices_cam: np.ndarray  # (V, 3) float64 camera space, cm
    expression_init: np.ndarray  # (E,) MediaPipe's scores mapped to ICT
    age_years: float  # the given age, or the detail fit's when it fitted one
    report: dict
    warnings: tuple[str, ...]
    detail: ShadingFit | None = None  # the eq. 15 fit (None: not run)
    problem: ShadingProblem | None = None

    @property
    def detail_map_mm(self) -> np.ndarray | None:
        return None if self.detail is None else self.detail.map_mm


def face_vertices(model) -> np.ndarray:
    """The skin vertices the light is fitted on: the `face` part (no neck, ears' backs, eyes, mouth inside)."""
    a, b = model.parts["face"]
    return np.arange(a, b + 1)


def fit_photo(
    source, config: PhotoFitConfig = PhotoFitConfig(), model=None, detail_model=None, progress=None, cancel=None
) -> PhotoFit:
    """Fit the face model to a photo: `source` is a path or an (H, W, 3) uint8 RGB array; `detail_model` an
    api.DetailModel (None: the shipped one, loaded here). `progress(stage, fraction)` is told as each stage
    starts; `cancel()` True stops the fit there with FitCancelled (for a worker thread; nothing is written)."""
    from ..facemodel.ict import load_ict

    def stage(name: str, fraction: float) -> None:
        if cancel is not None and cancel():
            raise FitCancelled("Fit to Photo cancelled: nothing was added")
        if progress is not None:
            progress(name, fraction)

    times: dict[str, float] = {}
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    model = model or load_ict()
    what = str(source) if not isinstance(source, np.ndarray) else "the picture"
    rgb = load_rgb(source) if not isinstance(source, np.ndarray) else source
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ShapeError(f"expected an (H, W, 3) uint8 picture, got {rgb.shape} {rgb.dtype}")
    times["load"] = time.perf_counter() - t0
    stage("landmarks", 0.0)
    t0 = time.perf_counter()
    table = load_landmark_table(config.landmark_table) if config.landmark_table else None
    with PhotoLandmarker(config.mediapipe_model, table=table, min_face_px=config.min_face_px) as finder:
        face = finder(rgb, what)
    times["landmarks"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    import torch  # noqa: F401  (its first import takes seconds: timed apart from the fit)

    times["import_torch"] = time.perf_counter() - t0
    e0, _ = expression_from_blendshapes(face.blendshapes, model.expression_names)
    warnings = list(face.warnings)
    focal_mm, focal_source = config.focal_mm, "option"
    if focal_mm is None:
        exif = exif_focal(source) if not isinstance(source, np.ndarray) else None
        focal_mm, focal_source = (exif.focal_mm, f"EXIF {exif.source}") if exif and exif.focal_mm else (None, "default")
        if exif and exif.focal_mm is None and exif.source.startswith("EXIF focal length"):
            warnings.append(f"{exif.source}: using {DEFAULT_FOCAL_MM:g} mm; give the 35 mm-equivalent focal length")
    camera = Camera.for_picture(rgb.shape[1], rgb.shape[0], focal_mm)
    stage("shape", 0.25)
    fit = fit_landmarks_2d(model, face.landmarks_px, camera, expression0=e0, landmark_vertices=None,
                           iterations=config.iterations)  # fmt: skip
    times.update({f"fit_{k}": v for k, v in fit.seconds.items()})
    stage("light", 0.5)
    t0 = time.perf_counter()
    verts = posed_vertices(model, fit)
    lighting = fit_lighting(verts, model.topology.triangles(), rgb, camera, face_vertices(model))
    times["lighting"] = time.perf_counter() - t0
    age = DEFAULT_AGE if config.age_years is None else float(config.age_years)
    detail = problem = None
    if config.detail:
        from .shading import build_problem, fit_shading_sdvae

        stage("detail", 0.6)
        t0 = time.perf_counter()
        if detail_model is None:
            from ..api import DetailModel

            detail_model = DetailModel.load("default")
        times["load_detail_model"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        shading_cfg = dataclasses.replace(config.shading, fit_age=config.shading.fit_age and config.age_years is None)
        problem = build_problem(model, verts, lighting, rgb, camera, shading_cfg)
        try:
            detail = fit_shading_sdvae(problem, detail_model, fit.expression, age, shading_cfg)
            age = detail.age_years
        except FitError as e:  # the large-scale fit stands; the map stays zero
            warnings.append(f"no detail fit: {e}")
            problem = None
        times["detail"] = time.perf_counter() - t0
    report = {
        "image": what,
        "size_px": [int(rgb.shape[1]), int(rgb.shape[0])],
        "focal_mm": camera.focal_mm,
        "focal_source": focal_source,
        "faces_found": face.faces_found,
        "face_width_px": face.face_width_px,
        "landmark_rmse_px": {"before": fit.rmse_px_before, "after": fit.rmse_px},
        "landmark_rmse_face_fraction": fit.rmse_px / face.face_width_px,
        "lighting": {
            "visible_vertices": int(lighting.visible.sum()),
            "used_vertices": int(lighting.used.sum()),
            "rmse_linear_constant_albedo": lighting.rmse_constant_albedo,
            "rmse_linear": lighting.rmse,
        },  # fmt: skip
        "time_s": times,
        "total_s": float(sum(times.values())),
        "cpu_s": time.process_time() - cpu0,  # wall time on a shared machine can be many times the CPU time
    }
    if detail is None:
        report["stages_missing"] = ["detail (paper eq. 15): " + ("switched off" if not config.detail else
                                    "too few usable pairs") + ", the detail map is zero"]  # fmt: skip
    else:
        report["detail"] = dict(detail.stats, age_years=detail.age_years, age_fitted=shading_cfg.fit_age,
                                levels=shading_cfg.levels, vertices=int(len(problem.base_cm)),
                                map_rms_mm=float(np.sqrt(np.mean(detail.map_mm**2))))  # fmt: skip
    stage("done", 1.0)
    return PhotoFit(rgb, face, fit, lighting, verts, e0, age, report, tuple(warnings), detail, problem)


def params_dict(fit: PhotoFit, expression_names) -> dict:
    lf = fit.landmark_fit
    from .image_fit import _axis_angle

    return {
        "identity": lf.identity.tolist(),
        "expression": dict(zip(expression_names, lf.expression.tolist(), strict=True)),
        "expression_init_mediapipe": dict(zip(expression_names, fit.expression_init.tolist(), strict=True)),
        "pose": {
            "rotation": lf.rotation.tolist(),
            "axis_angle_rad": _axis_angle(lf.rotation).tolist(),
            "translation_cm": lf.translation_cm.tolist(),
        },  # fmt: skip
        "camera": lf.camera.as_dict(),
        "sh": {
            "coefficients": fit.lighting.sh.tolist(),
            "order": "DECA add_SHlight: 1, x, y, z, xy, xz, yz, "
            "x²-y², 3z²-1 (times its constants); rows basis, columns R G B; linear colour; normals in camera "
            "space",
        },  # fmt: skip
        "age_years": fit.age_years,
        "z_id": None if fit.detail is None else fit.detail.code.tolist(),
        "landmarks_px": fit.face.landmarks_px.tolist(),
        "convention": "x_cam = rotation @ x_model_cm + translation_cm; camera looks along -z, y up; "
        "u = cx + f x / -z, v = cy - f y / -z (pixels, y down)",
    }


def face_square(landmarks_px: np.ndarray) -> tuple[int, int, int, int]:
    """A square (x0, y0, x1, y1) px around a face's landmarks with room for the forehead: pictures of a fit."""
    lm = np.asarray(landmarks_px, np.float64)
    centre = (lm.min(0) + lm.max(0)) / 2 - [0, 0.1 * np.ptp(lm[:, 1])]
    half = 0.75 * max(np.ptp(lm[:, 0]), np.ptp(lm[:, 1]))
    x0, y0, x1, y1 = (int(round(c)) for c in (*(centre - half), *(centre + half)))
    return x0, y0, x1, y1


def render_overlay(fit: PhotoFit, triangles: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """(H, W, 3) uint8: the fitted face shaded by its SH light (grey albedo), painted far to near over the photo,
    the detected landmarks in green and the fitted ones in red."""
    from PIL import Image, ImageDraw

    cam = fit.landmark_fit.camera
    v = fit.vertices_cam
    px = project(v, cam)
    n = vertex_normals(v, triangles)
    face = fit.lighting.visible | fit.lighting.used
    keep = triangles[face[triangles].all(1)]
    fn = n[keep].mean(1)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    lum = shade(fn, fit.lighting.sh).clip(0, None)
    lum = lum / max(np.quantile(lum.mean(1), 0.98), 1e-6)
    colour = (np.clip(lum, 0, 1) ** (1 / 2.2) * 230).astype(np.uint8)
    order = np.argsort(v[keep].mean(1)[:, 2])  # most negative z (farthest) first
    layer = Image.new("RGB", (cam.width, cam.height))
    mask = Image.new("L", (cam.width, cam.height), 0)
    draw, mdraw = ImageDraw.Draw(layer), ImageDraw.Draw(mask)
    for i in order:
        pts = [tuple(p) for p in px[keep[i]]]
        draw.polygon(pts, fill=tuple(int(c) for c in colour[i]))
        mdraw.polygon(pts, fill=255)
    if fit.detail is not None:  # the detailed face's quads where the detail fit used them, over the coarse face
        lum = np.asarray(_detailed_shading(fit), np.float64).mean(1)
        lum = lum / max(np.quantile(lum[fit.problem.usable], 0.98), 1e-6)
        grey = (np.clip(lum, 0, 1) ** (1 / 2.2) * 230).astype(np.uint8)
        _paint_quads(draw, fit, np.repeat(grey[:, None], 3, 1))
    photo = Image.fromarray(fit.rgb)
    out = Image.composite(Image.blend(photo, layer, alpha), photo, mask)
    d = ImageDraw.Draw(out)
    r = max(1.5, fit.face.face_width_px / 150)
    for p, colour_ in ((fit.face.landmarks_px, (0, 255, 0)), (fit.landmark_fit.landmarks_px, (255, 0, 0))):
        for x, y in p:
            d.ellipse([x - r, y - r, x + r, y + r], fill=colour_)
    return np.asarray(out)


def _detailed_shading(fit: PhotoFit):
    import torch

    from .shading import _Energy

    with torch.no_grad():
        return _Energy(fit.problem).rendered(torch.as_tensor(fit.detail.map_mm)).numpy()


def _paint_quads(draw, fit: PhotoFit, colours: np.ndarray) -> None:
    """Paint the detail problem's quads whose corners are all usable, far to near, each the mean of its corners'
    (N, 3) uint8 colours."""
    p = fit.problem
    quads = p.topology.corner_verts.astype(np.int64).reshape(-1, 4)
    quads = quads[p.usable[quads].all(1)]
    px = project(p.base_cm, fit.landmark_fit.camera)
    fill = colours[quads].astype(np.float64).mean(1).astype(np.uint8)
    for i in np.argsort(p.base_cm[quads].mean(1)[:, 2]):
        draw.polygon([tuple(q) for q in px[quads[i]]], fill=tuple(int(c) for c in fill[i]))


def residual_picture(fit: PhotoFit) -> np.ndarray:
    """(H, W, 3) uint8: the photo in dim grey with each used vertex's eq. 15 residual painted on it (mean |pair
    residual| of the fitted map, black 0 to yellow 3 σ, σ the zero map's RMS pair residual)."""
    from PIL import Image, ImageDraw

    from .shading import vertex_residuals

    grey = fit.rgb.astype(np.float64).mean(2, keepdims=True).repeat(3, 2) * 0.35
    out = grey.astype(np.uint8)
    if fit.detail is None:
        return out
    r = np.nan_to_num(vertex_residuals(fit.problem, fit.detail.map_mm))
    t = np.clip(r / (3 * fit.detail.stats["sigma"]), 0, 1)
    colours = (np.stack([np.clip(2 * t, 0, 1), np.clip(2 * t - 0.6, 0, 1), 0.15 + 0 * t], 1) * 255).astype(np.uint8)
    image = Image.fromarray(out)
    _paint_quads(ImageDraw.Draw(image), fit, colours)
    return np.asarray(image)


def write_photo_fit(fit: PhotoFit, out_dir, model=None) -> dict[str, Path]:
    """Write params.json, report.json, fitted.obj and overlay.png (the fit over the photo | the shading residual),
    and with a detail fit detailed.obj (camera space, cm) and detail_map.exr (mm); returns the paths written."""
    from PIL import Image

    from ..facemodel.ict import load_ict
    from .output import write_obj

    model = model or load_ict()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / v for k, v in FILES.items()}
    if fit.detail is None:
        del paths["detailed_mesh"], paths["detail_map"]
    t0 = time.perf_counter()
    atomic_write_text(paths["params"], json.dumps(params_dict(fit, model.expression_names), indent=1))
    write_obj(paths["mesh"], fit.vertices_cam, model.topology)
    if fit.detail is not None:
        from ..detail.compose import compose_detail
        from ..detail.mapio import write_exr
        from .scan import _subdivision

        write_exr(paths["detail_map"], fit.detail.map_mm)
        sub = _subdivision(model, fit.report["detail"]["levels"])
        detailed = compose_detail(fit.vertices_cam, model.topology, fit.detail.map_mm, model.skin_mask(),
                                  subdivision=sub)  # fmt: skip
        write_obj(paths["detailed_mesh"], np.asarray(detailed.vertices_cm, np.float64), detailed.topology)
    overlay = np.concatenate([render_overlay(fit, model.topology.triangles()), residual_picture(fit)], axis=1)
    buf = io.BytesIO()
    Image.fromarray(overlay).save(buf, format="PNG")
    with atomic_path(paths["overlay"]) as tmp:
        Path(tmp).write_bytes(buf.getvalue())
    report = dict(fit.report, warnings=list(fit.warnings), time_s=dict(fit.report["time_s"]))
    report["time_s"]["write"] = time.perf_counter() - t0
    atomic_write_text(paths["report"], json.dumps(report, indent=1))
    return paths
