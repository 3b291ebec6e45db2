"""Photo fitting (issue 19, first part): loading, blendshape names, the perspective landmark fit on synthetic
landmarks with known truth, SH least squares, and real photos end to end."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from conftest import MEDIAPIPE_MODEL, SHARED
from scipy.spatial.transform import Rotation

from sdvae_addon.errors import InputFileError, LandmarkError, ShapeError
from sdvae_addon.fit.image import expression_from_blendshapes, ict_expression_names_for, load_rgb
from sdvae_addon.fit.image_fit import Camera, fit_landmarks_2d, project
from sdvae_addon.fit.image_light import SH_CONSTANTS, sh_basis, shade, solve_sh, vertex_normals, visible_vertices

PIL = pytest.importorskip("PIL")
from PIL import Image  # noqa: E402

PHOTOS = SHARED / "assets" / "photos"
# MediaPipe 1.2.3 face_blendshapes category names, in its order
MEDIAPIPE_BLENDSHAPES = (
    "_neutral browDownLeft browDownRight browInnerUp browOuterUpLeft browOuterUpRight cheekPuff cheekSquintLeft "
    "cheekSquintRight eyeBlinkLeft eyeBlinkRight eyeLookDownLeft eyeLookDownRight eyeLookInLeft eyeLookInRight "
    "eyeLookOutLeft eyeLookOutRight eyeLookUpLeft eyeLookUpRight eyeSquintLeft eyeSquintRight eyeWideLeft "
    "eyeWideRight jawForward jawLeft jawOpen jawRight mouthClose mouthDimpleLeft mouthDimpleRight mouthFrownLeft "
    "mouthFrownRight mouthFunnel mouthLeft mouthLowerDownLeft mouthLowerDownRight mouthPressLeft mouthPressRight "
    "mouthPucker mouthRight mouthRollLower mouthRollUpper mouthShrugLower mouthShrugUpper mouthSmileLeft "
    "mouthSmileRight mouthStretchLeft mouthStretchRight mouthUpperUpLeft mouthUpperUpRight noseSneerLeft "
    "noseSneerRight"
).split()


# ---------------------------------------------------------------- loading
def _save(im, path, **kw):
    im.save(path, **kw)
    return path


def test_load_modes(tmp_path):
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[:, :15] = (200, 40, 10)
    rgb[:, 15:] = (10, 40, 200)
    grey = load_rgb(_save(Image.fromarray(rgb).convert("L"), tmp_path / "g.png"))
    assert grey.shape == (20, 30, 3) and grey.dtype == np.uint8 and (grey[..., 0] == grey[..., 2]).all()
    rgba = np.dstack([rgb, np.where(np.arange(30) < 15, 255, 0)[None].repeat(20, 0).astype(np.uint8)])
    got = load_rgb(_save(Image.fromarray(rgba), tmp_path / "a.png"))
    assert (got[:, :15] == (200, 40, 10)).all() and (got[:, 15:] == 128).all()  # transparent: mid grey
    sixteen = (np.linspace(0, 65535, 30)[None].repeat(20, 0)).astype(np.uint16)
    got = load_rgb(_save(Image.fromarray(sixteen), tmp_path / "s.png"))
    assert got[0, 0, 0] == 0 and got[0, -1, 0] == 255 and abs(int(got[0, 15, 1]) - 132) <= 1
    cmyk = Image.fromarray(rgb).convert("CMYK")
    got = load_rgb(_save(cmyk, tmp_path / "c.jpg", quality=95))
    assert np.abs(got.astype(int) - rgb).max() < 30


def test_load_exif_rotation(tmp_path):
    rgb = np.zeros((20, 40, 3), np.uint8)
    rgb[:, :20] = (255, 0, 0)  # left half red
    rgb[:, 20:] = (0, 0, 255)
    im = Image.fromarray(rgb)
    exif = im.getexif()
    exif[0x0112] = 6  # orientation: rotate 90° clockwise to display
    got = load_rgb(_save(im, tmp_path / "r.jpg", exif=exif, quality=95))
    assert got.shape == (40, 20, 3)  # upright: portrait
    assert got[5, 10, 0] > 200 and got[5, 10, 2] < 50  # the left half is now on top
    assert got[35, 10, 2] > 200 and got[35, 10, 0] < 50


def test_load_bad_files(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        load_rgb(tmp_path / "missing.jpg")
    (tmp_path / "noise.jpg").write_bytes(b"not a picture at all" * 10)
    with pytest.raises(InputFileError, match="not a readable picture"):
        load_rgb(tmp_path / "noise.jpg")
    buf = io.BytesIO()
    Image.fromarray(np.full((64, 64, 3), 90, np.uint8)).save(buf, format="JPEG")
    (tmp_path / "cut.jpg").write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    with pytest.raises(InputFileError, match="save it again"):
        load_rgb(tmp_path / "cut.jpg")


# ---------------------------------------------------------------- blendshape names
def test_blendshape_names_reach_every_ict_expression(ict_model):
    names = ict_model.expression_names
    assert ict_expression_names_for("browDownLeft", names) == ["browDown_L"]
    assert ict_expression_names_for("eyeBlinkRight", names) == ["eyeBlink_R"]
    assert ict_expression_names_for("browInnerUp", names) == ["browInnerUp_L", "browInnerUp_R"]
    assert ict_expression_names_for("jawOpen", names) == ["jawOpen"]
    assert ict_expression_names_for("_neutral", names) == []
    scores = {n: (i % 10) / 10 for i, n in enumerate(MEDIAPIPE_BLENDSHAPES)}
    e, missing = expression_from_blendshapes(scores, names)
    assert missing == [] and len(MEDIAPIPE_BLENDSHAPES) == 52 and e.shape == (53,)
    assert e[names.index("mouthSmile_L")] == scores["mouthSmileLeft"]
    assert e[names.index("cheekPuff_R")] == scores["cheekPuff"]


# ---------------------------------------------------------------- landmark fit on synthetic truth
@pytest.mark.parametrize("seed", [0, 1])
def test_landmark_fit_recovers_pose(ict_model, seed):
    m = ict_model
    rng = np.random.default_rng(seed)
    identity = rng.normal(size=100) * 0.8
    expression = np.where(rng.random(53) < 0.2, rng.random(53) * 0.6, 0.0)
    euler = [rng.uniform(-30, 30), rng.uniform(-15, 15), rng.uniform(-8, 8)]
    r = Rotation.from_euler("yxz", euler, degrees=True).as_matrix()
    t = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), -rng.uniform(40, 90)])
    cam = Camera.for_picture(640, 480)
    v = m.vertices(identity.astype(np.float32), expression.astype(np.float32))[m.landmark_vertices]
    lm = project(v.astype(np.float64) @ r.T + t, cam)
    e0 = np.clip(expression + rng.normal(size=53) * 0.05, 0, 1)  # MediaPipe's scores are near, not exact
    fit = fit_landmarks_2d(m, lm, cam, expression0=e0)
    angle = np.degrees(Rotation.from_matrix(fit.rotation @ r.T).magnitude())
    depth_err = abs(fit.translation_cm[2] - t[2]) / -t[2]
    print(
        f"seed {seed}: RMSE {fit.rmse_px_before:.2f} -> {fit.rmse_px:.2f} px, rotation {angle:.2f}°, "
        f"depth {depth_err:.1%}, {fit.seconds}"
    )
    # measured: 0.26 / 0.30 px, 0.12° / 0.41°, depth 0.6 % / 0.1 % (identity trades face size against depth)
    assert fit.rmse_px < 0.8 and fit.rmse_px < 0.3 * fit.rmse_px_before
    assert angle < 1.5 and depth_err < 0.05
    assert (fit.expression >= 0).all() and (fit.expression <= 1).all()


def test_landmark_fit_bad_input(ict_model):
    cam = Camera.for_picture(100, 100)
    with pytest.raises(ShapeError, match=r"\(68, 2\)"):
        fit_landmarks_2d(ict_model, np.zeros((5, 2)), cam)
    with pytest.raises(ShapeError, match="focal"):
        Camera.for_picture(100, 100, focal_mm=-3)
    assert Camera.for_picture(1200, 800, 36.0).focal_px == 1200.0


# ---------------------------------------------------------------- SH lighting
def _sphere(n=2000):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    return np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], 1)


def test_sh_basis_is_decas():
    n = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    b = sh_basis(n)
    naive = [[1, 0, 0, 1, 0, 0, 0, 0, 2], [1, 0.6, 0, 0.8, 0, 0.48, 0, 0.36, 3 * 0.64 - 1]]
    np.testing.assert_allclose(b, np.array(naive) * SH_CONSTANTS, atol=1e-12)
    assert SH_CONSTANTS[0] == pytest.approx(0.2820948, abs=1e-6)


def test_sh_least_squares_recovers_coefficients():
    rng = np.random.default_rng(3)
    n = _sphere()
    sh = rng.normal(size=(9, 3)) * 0.3
    sh[0] += 2.0
    colours = shade(n, sh) + rng.normal(size=(len(n), 3)) * 1e-3
    np.testing.assert_allclose(solve_sh(n, colours), sh, atol=5e-3)
    albedo = 0.5 + 0.3 * rng.random((len(n), 3))  # known albedo
    np.testing.assert_allclose(solve_sh(n, albedo * shade(n, sh), albedo), sh, atol=1e-9)


def test_visibility_on_a_sphere():
    from scipy.spatial import ConvexHull

    n = _sphere(3000)
    tris = ConvexHull(n).simplices
    fix = np.einsum("fd,fd->f", np.cross(n[tris[:, 1]] - n[tris[:, 0]], n[tris[:, 2]] - n[tris[:, 0]]),
                    n[tris].mean(1)) < 0  # fmt: skip
    tris[fix] = tris[fix][:, ::-1]  # counter-clockwise seen from outside
    normals = vertex_normals(n, tris)
    assert np.einsum("vd,vd->v", normals, n).min() > 0.99
    verts = n * 10 + [0, 0, -100]  # a 10 cm ball 1 m in front of the camera
    cam = Camera.for_picture(400, 400)
    vis = visible_vertices(verts, normals, cam, np.arange(len(n)))
    # measured: all of the cap with n_z > 0.2 is kept, 51 % of 0.1-0.2 (grazing), nothing of the back
    assert vis[n[:, 2] > 0.2].all() and not vis[n[:, 2] < 0].any()
    # a 3 cm ball 20 cm nearer, on the axis, hides the first ball's centre from the camera
    both = np.concatenate([verts, n * 3 + [0, 0, -80]])
    vis = visible_vertices(both, np.concatenate([normals, normals]), cam, np.arange(2 * len(n)))
    px = project(both[: len(n)], cam) - 200
    hidden = (np.hypot(*px.T) < 0.8 * 3 / 80 * cam.focal_px) & (n[:, 2] > 0)
    assert hidden.sum() > 20 and not vis[: len(n)][hidden].any()
    assert vis[len(n) :][n[:, 2] > 0.2].all()


# ---------------------------------------------------------------- real photos (MediaPipe)
def _need_photos():
    pytest.importorskip("mediapipe")
    if not MEDIAPIPE_MODEL.is_file() or not (PHOTOS / "obama_official_portrait.jpg").is_file():
        pytest.skip("MediaPipe bundle or ../shared/assets/photos not available")


@pytest.fixture(scope="module")
def obama(ict_model, tmp_path_factory):
    _need_photos()
    from sdvae_addon.fit.photo import PhotoFitConfig, fit_photo, write_photo_fit

    fit = fit_photo(PHOTOS / "obama_official_portrait.jpg", PhotoFitConfig(mediapipe_model=str(MEDIAPIPE_MODEL)),
                    model=ict_model)  # fmt: skip
    out = tmp_path_factory.mktemp("obama")
    return fit, write_photo_fit(fit, out, model=ict_model)


def test_photo_end_to_end(obama, ict_model):
    fit, paths = obama
    r = json.loads(paths["report"].read_text())
    print(json.dumps(r["landmark_rmse_px"]), r["lighting"], r["time_s"], r["cpu_s"])
    # measured: 3.61 -> 1.42 px on a 234 px wide face; light RMSE 0.194 -> 0.101 with the smooth albedo
    assert r["faces_found"] == 1 and 200 < r["face_width_px"] < 270
    # its EXIF has FocalLength 85 mm (a full-frame body) but no 35 mm equivalent: the 50 mm default, said so
    assert r["focal_source"] == "default" and r["focal_mm"] == 50.0
    assert any("85 mm without its 35 mm equivalent" in w for w in r["warnings"])
    assert r["landmark_rmse_px"]["after"] < 2.0 < r["landmark_rmse_px"]["before"]
    assert r["lighting"]["rmse_linear"] < 0.7 * r["lighting"]["rmse_linear_constant_albedo"]
    assert r["lighting"]["used_vertices"] > 4000
    p = json.loads(paths["params"].read_text())
    assert len(p["identity"]) == 100 and set(p["expression"]) == set(ict_model.expression_names)
    assert p["expression"]["mouthSmile_L"] > 0.3 and p["expression"]["mouthSmile_R"] > 0.3  # he smiles
    assert np.array(p["sh"]["coefficients"]).shape == (9, 3) and len(p["z_id"]) == 128
    # the age is fitted with the details (no --age); measured 16.0, the trained range's young end: on this photo
    # the fit prefers the smoothest maps
    assert p["age_years"] == fit.detail.age_years and 16.0 <= p["age_years"] <= 68.0
    lit = shade(np.array([[0.0, 0.0, 1.0]]), np.array(p["sh"]["coefficients"]))
    assert (lit > 0.05).all() and lit[0, 0] > lit[0, 2]  # a frontal normal is lit, skin is redder than blue
    # the face looks at the camera: the model's forward axis (+z) turned by R points along +z within 20°
    assert np.array(p["pose"]["rotation"])[2, 2] > np.cos(np.radians(20))
    overlay = np.asarray(Image.open(paths["overlay"]))
    h, w = fit.rgb.shape[:2]
    assert overlay.shape == (h, 2 * w, 3) and (overlay[:, :w] != fit.rgb).any(axis=2).mean() > 0.03
    # the detail step ran: a map in mm, the subdivided displaced mesh, the residual panel painted on the face
    from sdvae_addon.detail.mapio import read_map

    m = read_map(paths["detail_map"])
    assert m.shape == (256, 256) and 0.001 < np.sqrt((m**2).mean()) < 0.5
    np.testing.assert_allclose(m, fit.detail.map_mm, atol=1e-6)
    from sdvae_addon.fit.scan import _subdivision

    assert paths["detailed_mesh"].read_text().count("\nv ") == _subdivision(ict_model, 1).num_vertices
    assert r["detail"]["pairs"] > 20000 and r["detail"]["evaluations"] >= 3
    assert (overlay[:, w:, 0] > overlay[:, w:, 2] + 60).mean() > 0.01
    text = paths["mesh"].read_text()
    assert text.count("\nv ") == ict_model.num_vertices


def test_group_photo_takes_the_largest_face(ict_model):
    _need_photos()
    from sdvae_addon.fit.image import PhotoLandmarker

    rgb = load_rgb(PHOTOS / "group_obama_biden.jpg")
    with PhotoLandmarker(MEDIAPIPE_MODEL) as finder:
        face = finder(rgb)
        # measured: Biden 154 px (right half), Obama 151 px
        assert face.faces_found == 2 and "fitted the largest (154 px" in face.warnings[0]
        assert face.landmarks_px[:, 0].min() > rgb.shape[1] / 2
        with pytest.raises(LandmarkError, match="89 px wide, below the 100 px"):
            finder(load_rgb(PHOTOS / "astronaut_eileen_collins.png"))
        with pytest.raises(LandmarkError, match="no face found"):
            finder(np.full((300, 300, 3), 128, np.uint8))


def test_cli_bad_photo_writes_nothing(tmp_path, capsys):
    from sdvae_addon.cli import main

    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    out = tmp_path / "out"
    assert main(["fit-image", str(tmp_path / "bad.jpg"), "--out", str(out), "--age", "30"]) == 2
    assert "not a readable picture" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit):
        main(["fit-image", str(tmp_path / "bad.jpg"), "--out", str(out), "--age", "300"])


def _jpeg_with_exif(path, size, tags):
    im = Image.new("RGB", size, (150, 110, 95))
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    for k, v in tags.items():
        ifd[k] = v
    im.save(path, exif=exif)
    return path


def test_exif_focal_length(tmp_path):
    from sdvae_addon.fit.image import exif_focal

    f = exif_focal(_jpeg_with_exif(tmp_path / "a.jpg", (300, 200), {0xA405: 85}))
    assert f.focal_mm == 85.0 and f.source == "FocalLengthIn35mmFilm"
    f = exif_focal(_jpeg_with_exif(tmp_path / "b.jpg", (300, 200), {0xA405: 28, 0x920A: 4.25}))  # a phone
    assert f.focal_mm == 28.0
    f = exif_focal(_jpeg_with_exif(tmp_path / "d.jpg", (300, 200), {0x920A: 50.0}))
    assert f.focal_mm is None and "without its 35 mm equivalent" in f.source
    f = exif_focal(_jpeg_with_exif(tmp_path / "e.jpg", (300, 200), {0xA405: 0}))  # a zero tag is no tag
    assert f.focal_mm is None and f.source == "no focal length in EXIF"
