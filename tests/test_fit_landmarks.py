"""Automatic scan landmarks: renders, MediaPipe, the ICT-derived table, ray-cast lift, any pose, typed failures."""

from __future__ import annotations

import types

import numpy as np
import pytest
from conftest import LEE_PERRY_SMITH, MEDIAPIPE_MODEL, ROOT, need_mediapipe

from sdvae_addon.errors import AssetError, LandmarkError
from sdvae_addon.fit import landmarks as lm
from sdvae_addon.fit import mediapipe_model as mpm
from sdvae_addon.fit.raycast import first_hits_along_minus_z


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _scan(vertices, faces):
    return types.SimpleNamespace(vertices=vertices, faces=faces)


def test_raycast_matches_a_naive_loop():
    rng = np.random.default_rng(3)
    v = rng.uniform(-1, 1, (60, 3))
    f = rng.integers(0, 60, (80, 3))
    xy = rng.uniform(-1, 1, (40, 2))
    got = first_hits_along_minus_z(v, f, xy)

    want = np.full(len(xy), np.nan)
    for k, (x, y) in enumerate(xy):
        for a, b, c in v[f]:
            m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            w1, w2 = np.linalg.solve(m, [x - a[0], y - a[1]])
            if min(w1, w2, 1 - w1 - w2) >= 0:
                z = a[2] + w1 * (b[2] - a[2]) + w2 * (c[2] - a[2])
                want[k] = z if np.isnan(want[k]) else max(want[k], z)
    assert np.isnan(want).sum() not in (0, len(xy))  # both hits and misses are exercised
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], atol=1e-9)


def test_rolled_view_is_the_turned_picture():
    view = lm.OrthoView(np.eye(4), 2.0, 8, "v")
    px = np.array([[0.5, 0.5], [7.0, 2.25], [3.0, 6.0]])
    xy = view.pixels_to_view_xy(px)
    turned = np.stack([px[:, 1], 8 - px[:, 0]], axis=1)  # np.rot90(picture)[i, j] = picture[j, W - 1 - i]
    got = view.rolled(1).pixels_to_view_xy(turned)
    np.testing.assert_allclose(got, xy @ np.array([[0.0, -1.0], [1.0, 0.0]]).T)  # +90° about the view axis
    np.testing.assert_allclose(view.rolled(4).view_from_scan, view.view_from_scan)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(68, 3))
    r = _rotation(rng)
    dst = 2.5 * src @ r.T + [1.0, -2.0, 3.0]
    s, r2, t = lm.umeyama(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r2, r, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-9)


def test_table_is_the_face_models(ict_model):
    t = lm.load_landmark_table()
    np.testing.assert_array_equal(t.landmark_vertices, ict_model.landmark_vertices)
    np.testing.assert_allclose(t.model_landmarks_cm, ict_model.neutral_cm[ict_model.landmark_vertices], atol=1e-4)
    np.testing.assert_allclose(t.weights.sum(1), 1.0, atol=1e-5)
    assert t.meta["mediapipe_model_sha256"] == mpm.MODEL_SHA256 and t.meta["renders"] >= 30
    # Least squares over 32 renders: in those pictures the table lands within a few mm of the true vertices.
    assert t.meta["fit_residual_mm_median"] < 2.0 and t.meta["fit_residual_mm_p90"] < 5.0
    # Each landmark leans on MediaPipe points near it, without wild extrapolation.
    assert np.abs(t.weights).sum(1).max() < 6.0  # measured 4.2


def test_model_bundle_missing_says_how_to_fetch(tmp_path, monkeypatch):
    monkeypatch.delenv(mpm.ENV_VAR, raising=False)
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path))
    with pytest.raises(AssetError, match="fetch mediapipe"):
        mpm.locate_face_landmarker()


def test_fetch_from_file_verifies_the_checksum(tmp_path, monkeypatch):
    if not MEDIAPIPE_MODEL.exists():
        pytest.skip("no MediaPipe bundle in ../shared")
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv(mpm.ENV_VAR, raising=False)
    bad = tmp_path / "face_landmarker.task"
    bad.write_bytes(MEDIAPIPE_MODEL.read_bytes()[:-10])
    with pytest.raises(AssetError, match="SHA-256"):
        mpm.fetch_face_landmarker(from_file=bad)
    assert not mpm.installed_model().exists()
    path = mpm.fetch_face_landmarker(from_file=MEDIAPIPE_MODEL)
    assert path == mpm.installed_model() and mpm.sha256_of(path) == mpm.MODEL_SHA256
    assert mpm.locate_face_landmarker() == path


def test_cli_fetch_mediapipe(tmp_path):
    import os
    import subprocess
    import sys

    if not MEDIAPIPE_MODEL.exists():
        pytest.skip("no MediaPipe bundle in ../shared")
    env = {**os.environ, "SDVAE_CACHE_DIR": str(tmp_path)}
    env.pop(mpm.ENV_VAR, None)
    run = [sys.executable, "-m", "sdvae_addon", "fetch", "mediapipe", "--from-file"]
    out = subprocess.run([*run, str(MEDIAPIPE_MODEL)], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(tmp_path / "mediapipe" / "face_landmarker.task")
    out = subprocess.run([*run, str(tmp_path / "none.task")], capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 2 and "error:" in out.stderr and "file not found" in out.stderr


def test_point_cloud_asks_for_a_landmarks_file():
    with pytest.raises(LandmarkError, match="--landmarks FILE"):
        lm.detect_scan_landmarks(_scan(np.random.default_rng(0).normal(size=(100, 3)), None))


# Measured with these seeds (README has more cases): neutral median 0.95 mm, p90 2.4 mm, 61 found; the random
# identity + expression median 2.1 mm, p90 6.8 mm, 62 found (MediaPipe's own error on untextured renders: the chin
# and jaw line are the worst; grazing jaw-line hits are dropped).
@pytest.mark.parametrize(
    "case, units_per_cm, median_mm, p90_mm, min_found",
    [("neutral", 10.0, 1.5, 6.5, 58), ("random", 0.01, 4.0, 9.0, 56)],
)
def test_ict_faces_in_any_pose_and_units(ict_model, case, units_per_cm, median_mm, p90_mm, min_found):
    need_mediapipe()
    rng = np.random.default_rng(5 if case == "neutral" else 0)
    if case == "neutral":
        v_cm = ict_model.neutral_cm.astype(np.float64)
    else:
        ident = rng.normal(0, 1, 100).astype(np.float32)
        expr = np.clip(rng.normal(0, 0.3, 53), 0, 1).astype(np.float32)
        v_cm = ict_model.vertices(ident, expr).astype(np.float64)
    r = _rotation(rng)
    v = (v_cm @ r.T) * units_per_cm + rng.normal(0, 30, 3) * units_per_cm
    got = lm.detect_scan_landmarks(_scan(v, lm.model_render_triangles(ict_model)))
    truth = v[ict_model.landmark_vertices]
    err_mm = np.linalg.norm(got.points - truth, axis=1)[got.found] / units_per_cm * 10.0
    print(f"{case}: median {np.median(err_mm):.2f} mm, p90 {np.percentile(err_mm, 90):.2f} mm, "
          f"found {got.found.sum()}, {got.seconds:.1f} s, view {got.view.name}")  # fmt: skip
    assert got.found.sum() >= min_found and np.isnan(got.points[~got.found]).all()
    assert np.median(err_mm) <= median_mm and np.percentile(err_mm, 90) <= p90_mm
    assert got.view.name == "frontal" and got.score > 0.8
    # The view looks at the face: its direction is the scan's face-forward axis (ICT +z, rotated).
    assert got.view.direction @ r[:, 2] > 0.95
    assert got.model_to_scan[0] == pytest.approx(units_per_cm, rel=0.1)


def test_a_pose_where_an_upside_down_face_passed_for_upright(ict_model):
    """Regression: of 20 random poses (seed 123), the 11th was found upside down (eyes where the mouth is, 10 cm
    off); the frontal re-render now also tries the picture turned over and keeps the better fit."""
    need_mediapipe()
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(123)
    for _ in range(11):  # the sweep's draws per case: identity, expression, rotation
        ident = rng.normal(0, 1, 100).astype(np.float32)
        expr = np.clip(rng.normal(0, 0.2, 53), 0, 1).astype(np.float32)
        r = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    v = np.asarray(ict_model.vertices(ident, expr), np.float64) @ r.T
    got = lm.detect_scan_landmarks(_scan(v, lm.model_render_triangles(ict_model)))
    err_mm = np.linalg.norm(got.points - v[ict_model.landmark_vertices], axis=1)[got.found] * 10.0
    assert np.median(err_mm) < 4.0  # 2.0 mm measured; 103 mm before
    assert got.model_to_scan[1][:, 1] @ r[:, 1] > 0.95  # the face's up is the scan's


def test_lee_perry_smith_scan():
    need_mediapipe()
    trimesh = pytest.importorskip("trimesh")
    if not LEE_PERRY_SMITH.exists():
        pytest.skip("no LeePerrySmith scan in ../shared")
    mesh = trimesh.load(LEE_PERRY_SMITH, force="mesh")
    got = lm.detect_scan_landmarks(_scan(np.asarray(mesh.vertices), np.asarray(mesh.faces)))
    s, r, _ = got.model_to_scan
    p = got.points
    print(f"LeePerrySmith: found {got.found.sum()}, score {got.score:.2f}, residual {got.residual_cm:.2f} cm, "
          f"{got.seconds:.1f} s, {1 / s:.2f} cm per unit")  # fmt: skip
    assert got.found.sum() >= 62 and got.residual_cm < 0.6  # 67 found, 0.29 cm measured
    up, fwd = r @ [0.0, 1.0, 0.0], r @ [0.0, 0.0, 1.0]
    # The scan is Y up, +Z forward: the face's axes agree with it.
    assert up[1] > 0.95 and fwd[2] > 0.9
    cm = lambda d: d / s  # noqa: E731 - scan units to cm
    eyes, mouth, brows = np.nanmean(p[36:48], 0), np.nanmean(p[48:68], 0), np.nanmean(p[17:27], 0)
    assert 5.0 < cm((eyes - mouth) @ up) < 8.5 and cm((brows - eyes) @ up) > 1.0
    iod = cm(np.linalg.norm(np.nanmean(p[36:42], 0) - np.nanmean(p[42:48], 0)))
    assert 5.5 < iod < 7.5  # adult inter-pupillary distances
    assert cm((p[30] - eyes) @ fwd) > 1.0  # the nose tip stands in front of the eyes
    jaw = p[:17][got.found[:17]] @ np.cross(up, fwd)
    assert got.found[:17].sum() >= 11 and cm(jaw.max() - jaw.min()) > 8.0  # the jaw line spans the face
    assert got.found[17:].all()  # brows, eyes, nose and mouth: every one


def test_no_face_on_a_cube_is_a_typed_error():
    need_mediapipe()
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=(20.0, 25.0, 22.0))
    with pytest.raises(LandmarkError, match=r"no face found.*--landmarks FILE"):
        lm.detect_scan_landmarks(_scan(np.asarray(box.vertices), np.asarray(box.faces)))


def test_renders_leave_blender_data_as_it_was(ict_model):
    need_mediapipe()
    import bpy

    before = {k: len(getattr(bpy.data, k)) for k in ("scenes", "objects", "meshes", "cameras", "worlds", "images")}
    view = lm.frontal_view((1.0, np.eye(3), np.zeros(3)), lm.load_landmark_table(), 64)
    pictures = lm.blender_renderer()(ict_model.neutral_cm, lm.model_render_triangles(ict_model), [view], 64)
    assert pictures[0].shape == (64, 64, 3) and pictures[0].dtype == np.uint8
    pic = pictures[0].astype(int)
    background = pic[0, 0]  # a corner: the world colour, the same in every channel (grey)
    assert (background == background[0]).all() and (pic[0, -1] == background).all()
    assert 0.4 < (np.abs(pic - background).max(2) > 10).mean() < 0.95  # the face fills most of the frame
    after = {k: len(getattr(bpy.data, k)) for k in before}
    assert after == before
