"""Fitting to 3D scans (issue 18): every stage against known truth on synthetic scans, the real LeePerrySmith scan
end to end, bad input by type and message."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from sdvae_addon.errors import FitCancelled, FitError, InputFileError, ShapeError, UnitsError

ROOT = Path(__file__).resolve().parent.parent
LPS = ROOT.parent / "shared" / "assets" / "scans" / "LeePerrySmith" / "LeePerrySmith.glb"
LPS_LANDMARKS = ROOT / "tests" / "data" / "LeePerrySmith.landmarks.json"


@pytest.fixture(scope="module")
def generator(ict_model):
    from sdvae_addon.corpus.generator import DetailGenerator

    return DetailGenerator(ict_model)


@pytest.fixture(scope="module")
def detail_model():
    from sdvae_addon.api import DetailModel

    return DetailModel.load("default")


@pytest.fixture(scope="module")
def synthetic(ict_model, generator):
    from sdvae_addon.fit.synthetic import make_synthetic_scan

    return make_synthetic_scan(ict_model, generator, seed=5, levels=1, hole="cheek", units="mm", noise_mm=0.01)


def quick_config(**kw):
    from sdvae_addon.fit.detail_fit import DetailConfig
    from sdvae_addon.fit.scan import FitConfig
    from sdvae_addon.fit.shape import ShapeConfig

    base = FitConfig(
        rounds=1, output_levels=1, shape=ShapeConfig(outer_iterations=8, inner_iterations=3, polish_iterations=1),
        detail=DetailConfig(iterations=1, start_ages_years=(40.0,)),
    )  # fmt: skip
    return dataclasses.replace(base, **kw)


def rotation_error_deg(a, b) -> float:
    r = a.T @ b
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


# ---------------------------------------------------------------------------------------------- similarity, units
def test_robust_similarity_recovers_pose_and_rejects_outliers():
    from sdvae_addon.fit.align import Similarity, robust_similarity
    from sdvae_addon.fit.synthetic import random_rotation

    rng = np.random.default_rng(0)
    src = rng.normal(0, 5, (68, 3))
    truth = Similarity(10.0, random_rotation(rng, 170), np.array([100.0, -50.0, 3.0]))
    dst = truth.apply(src)
    bad = [3, 17, 40, 41, 60]
    dst[bad] += rng.normal(0, 80, (5, 3))  # 8 cm off in mm: wrong detections
    dst[[10, 11]] = np.nan  # unknown
    fit = robust_similarity(src, dst)
    assert abs(fit.similarity.scale - 10.0) < 1e-9
    np.testing.assert_allclose(fit.similarity.rotation, truth.rotation, atol=1e-9)
    np.testing.assert_allclose(fit.similarity.translation, truth.translation, atol=1e-6)
    assert set(np.flatnonzero(~fit.inliers)) == set(bad) | {10, 11}


def test_units_from_the_fitted_scale():
    from sdvae_addon.fit.align import resolve_units

    assert resolve_units(9.0).name == "mm" and resolve_units(9.0).guessed
    assert resolve_units(1.2).name == "cm"
    assert resolve_units(0.011).name == "m"
    assert resolve_units(0.2, "face").mm_per_unit == pytest.approx(50.0)
    with pytest.raises(UnitsError, match="cannot guess the scan's unit.*--units face"):
        resolve_units(0.2)
    with pytest.raises(UnitsError, match="with --units mm the scan's face would be 0.1×"):
        resolve_units(1.0, "mm")


def test_too_few_landmarks_is_a_fit_error():
    from sdvae_addon.fit.align import robust_similarity

    pts = np.full((68, 3), np.nan)
    pts[:4] = np.eye(4, 3)
    with pytest.raises(FitError, match="only 4 of 68 landmarks are known"):
        robust_similarity(np.random.default_rng(0).normal(size=(68, 3)), pts)


# ---------------------------------------------------------------------------------------------- files
def test_landmark_files_round_trip(tmp_path):
    from sdvae_addon.fit.landmark_io import LANDMARK_NAMES, read_landmarks, write_landmarks

    pts = np.random.default_rng(1).normal(size=(68, 3))
    pts[5] = np.nan
    np.savetxt(tmp_path / "a.txt", pts)
    np.save(tmp_path / "a.npy", pts)
    (tmp_path / "a.json").write_text(json.dumps([None if np.isnan(p).any() else p.tolist() for p in pts]))
    write_landmarks(tmp_path / "named.json", pts)
    named = json.loads((tmp_path / "named.json").read_text())
    assert list(named)[30] == LANDMARK_NAMES[30] == "nose_bridge_4" and named[LANDMARK_NAMES[5]] is None
    for name in ("a.txt", "a.npy", "a.json", "named.json"):
        got = read_landmarks(tmp_path / name)
        np.testing.assert_allclose(got, pts, rtol=1e-12, equal_nan=True)
    (tmp_path / "partial.json").write_text(json.dumps({"nose_bridge_4": [1, 2, 3]}))
    assert np.isfinite(read_landmarks(tmp_path / "partial.json")).all(axis=1).sum() == 1
    np.savetxt(tmp_path / "short.txt", pts[:60])
    with pytest.raises(InputFileError, match=r"expected 68 points .* got shape \(60, 3\)"):
        read_landmarks(tmp_path / "short.txt")
    (tmp_path / "bad.json").write_text(json.dumps({"nose": [1, 2, 3]}))
    with pytest.raises(InputFileError, match="unknown landmark names"):
        read_landmarks(tmp_path / "bad.json")


def test_load_scan_formats_and_bad_files(tmp_path, synthetic):
    import trimesh

    from sdvae_addon.fit.mesh import clean_scan, load_scan

    v, f = synthetic.scan.vertices, synthetic.scan.faces
    mesh = trimesh.Trimesh(v, f, process=False)
    for ext in ("obj", "ply", "stl", "glb"):
        mesh.export(tmp_path / f"s.{ext}")
        s = load_scan(tmp_path / f"s.{ext}")
        assert s.faces is not None and len(s.faces) == len(f)
        assert len(s.vertices) == len(v)
        assert np.abs(np.sort(s.vertices, 0) - np.sort(v, 0)).max() < 1e-5 * np.ptp(v)  # float32 in STL, GLB
    trimesh.PointCloud(v[:5000]).export(tmp_path / "cloud.ply")
    cloud = load_scan(tmp_path / "cloud.ply")
    assert cloud.is_point_cloud and len(cloud.vertices) == 5000
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(InputFileError, match="holds no geometry"):
        load_scan(tmp_path / "empty.obj")
    with pytest.raises(InputFileError, match="degenerate: its points lie on a line"):
        clean_scan(np.outer(np.arange(500.0), [1, 2, 3]), None)
    with pytest.raises(InputFileError, match="lie on a plane"):
        clean_scan(np.c_[np.random.default_rng(0).normal(size=(500, 2)), np.zeros(500)], None)
    with pytest.raises(InputFileError, match="unsupported scan format '.fbx'"):
        (tmp_path / "x.fbx").write_text("x")
        load_scan(tmp_path / "x.fbx")
    with pytest.raises(InputFileError, match="scan not found"):
        load_scan(tmp_path / "missing.ply")
    nan = v.copy()
    nan[:10] = np.nan
    s = clean_scan(nan, f)
    assert len(s.vertices) <= len(v) - 10 and any("NaN" in n for n in s.notes)


# ---------------------------------------------------------------------------------------------- geometry kernels
def test_area_normals_match_a_loop_and_have_gradients():
    import torch

    from sdvae_addon.fit.shape import area_normals

    rng = np.random.default_rng(2)
    x = rng.normal(size=(12, 3))
    tris = np.array([rng.choice(12, 3, replace=False) for _ in range(20)])
    want = np.zeros((12, 3))
    for a, b, c in tris:
        n = np.cross(x[b] - x[a], x[c] - x[a])
        for k in (a, b, c):
            want[k] += n
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    xt = torch.tensor(x, requires_grad=True)
    torch.testing.assert_close(area_normals(xt, tris), torch.tensor(want))
    assert torch.autograd.gradcheck(lambda y: area_normals(y, tris), (xt,))


def test_cast_rays_hit_a_sphere_at_the_analytic_distance():
    import trimesh

    from sdvae_addon.fit.extract import ScanGeometry, cast_rays

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    geom = ScanGeometry.build(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    rng = np.random.default_rng(3)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    offset = rng.uniform(-0.5, 0.5, 500)
    hits = cast_rays(geom, d * (10.0 + offset[:, None]), d, max_t=1.0)
    # The facets lie inside the sphere by up to the sagitta (edges ~0.3 -> ~0.003): t = -offset within that.
    np.testing.assert_allclose(hits.t, -offset, atol=4e-3)
    assert np.abs(hits.t + offset).mean() < 2.5e-3
    assert (hits.cos > 0.999).all()  # hit from outside along the outward normal
    far = cast_rays(geom, d * 12.0, d, max_t=1.0)
    assert np.isnan(far.t).all()


# ---------------------------------------------------------------------------------------------- stages
def test_extraction_recovers_the_map_and_masks_the_hole(ict_model, generator, synthetic):
    from scipy import ndimage

    from sdvae_addon.fit.extract import ScanGeometry, extract_detail, texel_sampler

    syn = synthetic
    geom = ScanGeometry.build(syn.scan.vertices, syn.scan.faces)
    face = generator.anatomy.face_mask
    ex = extract_detail(texel_sampler(ict_model, 256, 1), syn.base_cm, syn.similarity, 1.0, geom, face)
    visible = ex.mask & (face > 0.5) & ~syn.missing
    zero = np.sqrt(np.mean(syn.map_mm[visible] ** 2))
    err = np.sqrt(np.mean((ex.map_mm - syn.map_mm)[visible] ** 2))
    assert err < 0.7 * zero  # 0.01 mm of scanner noise a vertex is in the extracted map
    assert np.corrcoef(ex.map_mm[visible], syn.map_mm[visible])[0, 1] > 0.6
    # Nothing is measured where the scan has no surface (faces straddling the hole's edge keep ~2 texels of it).
    hole = ndimage.binary_erosion(syn.missing, iterations=4) & (face > 0.5)
    assert hole.sum() > 500 and not (ex.mask & hole).any()
    assert ex.coverage > 0.7


def test_synthetic_holes_cut_the_skin_and_a_half_scan_loses_its_eye(ict_model, generator):
    """The eyeballs have UV layouts of their own: a hole is cut by the skin's UVs only, so a cheek hole leaves both
    eyes whole, and a half scan has no eyeball on its hidden side (a floating eye without its lids pulled the
    large-scale fit's eyelids onto it: eyeWide_L, eyeSquint_L and eyeLookDown_L at 1 for a true 0)."""
    from scipy.spatial import cKDTree

    from sdvae_addon.fit.synthetic import HALF_SCAN_EYE, make_synthetic_scan

    def eye_cover(hole):
        syn = make_synthetic_scan(ict_model, generator, seed=3, levels=1, hole=hole, units="cm", noise_mm=0.0)
        tree = cKDTree(syn.similarity.inverse_apply(syn.scan.vertices))
        out = {}
        for part in ("eyeball_left", "eyeball_right"):
            lo, hi = ict_model.parts[part]
            d, _ = tree.query(syn.base_cm[lo : hi + 1])
            out[part] = float(np.mean(d < 0.1))  # within 1 mm (measured: a scanned eye's farthest 0.7 mm)
        return out

    half, cheek = eye_cover("half"), eye_cover("cheek")
    other = ({"eyeball_left", "eyeball_right"} - {HALF_SCAN_EYE}).pop()
    assert half[HALF_SCAN_EYE] < 0.15 and half[other] == 1.0, half  # hidden: 8 % within 1 mm of the remaining skin
    assert cheek == {"eyeball_left": 1.0, "eyeball_right": 1.0}, cheek


def test_sub_texel_rays_average_the_scans_noise(ict_model, generator):
    """2 × 2 rays a texel on a dense noisy scan: closer to the true map than one ray, and the same map shape."""
    from sdvae_addon.fit.extract import ScanGeometry, extract_detail, texel_sampler
    from sdvae_addon.fit.synthetic import make_synthetic_scan

    syn = make_synthetic_scan(ict_model, generator, seed=7, levels=2, hole=None, units="mm", noise_mm=0.04)
    geom = ScanGeometry.build(syn.scan.vertices, syn.scan.faces)
    face = generator.anatomy.face_mask
    one, four = (
        extract_detail(texel_sampler(ict_model, 256 * ss, 1), syn.base_cm, syn.similarity, 1.0, geom, face)
        for ss in (1, 2)
    )
    assert four.map_mm.shape == (256, 256)
    both = one.mask & four.mask & (face > 0.5)
    assert both.sum() > 0.95 * one.mask.sum()
    err1, err4 = (np.sqrt(np.mean((e.map_mm - syn.map_mm)[both] ** 2)) for e in (one, four))
    assert err4 < 0.95 * err1  # measured 0.0330 against 0.0362 mm (noise 0.04 mm a vertex)


def test_dense_refinement_recovers_the_shape_from_the_rays(ict_model, generator, synthetic):
    """A large-scale fit 1.2 mm off (coefficients, rotation, translation) is brought back by the rays alone, and
    its extracted detail with it (measured: 1.20 → 0.028 mm; map error 0.187 → 0.0200 mm, the true shape's 0.0194)."""
    from scipy.spatial.transform import Rotation

    from sdvae_addon.fit.align import Similarity
    from sdvae_addon.fit.extract import ScanGeometry, extract_detail, texel_sampler
    from sdvae_addon.fit.refine import refine_from_rays
    from sdvae_addon.fit.shape import limit_vertices

    syn = synthetic
    rng = np.random.default_rng(3)
    ident = syn.identity + rng.normal(0, 0.08, syn.identity.shape)
    expr = np.clip(syn.expression + rng.normal(0, 0.04, syn.expression.shape), 0, 1)
    s = syn.similarity
    off = Similarity(s.scale, s.rotation @ Rotation.from_rotvec([0.004, -0.003, 0.002]).as_matrix(),
                     s.translation + [0.2, -0.15, 0.1])  # fmt: skip
    geom = ScanGeometry.build(syn.scan.vertices, syn.scan.faces)
    face = generator.anatomy.face_mask
    sampler = texel_sampler(ict_model, 256, 1)
    true_v = s.apply(limit_vertices(ict_model, syn.identity, syn.expression))

    def surface_mm(i, e, sim):
        return float(np.sqrt(((true_v - sim.apply(limit_vertices(ict_model, i, e))) ** 2).sum(1).mean()))

    visible = (face > 0.5) & ~syn.missing

    def map_err(ex):
        m = ex.mask & visible
        return float(np.sqrt(np.mean((ex.map_mm - syn.map_mm)[m] ** 2)))

    verts = np.asarray(ict_model.vertices(ident.astype(np.float32), expr.astype(np.float32)))
    before = extract_detail(sampler, verts, off, 1.0, geom, face)
    exact = extract_detail(sampler, syn.base_cm, s, 1.0, geom, face)
    ref = refine_from_rays(ict_model, sampler, ident, expr, off, geom, 1.0, face)
    assert surface_mm(ident, expr, off) > 1.0
    assert surface_mm(ref.identity, ref.expression, ref.similarity) < 0.1 * surface_mm(ident, expr, off)
    assert ((ref.expression >= 0) & (ref.expression <= 1)).all()
    assert ref.similarity.scale == s.scale  # a metric scan keeps its scale
    assert map_err(before) > 5 * map_err(exact)
    assert map_err(ref.extraction) < 1.1 * map_err(exact)
    assert ref.stats["offset_rms_mm"][-1] < ref.stats["offset_rms_mm"][0]
    # the other direction agrees (measured: the scan's points' median distance 0.34 → 0.026 mm), so it is kept
    d = ref.stats["scan_to_surface_mm"]
    assert ref.stats["accepted"] and d["after"]["median"] < 0.2 * d["before"]["median"]


def test_fit_synthetic_scan_end_to_end(tmp_path, ict_model, detail_model, synthetic):
    """A synthetic scan in mm with inverted normals: pose, surface, unit, details and the files written."""
    from scipy import ndimage

    from sdvae_addon.detail import mapio
    from sdvae_addon.fit.mesh import Scan
    from sdvae_addon.fit.scan import fit_scan, write_fit
    from sdvae_addon.fit.shape import limit_vertices

    syn = synthetic
    inverted = Scan(syn.scan.vertices, syn.scan.faces[:, ::-1].copy(), "inverted")
    stages = []
    fit = fit_scan(inverted, landmarks=syn.landmarks, face_model=ict_model, detail_model=detail_model,
                   config=quick_config(), progress=lambda s, f: stages.append((s, f)))  # fmt: skip
    assert fit.units == "mm" and fit.report["units_guessed"]
    assert any("normals point inwards" in w for w in fit.warnings)
    assert rotation_error_deg(fit.similarity.rotation, syn.similarity.rotation) < 0.4
    true_v = syn.similarity.apply(limit_vertices(ict_model, syn.identity, syn.expression))
    fit_v = fit.similarity.apply(limit_vertices(ict_model, fit.identity, fit.expression))
    assert np.sqrt(((true_v - fit_v) ** 2).sum(1).mean()) < 0.35  # mm: the mean face is ~3 mm off
    mean_face = syn.similarity.apply(limit_vertices(ict_model, 0 * fit.identity, 0 * fit.expression))
    assert np.sqrt(((true_v - mean_face) ** 2).sum(1).mean()) > 1.5
    d = fit.report["scan_to_surface_mm"]
    # The extracted detail brings the surface to the scan; the shipped checkpoint's fit is weak (README) and only
    # has to stay close.
    assert d["before_details"]["median"] < 0.1
    assert d["with_extracted_map"]["median"] < 0.8 * d["before_details"]["median"]
    assert d["after_details"]["median"] < 1.2 * d["before_details"]["median"]
    assert 0.7 < fit.report["coverage"] < 1.0
    # this scan is Subdivision 1 (coarser than the map's texels): its extracted detail is unlike the corpus' maps
    # (measured: feature distance 2.7, trusted up to 2.4), so the estimate (40 years for 22) is not used
    assert fit.report["age_source"] == "fitted" and fit.report["age_estimate"]["feature_distance"] > 2.4
    assert any("give the age" in w for w in fit.warnings)
    assert (fit.mask & ndimage.binary_erosion(syn.missing, iterations=4)).sum() < 0.01 * syn.missing.sum()
    assert stages[-1][1] == pytest.approx(1.0) and [f for _, f in stages] == sorted(f for _, f in stages)
    paths = write_fit(fit, tmp_path / "out")
    np.testing.assert_array_equal(mapio.read_map(paths["fitted_map"]), fit.fitted_map_mm)
    completed = mapio.read_map(paths["completed_map"])
    # the scan's detail is kept denoised (the shipped scan denoiser), the raw extraction beside it
    assert fit.report["denoised"] and fit.denoised_map_mm is not None
    np.testing.assert_array_equal(mapio.read_map(paths["denoised_map"]), fit.denoised_map_mm)
    np.testing.assert_array_equal(mapio.read_map(paths["extracted_map"]), fit.extracted_map_mm)
    assert 0 < fit.report["denoise_change_rms_mm"] < 0.5 * np.sqrt(np.mean(fit.extracted_map_mm[fit.mask] ** 2))
    np.testing.assert_array_equal(completed[fit.mask], fit.denoised_map_mm[fit.mask])
    np.testing.assert_array_equal(completed[~fit.mask], fit.fitted_map_mm[~fit.mask])
    params = json.loads(paths["params"].read_text())
    assert params["units"] == "mm" and len(params["identity"]) == 100 and len(params["expression"]) == 53
    obj_vertices = sum(1 for line in paths["mesh"].open() if line.startswith("v "))
    assert obj_vertices == len(fit.mesh_vertices)


def test_point_cloud_fit_subsamples_and_estimates_normals(ict_model, detail_model, synthetic):
    from sdvae_addon.fit.mesh import clean_scan
    from sdvae_addon.fit.scan import fit_scan

    syn = synthetic
    cloud = clean_scan(syn.scan.vertices[::2], None, name="cloud")
    fit = fit_scan(cloud, landmarks=syn.landmarks, face_model=ict_model, detail_model=detail_model,
                   config=quick_config(max_points=20_000, denoise=False))  # fmt: skip
    assert fit.report["point_cloud"]
    # Denoise Scan off: the scan's detail is the extraction as measured
    assert not fit.report["denoised"] and fit.denoised_map_mm is None
    np.testing.assert_array_equal(fit.completed_map_mm[fit.mask], fit.extracted_map_mm[fit.mask])
    assert any("20,000-point subsample" in w for w in fit.warnings)
    assert rotation_error_deg(fit.similarity.rotation, syn.similarity.rotation) < 0.3
    assert fit.report["coverage"] > 0.6
    assert fit.report["scan_to_surface_mm"]["before_details"]["median"] < 0.2


def test_fit_errors_name_the_fix(ict_model, detail_model, synthetic, monkeypatch):
    from sdvae_addon.fit.scan import fit_scan

    syn = synthetic
    kw = dict(face_model=ict_model, detail_model=detail_model, config=quick_config())
    # No automatic detection installed (a core without the landmarks module): the error says what to give.
    import sdvae_addon.fit as fit_package

    monkeypatch.delattr(fit_package, "landmarks", raising=False)
    monkeypatch.setitem(sys.modules, "sdvae_addon.fit.landmarks", None)
    with pytest.raises(FitError, match="give a file of the 68 Multi-PIE landmarks .* --landmarks FILE"):
        fit_scan(syn.scan, **kw)
    far = syn.landmarks.copy()
    far[:34] += 500.0  # half of them half a metre off: not a face that matches the scan
    with pytest.raises(FitError, match="landmarks"):
        fit_scan(syn.scan, landmarks=far, **kw)
    with pytest.raises(FitCancelled, match="cancelled"):
        fit_scan(syn.scan, landmarks=syn.landmarks, cancel=lambda: True, **kw)
    with pytest.raises(UnitsError, match="with --units m"):
        fit_scan(syn.scan, landmarks=syn.landmarks, units="m", **kw)


def test_cli_fit_scan_reports_a_missing_file(tmp_path, capsys):
    from sdvae_addon.cli import main

    assert main(["fit-scan", str(tmp_path / "none.ply"), "--out", str(tmp_path / "o")]) == 2
    assert "error: scan not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(not LPS.exists(), reason="../shared/assets/scans/LeePerrySmith not available")
def test_lee_perry_smith_end_to_end(ict_model, detail_model):
    """The real scan (no unit: 'face'), landmarks from tests/data: the details bring the surface closer."""
    from sdvae_addon.fit.landmark_io import read_landmarks
    from sdvae_addon.fit.scan import fit_scan, load_scan

    scan = load_scan(LPS)
    with pytest.raises(UnitsError, match="cannot guess"):
        fit_scan(scan, landmarks=read_landmarks(LPS_LANDMARKS), face_model=ict_model, detail_model=detail_model,
                 config=quick_config())  # fmt: skip
    fit = fit_scan(scan, landmarks=read_landmarks(LPS_LANDMARKS), units="face", face_model=ict_model,
                   detail_model=detail_model, config=quick_config())  # fmt: skip
    r = fit.report
    assert r["landmarks_used"] >= 60 and r["coverage"] > 0.9
    assert 40 < fit.mm_per_unit < 65  # the README of the assets: 1 unit is about 4.7 cm
    d = r["scan_to_surface_mm"]
    assert d["points"] > 2000 and d["before_details"]["median"] < 1.0
    assert d["after_details"]["median"] < d["before_details"]["median"]
    for q in ("median", "p90"):  # the scan's own detail, extracted, brings the surface closer still
        assert d["with_extracted_map"][q] < 0.97 * d["before_details"][q]
    # a coarse, noisy real mesh: its detail is unlike the corpus' (measured: distance 6.6), so no age is read off it
    assert r["age_source"] == "fitted" and r["age_estimate"]["feature_distance"] > 5.0
    # the face model cannot reach this head: refined on the rays alone, the scan's own points moved farther from the
    # surface (measured: p90 1.52 → 2.29 mm), so the ICP fit was kept
    ref = r["refinement"]
    assert (
        not ref["accepted"]
        and ref["scan_to_surface_mm"]["after"]["p90"] > 1.02 * ref["scan_to_surface_mm"]["before"]["p90"]
    )
    assert any("give the age" in w for w in fit.warnings)
    # its detail (RMS 0.46 mm measured) is far deeper than the scan denoiser's training scans': kept as measured
    assert not r["denoised"] and fit.denoised_map_mm is None
    assert any("kept as measured, not denoised" in w for w in fit.warnings)


@pytest.mark.skipif(not LPS.exists(), reason="../shared/assets/scans/LeePerrySmith not available")
def test_lee_perry_smith_with_automatic_landmarks(ict_model, detail_model):
    """The real scan end to end with landmarks detected on it (MediaPipe on bpy renders), not the ICP fixture."""
    import time

    from conftest import need_mediapipe

    from sdvae_addon.fit.landmarks import detect_scan_landmarks
    from sdvae_addon.fit.scan import fit_scan, load_scan

    need_mediapipe()
    t0 = time.perf_counter()
    scan = load_scan(LPS)
    found = detect_scan_landmarks(scan)
    assert found.found.sum() >= 62  # 67 of 68 measured (the jaw line loses one)
    pts = np.where(found.found[:, None], found.points, np.nan)
    fit = fit_scan(scan, landmarks=pts, units="face", face_model=ict_model, detail_model=detail_model,
                   config=quick_config())  # fmt: skip
    seconds = time.perf_counter() - t0
    r, d = fit.report, fit.report["scan_to_surface_mm"]
    print(f"LeePerrySmith, automatic landmarks: {found.found.sum()} found, {r['landmarks_used']} used, "
          f"{fit.mm_per_unit:.1f} mm per unit, coverage {r['coverage']:.3f}, "
          f"before {d['before_details']}, after {d['after_details']}, extracted {d['with_extracted_map']}, "
          f"{seconds:.1f} s")  # fmt: skip
    assert r["landmarks_used"] >= 60 and r["coverage"] > 0.9
    assert 40 < fit.mm_per_unit < 65  # the same scale as from the ICP fixture (53 mm); 55 from the detection alone
    from sdvae_addon.fit.landmark_io import read_landmarks

    off_mm = np.linalg.norm(pts - read_landmarks(LPS_LANDMARKS), axis=1)[found.found] * fit.mm_per_unit
    assert np.median(off_mm) < 6.0  # from the ICP-derived fixture (itself a fit): 3.5 mm measured
    assert d["points"] > 2000 and d["before_details"]["median"] < 1.0  # 0.577 mm measured
    # The scan's own detail, extracted, brings the surface closer (median 0.577 -> 0.290 mm, p90 1.747 -> 1.443 mm
    # measured). The shipped checkpoint's fitted details do not (median 0.583, p90 1.745 mm): they stay within 2 %.
    for q in ("median", "p90"):
        assert d["with_extracted_map"][q] < 0.9 * d["before_details"][q]
        assert abs(d["after_details"][q] - d["before_details"][q]) < 0.02 * d["before_details"][q]


def test_eval_fit_scan_scores_the_products_maps_and_edits(tmp_path):
    """`eval-fit scan` on one small case: every method's region errors, the edit test's methods (the product's
    edit with the shipped edit head among them), targets that follow from the figures, and the report files."""
    from sdvae_addon.fit.evaluate import EvalConfig, evaluate_scan_fits, write_report

    r = evaluate_scan_fits(EvalConfig(cases=1, levels=1, pca_latent=16, pca_identities=2))
    case, s = r["cases"][0], r["summary"]
    assert set(case["rmse_mm"]) == {"zero", "extracted", "extracted_denoised", "pca128", "sdvae", "completed_denoised"}
    assert set(case["edit_rmse_mm"]) == {"unchanged", "unchanged_completed", "direct", "residual", "residual_head",
                                         "residual_head_denoised"}  # fmt: skip
    # the scan's own detail is real detail: extracted and denoised well below the zero map where it was measured
    zero = case["rmse_mm"]["zero"]["visible"]
    assert case["rmse_mm"]["extracted"]["visible"] < 0.85 * zero
    assert case["rmse_mm"]["completed_denoised"]["visible"] < 0.85 * zero
    # editing the completed map beats leaving the decoded map unchanged (the scan's detail is kept)
    assert case["edit_rmse_mm"]["residual_head"] < case["edit_rmse_mm"]["unchanged"]
    t = s["targets"]
    assert t["visible_extracted_le_half_zero"] == (s["extracted_visible_mm"] <= 0.5 * s["zero_visible_mm"])
    assert t["visible_extracted_denoised_le_half_zero"] == (
        s["extracted_denoised_visible_mm"] <= 0.5 * s["zero_visible_mm"]
    )
    assert t["visible_denoised_le_half_zero"] == (s["completed_denoised_visible_mm"] <= 0.5 * s["zero_visible_mm"])
    assert t["edit_head_below_unchanged_completed"] == (s["edit_residual_head_mm"] < s["edit_unchanged_completed_mm"])
    files = write_report(r, tmp_path / "scan.json")
    assert json.loads(files[0].read_text())["summary"] == s and files[1].stat().st_size > 10_000


def test_detail_fit_keeps_a_known_age(detail_model):
    """`fit-scan --age`: the detail fit holds the given age (and still fits the code); without it the age moves."""
    from sdvae_addon.fit.detail_fit import DetailConfig, fit_sdvae

    rng = np.random.default_rng(3)
    e = len(detail_model.expression_names)
    target = detail_model.decode(rng.normal(0, 1, detail_model.latent).astype(np.float32), np.zeros(e), 62.0)
    mask = np.ones(target.shape, bool)
    cfg = DetailConfig(iterations=2)
    held = fit_sdvae(detail_model, target, mask, np.zeros(e), dataclasses.replace(cfg, age_years=57.0))
    free = fit_sdvae(detail_model, target, mask, np.zeros(e), cfg)
    assert held.age_years == 57.0 and free.age_years != 57.0
    assert held.stats["rmse_valid_mm"] < np.sqrt(np.mean(target**2))  # the code was fitted all the same
    with pytest.raises(ShapeError, match="age"):
        fit_sdvae(detail_model, target, mask, np.zeros(e), dataclasses.replace(cfg, age_years=500.0))


def test_eval_fit_pca_baselines_from_the_training_corpus(tmp_path, ict_model, generator):
    """eval-fit scan --pca-corpus and eval-fit image: the PCA baseline is fitted on the corpus' training maps (the
    data the checkpoint saw), never its test identities."""
    from sdvae_addon.corpus.store import Corpus, CorpusWriter
    from sdvae_addon.fit.evaluate import EvalConfig, train_pca

    rng = np.random.default_rng(0)
    names = ("neutral", "smile", "anger")
    w = CorpusWriter(tmp_path / "c", size=256, expression_names=names, code_names=ict_model.expression_names,
                     meta={"seed": 0}, test_fraction=0.3, split_seed=1)  # fmt: skip
    for i in range(6):  # each identity its own offset: the mean tells which maps went in
        maps = (rng.normal(0, 0.02, (3, 256, 256)) + 0.01 * i).astype(np.float32)
        codes = np.zeros((3, len(ict_model.expression_names)), np.float32)
        w.write_identity(i, maps, np.full(3, 30.0, np.float32), np.arange(3), codes, np.arange(3) + 10 * i)
    w.close()
    corpus = Corpus(tmp_path / "c")
    train = corpus.indices("train")
    assert 0 < len(train) < len(corpus)
    pca, n, source = train_pca(ict_model, generator, EvalConfig(pca_latent=4, pca_corpus=str(tmp_path / "c")))
    assert n == len(train) and str(tmp_path / "c") in source
    face = generator.anatomy.face_mask > 0
    want = corpus.maps(train).mean(0)[face]
    assert np.abs(pca.mean_mm - want).max() < 1e-5
    assert np.abs(pca.mean_mm - corpus.maps(np.arange(len(corpus))).mean(0)[face]).max() > 1e-3
    # eval-fit image's baseline: by default every training identity, never a test one
    from sdvae_addon.fit import evaluate_image

    pca_i, n_i = evaluate_image.train_pca(
        corpus, evaluate_image.ImageEvalConfig(pca_latent=4), generator.anatomy.face_mask
    )
    assert n_i == len(train) and np.abs(pca_i.mean_mm - want).max() < 1e-5
    few = evaluate_image.ImageEvalConfig(pca_latent=4, pca_identities=2)
    assert evaluate_image.train_pca(corpus, few, generator.anatomy.face_mask)[1] == 6  # 2 identities x 3 maps
