"""Fit SDVAE to a 3D face scan (paper §4.1): the public entry points `load_scan`, `fit_scan` and `write_fit`.

    scan = load_scan("head.ply")                        # OBJ, PLY, STL, GLB/glTF; a mesh or a point cloud
    fit = fit_scan(scan, landmarks=read_landmarks("head.landmarks.json"))
    write_fit(fit, "out/")                              # detailed mesh, maps (EXR, mm), params, report

Stages: landmarks → robust similarity (Umeyama, outliers rejected) and the scan's unit → three rounds of
[large-scale fit (similarity, identity, expression; LBFGS) → detail extraction (rays from the fitted surface) and
dense refinement of the large-scale fit on those rays (`refine.py`) → detail fit (z, expression code, age; LBFGS)]
→ the detailed surface and its distances to the scan.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np

from ..errors import FitCancelled, FitError
from .align import UNITS_PER_CM, Similarity, resolve_units, robust_similarity, umeyama
from .detail_fit import DetailConfig, fit_sdvae
from .extract import ExtractConfig, ScanGeometry, extract_detail, texel_sampler
from .landmark_io import check_landmarks
from .mesh import (
    MAX_POINTS,
    Scan,
    boundary_vertices,
    check_units,
    load_scan,
    point_cloud_normals,
    subsample,
    vertex_normals,  # fmt: skip
)
from .refine import RefineConfig, refine_from_rays
from .shape import FitRegion, ScanTarget, ShapeConfig, ShapeFit, area_normals, fit_shape

__all__ = ["Scan", "ScanFit", "FitConfig", "load_scan", "fit_scan", "write_fit"]
log = logging.getLogger(__name__)

CROP_CM = 4.0  # scan points farther than this from the initial face area take no part in the fit


@dataclasses.dataclass(frozen=True)
class FitConfig:
    rounds: int = 3  # alternations of large-scale and detail fits (the paper: three)
    shape: ShapeConfig = ShapeConfig()
    refine_outer_iterations: int = 3  # correspondence updates of the large-scale fit in later rounds
    couple_weight: float = 1e-5  # later rounds: pull the large-scale expression towards the detail code
    extract: ExtractConfig = ExtractConfig()
    detail: DetailConfig = DetailConfig()
    extract_levels: int = 1  # subdivision of the surface the rays start from
    refine: RefineConfig = RefineConfig()  # dense Gauss-Newton steps on the rays' offsets after each ICP fit
    output_levels: int = 2  # subdivision of the detailed mesh (Blender's Subdivision 2 in the demo)
    max_points: int = MAX_POINTS
    distance_points: int = 50_000  # scan points for the scan-to-surface distances
    estimate_age: bool = True  # no age given: estimate it from the extracted detail (`age_estimate.py`) and hold it
    denoise: bool = True  # take the scanner's noise out of the last extraction (`denoise.py`) when the denoiser ships

    def with_iterations(self, n: int | None) -> FitConfig:
        """`--iterations N`: N LBFGS iterations per stage (large-scale inner loop and detail fit)."""
        if n is None:
            return self
        return dataclasses.replace(
            self,
            shape=dataclasses.replace(self.shape, inner_iterations=max(1, n)),
            detail=dataclasses.replace(self.detail, iterations=max(1, n), refine_iterations=max(1, n // 3)),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class ScanFit:
    identity: np.ndarray  # (100,) face-model identity coefficients
    expression: np.ndarray  # (53,) expression coefficients in [0, 1] (also the detail's expression code)
    age_years: float
    z_id: np.ndarray  # (Z,) SDVAE identity code
    similarity: Similarity  # model cm -> scan units
    units: str  # "mm", "cm", "m" or "face"
    mm_per_unit: float
    extracted_map_mm: np.ndarray  # (H, W) float32, high-passed, 0 where invalid
    mask: np.ndarray  # (H, W) bool: texels where the scan was measured
    fitted_map_mm: np.ndarray  # (H, W) float32: the detail model's map (complete where the scan has holes)
    report: dict
    landmarks: np.ndarray  # (68, 3) the landmarks used, scan space (NaN unknown)
    detail_expression: np.ndarray  # (E,) the detail fit's expression code
    mesh_vertices: np.ndarray  # (V', 3) float32 the detailed, subdivided face in scan units
    mesh_topology: object  # FaceTopology of the subdivided face (quads, UVs)
    warnings: tuple[str, ...] = ()
    scan_name: str = "scan"
    denoised_map_mm: np.ndarray | None = None  # (H, W) the extracted map with the scanner's noise taken out

    @property
    def scan_detail_mm(self) -> np.ndarray:
        """(H, W) the scan's own detail: the denoised extraction (the raw one without a denoiser)."""
        return self.extracted_map_mm if self.denoised_map_mm is None else self.denoised_map_mm

    @property
    def completed_map_mm(self) -> np.ndarray:
        """(H, W) the scan's own detail where it was measured (denoised), the fitted map elsewhere (what a
        residual edit should start from: `DetailModel.edit(fit.completed_map_mm, fit.z_id, ...)`)."""
        return np.where(self.mask, self.scan_detail_mm, self.fitted_map_mm).astype(np.float32)


class _Clock:
    def __init__(self, progress, cancel, total: int):
        self.progress, self.cancel, self.total, self.done = progress, cancel, total, 0
        self.times: dict[str, float] = {}

    def check(self):
        if self.cancel is not None and self.cancel():
            raise FitCancelled("the fit was cancelled; nothing was written")

    def stage(self, name: str, fn, *args, weight: int = 1, **kwargs):
        self.check()
        start = time.perf_counter()

        def step(f):
            self.check()
            if self.progress is not None:
                self.progress(name, (self.done + weight * f) / self.total)

        step(0.0)
        out = fn(*args, step=step, **kwargs) if "step" in kwargs or _takes_step(fn) else fn(*args, **kwargs)
        key = name.split(" ")[0]
        self.times[key] = self.times.get(key, 0.0) + time.perf_counter() - start
        self.done += weight
        step(0.0)
        return out


def _takes_step(fn) -> bool:
    import inspect

    return "step" in inspect.signature(fn).parameters


def fit_scan(
    scan: Scan,
    *,
    landmarks=None,
    checkpoint="default",
    iterations: int | None = None,
    units: str = "auto",
    age_years: float | None = None,
    progress: Callable[[str, float], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    config: FitConfig | None = None,
    face_model=None,
    detail_model=None,
) -> ScanFit:
    """Fit the face model and the detail model to a scan.

    Args:
        scan: from `load_scan` (or `mesh.clean_scan` for arrays).
        landmarks: (68, 3) Multi-PIE landmarks in the scan's space and unit, NaN rows unknown; None: detected by
            `sdvae_addon.fit.landmarks.detect_scan_landmarks` when that module is installed.
        checkpoint: the detail model ("default", a .safetensors file or a run folder); `detail_model` (an
            api.DetailModel) overrides it.
        iterations: LBFGS iterations per stage (None: the defaults of FitConfig).
        units: "auto" (the scan's declared unit, else guessed from the face's size), "mm", "cm", "m", or "face"
            (a scan without a real unit: the face model's size sets the scale).
        age_years: the person's age when known: the detail fit holds it there (None: estimated from the first
            extraction by the age estimator beside the checkpoint, `age_estimate.py`, and held; fitted with the rest
            where there is none or the scan's detail is unlike the corpus').
        progress: progress(stage, fraction of the whole fit); cancel: returns True to abort (FitCancelled).
    Raises FitError (no landmarks, a face that cannot be found), UnitsError, FitCancelled, InputFileError.
    """
    check_units(units)
    cfg = (config or FitConfig()).with_iterations(iterations)
    if age_years is not None:
        cfg = dataclasses.replace(cfg, detail=dataclasses.replace(cfg.detail, age_years=float(age_years)))
    denoiser = None
    if cfg.denoise:
        from .denoise import load_denoiser

        denoiser = load_denoiser()  # None: not shipped (a source checkout before `make scan-denoiser`)
    clock = _Clock(progress, cancel, total=2 + 3 * cfg.rounds + 1 + (denoiser is not None))
    t_start = time.perf_counter()
    warnings = list(scan.notes)
    from ..api import DetailModel
    from ..corpus.anatomy import uv_anatomy
    from ..facemodel.ict import load_ict

    lm = clock.stage("landmarks", _landmarks, scan, landmarks)  # first: a missing file fails before any loading
    model = face_model or clock.stage("load", load_ict)
    dm = detail_model or clock.stage("load", DetailModel.load, checkpoint)
    size = dm.size
    face_mask = uv_anatomy(model, size).face_mask
    region = FitRegion.of(model)
    unit = units if units != "auto" else scan.units
    init, units_info, inliers = _initial_similarity(model, lm, unit)
    if (~inliers & np.isfinite(lm).all(axis=1)).any():
        warnings.append(f"{int((~inliers & np.isfinite(lm).all(1)).sum())} landmarks rejected as outliers")
    if len(scan.vertices) > cfg.max_points:
        warnings.append(
            f"the scan has {len(scan.vertices):,} vertices (> {cfg.max_points:,}): the fit uses a random "
            f"{cfg.max_points:,}-point subsample; detail extraction uses the full mesh"
        )
    target, flip = _target(scan, init, model, region, cfg)
    if flip:
        warnings.append("the scan's normals point inwards: they were flipped")
    geom = ScanGeometry.build(scan.vertices, scan.faces, flip=flip)
    sampler = texel_sampler(model, size, cfg.extract_levels)  # one ray a texel: the rounds' steps
    fine_sampler = texel_sampler(model, size * max(1, cfg.extract.supersample), cfg.extract_levels)  # the last map
    lm_model = init.inverse_apply(np.nan_to_num(lm))
    shape_cfg = dataclasses.replace(cfg.shape, free_scale=not units_info.metric)
    age_source = "given" if cfg.detail.age_years is not None else "fitted"
    estimator = age_estimate = None
    if age_source == "fitted" and cfg.estimate_age:
        from .age_estimate import load_beside

        estimator = load_beside(dm.source)  # None: a checkpoint without one fits the age with the rest
    shape = detail = extraction = denoised = None
    for r in range(cfg.rounds):
        scfg = (
            shape_cfg
            if r == 0
            else dataclasses.replace(  # warm-started: no coarse-to-fine prior again
                shape_cfg,
                outer_iterations=cfg.refine_outer_iterations,
                rigid_iterations=0,
                prior_anneal=1.0,
                polish_iterations=1,
            )
        )
        shape = clock.stage(
            f"shape {r + 1}/{cfg.rounds}", fit_shape, model, target, lm_model, inliers, init, scfg,
            identity0=None if shape is None else shape.identity,
            expression0=None if shape is None else shape.expression,
            delta0=None if shape is None else shape.delta,
            couple_expression=None if detail is None else detail.expression, couple_weight=cfg.couple_weight,
        )  # fmt: skip
        final = fine_sampler if r == cfg.rounds - 1 else sampler  # sub-texel rays for the map the fit keeps
        if cfg.refine.iterations > 0:  # the rays' offsets refine the fit densely; the extraction comes with it
            shape, extraction = clock.stage(f"refine {r + 1}/{cfg.rounds}", _refine, model, sampler, final, shape,
                                            init, geom, units_info, face_mask, cfg)  # fmt: skip
        else:
            verts = np.asarray(model.vertices(shape.identity.astype(np.float32), shape.expression.astype(np.float32)))
            extraction = clock.stage(f"extract {r + 1}/{cfg.rounds}", extract_detail, final, verts, shape.similarity,
                                     units_info.mm_per_unit, geom, face_mask, cfg.extract)  # fmt: skip
        if not extraction.mask.any():
            raise FitError(
                "no part of the scan lies on the fitted face (0 valid texels): the landmarks do not match the scan "
                "or the scan holds no face; check the landmarks file"
            )
        if r == 0 and estimator is not None:  # the detail fit's own age is unreliable: held at the estimate
            from .age_estimate import UNLIKE_RMS_Z

            estimate, unlike = estimator.estimate(extraction.map_mm, extraction.mask)
            age_estimate = {"years": estimate, "feature_distance": unlike, "trusted_up_to": UNLIKE_RMS_Z}
            if unlike <= UNLIKE_RMS_Z:
                cfg = dataclasses.replace(cfg, detail=dataclasses.replace(cfg.detail, age_years=estimate))
                age_source = "estimated from the scan's detail"
            else:
                warnings.append(
                    f"the scan's detail is unlike the training corpus' (feature distance {unlike:.1f}; the corpus' "
                    f"held-out maps reach 2.0, trusted up to {UNLIKE_RMS_Z:g}: a noisy or coarse scan), so its age "
                    "cannot be read from it; the detail fit's age is used, which is unreliable: give the age "
                    "(--age, Fit to Scan's Age)"
                )
        measured = extraction.map_mm
        if r == cfg.rounds - 1 and denoiser is not None:  # the map the fit keeps (its 2 x 2 rays: what it learnt)
            suits, rms = denoiser.suits(extraction.map_mm, extraction.mask)
            if suits:
                denoised = measured = clock.stage("denoise", denoiser.apply, extraction.map_mm, extraction.mask)
            else:
                warnings.append(
                    f"the scan's detail (RMS {rms:.2f} mm) is far deeper than the scan denoiser's training scans' "
                    "(synthetic skin detail): it is kept as measured, not denoised"
                )
        detail = clock.stage(f"detail {r + 1}/{cfg.rounds}", fit_sdvae, dm, measured, extraction.mask,
                             shape.expression, cfg.detail, start=detail)  # fmt: skip
    fitted_map = (detail.map_mm * face_mask).astype(np.float32)
    scan_detail = extraction.map_mm if denoised is None else denoised
    change_rms = (
        float(np.sqrt(np.mean((denoised - extraction.map_mm)[extraction.mask] ** 2))) if denoised is not None else None
    )
    surf = clock.stage("compose", _compose, model, shape, fitted_map, cfg.output_levels, scan_detail)
    dist = _distances(scan, geom, surf, units_info.mm_per_unit, cfg.distance_points, size)
    clock.times["total"] = time.perf_counter() - t_start
    if progress is not None:
        progress("done", 1.0)
    report = {
        "scan": scan.name,
        "scan_vertices": int(len(scan.vertices)),
        "scan_faces": None if scan.faces is None else int(len(scan.faces)),
        "point_cloud": scan.faces is None,
        "units": units_info.name,
        "units_guessed": units_info.guessed,
        "mm_per_unit": units_info.mm_per_unit,
        "landmarks_used": int(inliers.sum()),
        "landmark_rms_mm": shape.stats["landmark_rms_mm"][-1],
        "icp_median_mm": shape.stats["icp_median_mm"][-1],
        "coverage": extraction.coverage,
        "rejected_texels": extraction.rejected,
        "detail_rmse_valid_mm": detail.stats["rmse_valid_mm"],
        "denoised": denoised is not None,
        "denoise_change_rms_mm": change_rms,
        "refinement": shape.stats.get("refine"),  # the last round's dense refinement: kept or not, and why
        "age_years": detail.age_years,
        "age_source": age_source,
        "age_estimate": age_estimate,
        "scan_to_surface_mm": dist,
        "time_s": {k: round(v, 3) for k, v in clock.times.items()},
        "warnings": warnings,
    }
    return ScanFit(
        shape.identity, shape.expression, detail.age_years, detail.z_id, shape.similarity, units_info.name,
        units_info.mm_per_unit, extraction.map_mm, extraction.mask, fitted_map, report, lm, detail.expression,
        surf["detailed"], surf["topology"], tuple(warnings), scan.name, denoised,
    )  # fmt: skip


def _refine(model, sampler, final, shape: ShapeFit, init: Similarity, geom, units_info, face_mask, cfg: FitConfig):
    """The ICP fit refined on the extraction's rays (`refine.py`): (ShapeFit, Extraction by `final`)."""
    ref = refine_from_rays(
        model, sampler, shape.identity, shape.expression, shape.similarity, geom, units_info.mm_per_unit, face_mask,
        cfg.extract, cfg.refine, free_scale=not units_info.metric, final_sampler=final,
    )  # fmt: skip
    sim = ref.similarity  # = init ∘ delta
    delta = Similarity(
        sim.scale / init.scale,
        init.rotation.T @ sim.rotation,
        init.rotation.T @ (sim.translation - init.translation) / init.scale,
    )
    stats = dict(shape.stats, refine=ref.stats)
    return ShapeFit(sim, ref.identity, ref.expression, delta, stats), ref.extraction


def _landmarks(scan: Scan, landmarks) -> np.ndarray:
    if landmarks is not None:
        return check_landmarks(landmarks)
    try:
        from . import landmarks as auto  # written beside this package (MediaPipe on a render of the scan)
    except ImportError:
        raise FitError(
            "no landmarks given and automatic landmark detection is not installed: give a file of the 68 "
            "Multi-PIE landmarks in the scan's space with --landmarks FILE (.txt, .npy or .json)"
        ) from None
    found = auto.detect_scan_landmarks(scan)
    pts = np.asarray(found.points, np.float64).copy()
    pts[~np.asarray(found.found, bool)] = np.nan
    return check_landmarks(pts, "detected landmarks")


def _initial_similarity(model, lm: np.ndarray, unit: str):
    src = np.asarray(model.neutral_cm, np.float64)[model.landmark_vertices]
    robust = robust_similarity(src, lm)
    info = resolve_units(robust.similarity.scale, unit)
    sim = robust.similarity
    if info.metric:  # a real unit fixes the scale: the face model is metric, its identity modes set the size
        s = UNITS_PER_CM[info.name]
        rigid = umeyama(src[robust.inliers] * s, lm[robust.inliers], with_scale=False)
        sim = Similarity(s, rigid.rotation, rigid.translation)
    return sim, info, robust.inliers


def _target(scan: Scan, init: Similarity, model, region: FitRegion, cfg: FitConfig) -> tuple[ScanTarget, bool]:
    from scipy.spatial import cKDTree

    pts = init.inverse_apply(scan.vertices)
    neutral = np.asarray(model.neutral_cm, np.float64)[region.vertices]
    d, near = cKDTree(neutral).query(pts, distance_upper_bound=CROP_CM)
    crop = np.flatnonzero(np.isfinite(d))
    if len(crop) < 100:
        raise FitError(
            f"only {len(crop)} scan points lie within {CROP_CM:g} cm of the face placed by the landmarks: the "
            "landmarks do not match the scan (another order, another space or unit?); check the landmarks file"
        )
    keep = crop[subsample(pts[crop], cfg.max_points, seed=2)] if len(crop) > cfg.max_points else crop
    flip = False
    import torch

    mn = area_normals(torch.as_tensor(neutral), region.triangles).numpy()
    if scan.faces is not None:
        n = vertex_normals(scan.vertices, scan.faces) @ init.rotation  # into the model frame
        agree = np.median((n[crop] * mn[near[crop]]).sum(-1))
        flip = bool(agree < 0)
        normals = -n[keep] if flip else n[keep]
        border = boundary_vertices(scan.faces, len(scan.vertices))[keep]
    else:  # a cloud: normals from each point's neighbours, turned towards the placed face model's
        normals = point_cloud_normals(pts[keep])
        normals *= np.sign((normals * mn[near[keep]]).sum(-1) + 1e-12)[:, None]
        border = np.zeros(len(keep), bool)
    p = pts[keep]
    sample = subsample(p, cfg.shape.scan_points, seed=3)
    return ScanTarget(p, normals, border, cKDTree(p), sample), flip


def _compose(model, shape, map_mm: np.ndarray, levels: int, extracted_mm: np.ndarray) -> dict:
    from ..detail.compose import compose_detail

    verts = np.asarray(model.vertices(shape.identity.astype(np.float32), shape.expression.astype(np.float32)))
    sub = _subdivision(model, levels)
    out = compose_detail(verts, model.topology, map_mm, model.skin_mask(), subdivision=sub)
    to_scan = shape.similarity
    ex = compose_detail(verts, model.topology, extracted_mm, model.skin_mask(), subdivision=sub)
    return {
        "extracted": to_scan.apply(np.asarray(ex.vertices_cm, np.float64)),
        "base": to_scan.apply(np.asarray(out.base_vertices_cm, np.float64)),
        "detailed": to_scan.apply(np.asarray(out.vertices_cm, np.float64)).astype(np.float32),
        "normals": np.asarray(out.normals, np.float64) @ to_scan.rotation.T,
        "topology": out.topology,
        "uv": out.topology.vertex_uvs(len(out.vertices_cm)),
    }


_SUBDIVISIONS: dict = {}


def _subdivision(model, levels: int):
    from ..detail.subdivide import subdivide

    key = (id(model), levels)
    if key not in _SUBDIVISIONS:
        _SUBDIVISIONS.clear()
        _SUBDIVISIONS[key] = subdivide(model.topology, model.num_vertices, levels) if levels else None
    return _SUBDIVISIONS[key]


def _distances(scan: Scan, geom: ScanGeometry, surf: dict, mm_per_unit: float, count: int, size: int) -> dict:
    """Scan-to-surface distance (mm) of scan points over the face's unit-tile skin: the large-scale surface, with
    the fitted details, and with the extracted map itself (the scan's own detail, where it was measured);
    point-to-plane to the nearest vertex of the dense subdivided surface."""
    from scipy.spatial import cKDTree

    uv = surf["uv"]
    on_face = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv <= 1).all(1)
    base = surf["base"]
    q = scan.vertices[subsample(scan.vertices, count, seed=4)]
    d, j = cKDTree(base).query(q)
    spacing_mm = geom.spacing * mm_per_unit
    keep = on_face[j] & (d * mm_per_unit < max(5.0, 3 * spacing_mm))
    out = {"points": int(keep.sum())}
    meshes = (("before_details", base), ("after_details", surf["detailed"].astype(np.float64)),
              ("with_extracted_map", surf["extracted"]))  # fmt: skip
    for name, verts in meshes:
        dd, jj = cKDTree(verts).query(q[keep])
        r = np.abs(((q[keep] - verts[jj]) * surf["normals"][jj]).sum(-1)) * mm_per_unit
        out[name] = {"median": float(np.median(r)), "p90": float(np.percentile(r, 90)),
                     "p99": float(np.percentile(r, 99))} if len(r) else None  # fmt: skip
    return out


def write_fit(fit: ScanFit, out_dir) -> dict:
    """Write the fit into out_dir (created): detailed mesh (OBJ, scan space and unit, UVs), extracted and fitted
    maps (EXR, mm), the validity mask (PNG), params.json and report.json, each atomically. Returns name -> Path."""
    from .output import write_outputs

    return write_outputs(fit, out_dir)
