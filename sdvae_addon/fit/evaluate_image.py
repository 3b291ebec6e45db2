"""`eval-fit image`: photo fitting end to end on synthetic photos with ground truth (issue 19, item 8), and on
the real photos of ../shared/assets/photos.

A case: a random ICT identity, the expression code and age of a stored corpus map of a TEST identity (never used
in training), that map as the detail, a skin-like albedo texture (smooth colour variation and a little texel
noise), a random pose and a known camera, lit by a soft sun and a uniform world; rendered by Blender Cycles (Blender's
own Subsurf level 2 + Displace, Diffuse BSDF, shadows and inter-reflections) in a child process
(`scripts/render_photo.py`). The photo is then fitted as any photo is (MediaPipe landmarks included), and the detail
map compared with the truth over the texels the fit sees (`shading.visible_texels`, inside the face mask): the zero
map (large scale only), the eq. 15 energy over a PCA-128 basis of corpus TRAIN maps, and over SDVAE's z_id and age.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import InputFileError, MissingDependencyError
from .shading import ShadingConfig

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "render_photo.py"
PHOTOS = Path(__file__).resolve().parents[3] / "shared" / "assets" / "photos"


@dataclasses.dataclass(frozen=True)
class ImageEvalConfig:
    cases: int = 5
    sampled_cases: int = 2  # extra cases whose detail the model generates itself (a prior sample, `generate`):
    # the pipeline's figure where the truth lies in the model's span, apart from how well the model covers the corpus
    seed: int = 0
    size_px: int = 512
    samples: int = 24  # Cycles samples per pixel (no denoiser: it would smooth the wrinkles away)
    render_levels: int = 2
    eyes_and_brows: bool = True  # eyeballs with an iris, eyebrows and lips in the renders (`photo_scene`)
    landmark_table: str | None = None  # the photo fit's MediaPipe -> 68 table; None: the photo table
    pca_latent: int = 128
    # corpus TRAIN identities (x their 20 expressions) the PCA basis is fitted on; None: all of them (up to
    # baselines.CORPUS_PCA_MAPS maps), the data the checkpoint was trained on (16 identities made a baseline that
    # only had to lose)
    pca_identities: int | None = None
    corpus: str = "data/corpus"
    photos: str | None = None  # folder of real photos to fit end to end (None: ../shared/assets/photos)
    shading: ShadingConfig = ShadingConfig()  # the detail step's settings (every fit of the evaluation)


def _rmse(a, b, mask) -> float | None:
    return float(np.sqrt(np.mean((a - b)[mask] ** 2))) if mask.any() else None


def open_corpus(path):
    from ..corpus.store import Corpus

    p = Path(path)
    if not (p / "manifest.json").is_file():
        raise InputFileError(f"no detail corpus at {p.resolve()}: make it with `make corpus` (or give --corpus DIR)")
    return Corpus(p)


def albedo_texture(rng, size: int = 512) -> np.ndarray:
    """(size, size, 3) float32 linear skin colour: a base tone, smooth ±8 % brightness and ±2 % hue variation,
    2 % texel noise."""
    from scipy.ndimage import gaussian_filter

    base = np.array([0.58, 0.36, 0.28]) * rng.uniform(0.8, 1.15)
    bright = gaussian_filter(rng.normal(size=(size, size, 1)), (size / 12, size / 12, 0))
    hue = gaussian_filter(rng.normal(size=(size, size, 3)), (size / 12, size / 12, 0))
    smooth = bright * 0.08 / max(bright.std(), 1e-9) + hue * 0.02 / max(hue.std(), 1e-9)
    fine = rng.normal(size=(size, size, 1)) * 0.02
    return np.clip(base * (1 + smooth + fine), 0.02, 0.95).astype(np.float32)


def render(scene: dict, out_png: Path) -> np.ndarray:
    """Render a scene dict (see scripts/render_photo.py) with Cycles in a child process; (H, W, 3) uint8."""
    from .image import load_rgb

    if not SCRIPT.is_file():
        raise MissingDependencyError(f"{SCRIPT} not found: eval-fit image runs from a checkout of the repository")
    npz = out_png.with_suffix(".npz")
    np.savez(npz, **scene)
    run = subprocess.run([sys.executable, str(SCRIPT), str(npz), str(out_png)], capture_output=True, text=True)
    if run.returncode != 0 or not out_png.is_file():
        raise MissingDependencyError(f"{SCRIPT.name} failed (exit {run.returncode}): {run.stderr[-1500:]}")
    return load_rgb(out_png)


def cycles_scene(model, v_cam, camera, map_mm, rng, samples: int = 24, levels: int = 2, seed: int = 0,
                 eyes_and_brows: bool = True) -> dict:  # fmt: skip
    """The scene dict `scripts/render_photo.py` renders: a face (camera-space vertices, cm) with a detail map,
    a skin albedo texture (with eyes, brows and lips: `photo_scene`), a random soft sun and a uniform world."""
    from . import photo_scene

    towards = np.array([rng.choice([-1, 1]) * rng.uniform(0.4, 0.9), rng.uniform(0.2, 0.7), 1.0])
    topo = model.topology
    scene = {
        "vertices_cm": v_cam, "corner_verts": topo.corner_verts, "poly_offsets": topo.poly_offsets,
        "uvs": topo.uvs, "corner_uvs": topo.corner_uvs, "skin_weights": model.skin_mask(),
        "map_mm": map_mm, "albedo": albedo_texture(rng), "levels": levels,
        "focal_px": camera.focal_px, "width": camera.width, "height": camera.height,
        "sun_direction": towards / np.linalg.norm(towards), "sun_strength": rng.uniform(2.5, 3.5),
        "sun_angle_deg": 10.0, "world_rgb": np.full(3, rng.uniform(0.2, 0.35)), "samples": samples, "seed": seed,
    }  # fmt: skip
    if eyes_and_brows:
        scene.update(photo_scene.appearance(model, scene["albedo"], rng))
    return scene


def make_case(model, corpus, k: int, cfg: ImageEvalConfig, detail_model=None) -> dict:
    """The truth and the Cycles scene of case k (with `detail_model`: its decoded map of a prior sample, at the
    corpus row's expression and age, replaces the corpus map)."""
    from scipy.spatial.transform import Rotation

    from .image_fit import Camera

    rng = np.random.default_rng([cfg.seed, k])
    test_rows = corpus.indices("test")
    row = int(test_rows[rng.integers(len(test_rows))])
    code = np.clip(corpus.code[row], 0, 1).astype(np.float64)
    identity = rng.normal(size=model.identity_basis_cm.shape[0]) * 0.8
    euler = [rng.uniform(-20, 20), rng.uniform(-10, 10), rng.uniform(-5, 5)]
    rot = Rotation.from_euler("yxz", euler, degrees=True).as_matrix()
    t = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(45, 55)])
    detail = corpus.map(row)
    if detail_model is not None:
        from ..corpus.anatomy import uv_anatomy

        z = detail_model.sample(1, seed=1000 + k)[0]
        mask = uv_anatomy(model, detail_model.size).face_mask
        # a sampled face as the product shows it (`DetailModel.generate`), which is what the shading fit fits
        detail = (detail_model.generate(z, code, float(corpus.age[row])) * mask).astype(np.float32)
    v = np.asarray(model.vertices(identity.astype(np.float32), code.astype(np.float32)), np.float64)
    v_cam = v @ rot.T + t
    cam = Camera.for_picture(cfg.size_px, cfg.size_px)
    scene = cycles_scene(model, v_cam, cam, detail, rng, cfg.samples, cfg.render_levels, k, cfg.eyes_and_brows)
    truth = {"row": row, "identity_index": int(corpus.identity[row]), "expression_index": int(corpus.expression[row]),
             "age_years": float(corpus.age[row]), "map_mm": detail, "identity": identity, "code": code,
             "rotation": rot, "translation_cm": t, "vertices_cam": v_cam, "camera": cam,
             "euler_deg": euler}  # fmt: skip
    return {"scene": scene, "truth": truth}


def train_pca(corpus, cfg: ImageEvalConfig, face_mask: np.ndarray):
    from ..model.baselines import corpus_pca

    ids = corpus.train_identities[: cfg.pca_identities]
    return corpus_pca(corpus, corpus.indices("train", identity=ids), cfg.pca_latent, face_mask > 0)


def evaluate_photo_fits(cfg: ImageEvalConfig = ImageEvalConfig(), checkpoint="default", mediapipe_model=None,
                        progress=None) -> dict:  # fmt: skip
    from ..api import DetailModel
    from ..corpus.anatomy import uv_anatomy
    from ..facemodel.ict import load_ict
    from .image_fit import project
    from .photo import PhotoFitConfig, fit_photo
    from .shading import fit_shading_pca, visible_texels

    say = progress or (lambda text: None)
    corpus = open_corpus(cfg.corpus)
    model = load_ict()
    dm = DetailModel.load(checkpoint)
    face = uv_anatomy(model, dm.size).face_mask
    t0 = time.perf_counter()
    pca, n_train = train_pca(corpus, cfg, face)
    say(f"PCA-{cfg.pca_latent} on {n_train} corpus TRAIN maps: {time.perf_counter() - t0:.0f} s")
    a, b = model.parts["face"]
    cases = []
    with tempfile.TemporaryDirectory(prefix="sdvae-eval-image-") as tmp:
        for k in range(cfg.cases + cfg.sampled_cases):
            sampled = k >= cfg.cases
            case = make_case(model, corpus, k, cfg, detail_model=dm if sampled else None)
            truth = case["truth"]
            t0 = time.perf_counter()
            rgb = render(case["scene"], Path(tmp) / f"case{k}.png")
            t_render = time.perf_counter() - t0
            photo_cfg = PhotoFitConfig(mediapipe_model=mediapipe_model, landmark_table=cfg.landmark_table,
                                       shading=cfg.shading)  # fmt: skip
            fit = fit_photo(rgb, photo_cfg, model=model, detail_model=dm)
            pca_fit = fit_shading_pca(fit.problem, pca, n_train, cfg.shading)
            vis = visible_texels(fit.problem, dm.size) & (face > 0.5)
            gt = truth["map_mm"]
            zero = np.zeros_like(gt)
            rows = {"zero": _rmse(zero, gt, vis), "pca128": _rmse(pca_fit.map_mm, gt, vis),
                    "sdvae": _rmse(fit.detail.map_mm, gt, vis)}  # fmt: skip
            oracle = _true_geometry_fits(model, truth, rgb, dm, pca, n_train, fit.age_years, cfg.shading)
            ovis = oracle["visible"] & (face > 0.5)
            rows_oracle = {"zero": _rmse(zero, gt, ovis), "pca128": _rmse(oracle["pca128"], gt, ovis),
                           "sdvae": _rmse(oracle["sdvae"], gt, ovis)}  # fmt: skip
            lm_true = project(truth["vertices_cam"][model.landmark_vertices], truth["camera"])
            dv = (fit.vertices_cam - truth["vertices_cam"])[a : b + 1] * 10.0
            result = {
                "case": k, "detail_source": "model sample" if sampled else "corpus test map",
                "corpus_row": truth["row"], "test_identity": truth["identity_index"],
                "corpus_expression": truth["expression_index"], "age_years": truth["age_years"],
                "fitted_age_years": fit.age_years, "pose_euler_deg": [float(x) for x in truth["euler_deg"]],
                "depth_cm": float(-truth["translation_cm"][2]), "face_width_px": fit.face.face_width_px,
                "visible_texels": int(vis.sum()), "truth_rms_mm": float(np.sqrt(np.mean(gt[vis] ** 2))),
                "detail_rmse_mm": rows,
                "detail_rmse_mm_true_geometry": rows_oracle,
                "landmark_rmse_px": {
                    "mediapipe": float(np.sqrt(((fit.face.landmarks_px - lm_true) ** 2).sum(1).mean())),
                    "fitted": float(np.sqrt(((fit.landmark_fit.landmarks_px - lm_true) ** 2).sum(1).mean())),
                },  # fmt: skip
                "vertex_rms_mm": float(np.sqrt((dv**2).sum(1).mean())),
                "vertex_rms_mm_centred": float(np.sqrt(((dv - dv.mean(0)) ** 2).sum(1).mean())),
                "detail_stats": {"sdvae": fit.report["detail"], "pca128": pca_fit.stats},
                "render_s": t_render, "fit_time_s": fit.report["time_s"], "fit_cpu_s": fit.report["cpu_s"],
            }  # fmt: skip
            cases.append(result)
            say(f"case {k} ({result['detail_source']}): RMSE zero/PCA/SDVAE "
                f"{rows['zero']:.4f}/{rows['pca128']:.4f}/{rows['sdvae']:.4f} mm; "
                f"landmarks {result['landmark_rmse_px']['fitted']:.2f} px; vertices {result['vertex_rms_mm']:.2f} "
                f"mm; render {t_render:.0f} s, fit {fit.report['total_s']:.0f} s; on the true large-scale face "
                + "/".join(f"{rows_oracle[m]:.4f}" for m in ("zero", "pca128", "sdvae")) + " mm")  # fmt: skip
    photos = photo_runs(Path(cfg.photos) if cfg.photos else PHOTOS, mediapipe_model, model, dm, say, cfg.shading)
    corpus_cases = [c for c in cases if c["detail_source"] == "corpus test map"]
    sampled_cases = [c for c in cases if c["detail_source"] == "model sample"]
    return {"config": dataclasses.asdict(cfg), "checkpoint": str(dm.source), "cases": corpus_cases,
            "summary": _summary(corpus_cases), "sampled_cases": sampled_cases,
            "sampled_summary": _summary(sampled_cases) if sampled_cases else None, "photos": photos}  # fmt: skip


def _true_geometry_fits(model, truth, rgb, dm, pca, n_train, age_years, shading: ShadingConfig) -> dict:
    """A diagnostic: the detail step on the TRUE large-scale face (light fitted on it), which separates the
    detail step's own error from the large-scale fit's misregistration."""
    from .image_light import fit_lighting
    from .photo import face_vertices
    from .shading import build_problem, fit_shading_pca, fit_shading_sdvae, visible_texels

    v, cam = truth["vertices_cam"], truth["camera"]
    light = fit_lighting(v, model.topology.triangles(), rgb, cam, face_vertices(model))
    problem = build_problem(model, v, light, rgb, cam, shading)
    sd = fit_shading_sdvae(problem, dm, truth["code"], age_years, shading)
    pc = fit_shading_pca(problem, pca, n_train, shading)
    return {"sdvae": sd.map_mm, "pca128": pc.map_mm, "visible": visible_texels(problem, dm.size)}


def photo_runs(folder: Path, mediapipe_model, model, dm, say, shading: ShadingConfig = ShadingConfig()) -> list[dict]:
    """fit-image end to end (fit and write) on every picture of a folder: success or the error, and the times."""
    from ..errors import SdvaeError
    from .photo import PhotoFitConfig, fit_photo, write_photo_fit

    out = []
    if not folder.is_dir():
        return out
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp"):
            continue
        t0 = time.perf_counter()
        try:
            with tempfile.TemporaryDirectory() as tmp:
                fit = fit_photo(p, PhotoFitConfig(mediapipe_model=mediapipe_model, shading=shading), model=model,
                                detail_model=dm)  # fmt: skip
                write_photo_fit(fit, tmp, model=model)
            r = fit.report
            row = {"photo": p.name, "ok": True, "total_s": time.perf_counter() - t0, "cpu_s": r["cpu_s"],
                   "time_s": r["time_s"], "landmark_rmse_px": r["landmark_rmse_px"]["after"],
                   "face_width_px": r["face_width_px"], "warnings": list(fit.warnings),
                   "detail": {k: r["detail"][k] for k in ("pair_mse_zero", "pair_mse_fit", "age_years",
                                                          "map_rms_mm", "evaluations")}}  # fmt: skip
        except SdvaeError as e:
            row = {
                "photo": p.name,
                "ok": False,
                "error": f"{type(e).__name__}: {e}",
                "total_s": time.perf_counter() - t0,
            }
        out.append(row)
        say(f"photo {p.name}: " + (f"ok, {row['total_s']:.0f} s" if row["ok"] else row["error"]))
    return out


def _summary(cases: list[dict]) -> dict:
    def mean(method):
        return float(np.mean([c["detail_rmse_mm"][method] for c in cases]))

    out = {f"{m}_mm": mean(m) for m in ("zero", "pca128", "sdvae")}
    out["sdvae_over_zero"] = out["sdvae_mm"] / out["zero_mm"]
    for m in ("zero", "pca128", "sdvae"):
        out[f"{m}_true_geometry_mm"] = float(np.mean([c["detail_rmse_mm_true_geometry"][m] for c in cases]))
    out["sdvae_over_zero_true_geometry"] = out["sdvae_true_geometry_mm"] / out["zero_true_geometry_mm"]
    out["pca128_over_zero"] = out["pca128_mm"] / out["zero_mm"]
    out["landmark_rmse_px"] = float(np.mean([c["landmark_rmse_px"]["fitted"] for c in cases]))
    out["mediapipe_landmark_rmse_px"] = float(np.mean([c["landmark_rmse_px"]["mediapipe"] for c in cases]))
    out["vertex_rms_mm"] = float(np.mean([c["vertex_rms_mm"] for c in cases]))
    out["vertex_rms_mm_centred"] = float(np.mean([c["vertex_rms_mm_centred"] for c in cases]))
    out["targets"] = {"sdvae_le_0.7_zero": out["sdvae_over_zero"] <= 0.7,
                      "sdvae_below_pca128": out["sdvae_mm"] < out["pca128_mm"]}  # fmt: skip
    return out
