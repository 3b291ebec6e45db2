"""Video tracking (issue 19 §7): the per-frame fit recovers known pose and expression, its Jacobian matches finite
differences, the joint identity fit, the One-Euro filter's jitter reduction, gap bridging, the frame-rate and
unreadable-file errors, cut record lines, and the real clip end to end with an interruption and a resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED
from scipy.spatial.transform import Rotation

from sdvae_addon.errors import InputFileError
from sdvae_addon.fit.image_fit import Camera, project
from sdvae_addon.fit.video import append_record, check_constant_rate, probe_video, read_records
from sdvae_addon.fit.video_fit import (
    POSE_DIMS,
    FrameFitter,
    bridge,
    fit_identity,
    one_euro,
    one_euro_zero_phase,
    posed_landmarks_px,
)

CLIP = SHARED / "assets" / "video" / "tears_of_steel_clip01_10s.mp4"
CAMERA = Camera.for_picture(640, 480)


def _params(model, yaw_deg, pitch_deg, depth_cm, expression: dict) -> np.ndarray:
    e = np.zeros(model.num_expressions)
    for name, v in expression.items():
        e[model.expression_names.index(name)] = v
    rv = Rotation.from_euler("yx", [yaw_deg, pitch_deg], degrees=True).as_rotvec()
    return np.concatenate([rv, [1.0, -0.5, -depth_cm], e])


def _angle_deg(a, b) -> float:
    return float(np.degrees((Rotation.from_rotvec(a[:3]).inv() * Rotation.from_rotvec(b[:3])).magnitude()))


def test_frame_fitter_tracks_known_pose_and_expression(ict_model):
    """A synthetic 8-frame clip (turning head, opening jaw) projected with the project's camera, 0.3 px noise:
    each frame started from the last recovers rotation within 1.5°, translation within 1 cm, jawOpen within 0.12,
    landmarks within 0.6 px RMSE."""
    m = ict_model
    rng = np.random.default_rng(3)
    identity = rng.normal(0, 0.7, m.num_identities)
    fitter = FrameFitter(m, identity, CAMERA)
    init = _params(m, 0, 0, 60, {})
    for k in range(8):
        truth = _params(m, -20 + 5 * k, 5 - k, 60 + k, {"jawOpen": 0.08 * k, "mouthSmile_L": 0.5, "mouthSmile_R": 0.5})
        lm = posed_landmarks_px(m, identity, truth, CAMERA) + rng.normal(0, 0.3, (68, 2))
        fit = fitter(lm, np.zeros(m.num_expressions), init)
        assert _angle_deg(fit.params, truth) < 1.5
        assert np.abs(fit.params[3:6] - truth[3:6]).max() < 1.0
        j = POSE_DIMS + m.expression_names.index("jawOpen")
        assert abs(fit.params[j] - truth[j]) < 0.12, (k, fit.params[j], truth[j])
        assert fit.rmse_px < 0.6
        assert ((fit.params[POSE_DIMS:] >= 0) & (fit.params[POSE_DIMS:] <= 1)).all()
        init = fit.params


def test_frame_fitter_jacobian_matches_finite_differences(ict_model):
    m = ict_model
    rng = np.random.default_rng(0)
    fitter = FrameFitter(m, rng.normal(0, 0.5, m.num_identities), CAMERA)
    p = _params(m, 15, -5, 55, {"jawOpen": 0.4})
    r, t, e = Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6], np.clip(rng.uniform(0, 1, m.num_expressions), 0.1, 0.9)
    args = (rng.normal(320, 50, (68, 2)), np.full(68, 0.1), np.zeros(m.num_expressions), e * 0.5)
    res, jac = fitter._residuals(r, t, e, *args, jacobian=True)
    h = 1e-6
    for i in range(jac.shape[1]):
        d = np.zeros(jac.shape[1])
        d[i] = h
        res1, _ = fitter._residuals(Rotation.from_rotvec(d[:3]).as_matrix() @ r, t + d[3:6], e + d[POSE_DIMS:], *args,
                                    jacobian=False)  # fmt: skip
        np.testing.assert_allclose(jac[:, i], (res1 - res) / h, atol=2e-4 * np.abs(jac).max())


def test_joint_identity_fits_every_keyframe(ict_model):
    """Two keyframes of one identity at different poses: the joint fit shares one identity and both keyframes'
    landmarks come within 1.3 px (the priors' pull: 0.2 px noise) and no worse than 5 % over each keyframe's own
    photo fit with its own identity; the fitted 3D landmark layout is within 0.7x the mean face's distance to the
    truth."""
    m = ict_model
    rng = np.random.default_rng(5)
    identity = rng.normal(0, 1.0, m.num_identities)
    truths = [_params(m, -15, 0, 60, {"jawOpen": 0.2}), _params(m, 20, 5, 62, {"mouthSmile_L": 0.4})]
    lms = [posed_landmarks_px(m, identity, p, CAMERA) + rng.normal(0, 0.2, (68, 2)) for p in truths]
    fit = fit_identity(m, lms, [np.zeros(m.num_expressions)] * 2, CAMERA, [0, 10], iterations=30)
    assert fit.keyframes == (0, 10) and fit.identity.shape == (m.num_identities,)
    assert max(fit.rmse_px) < 1.3
    assert all(j <= 1.05 * one for j, one in zip(fit.rmse_px, fit.rmse_px_single, strict=True))
    lv = m.landmark_vertices

    def layout(ident):
        x = m.neutral_cm[lv] + np.einsum("i,ikd->kd", ident, m.identity_basis_cm[:, lv])
        return x - x.mean(0)

    err_fit = np.linalg.norm(layout(fit.identity) - layout(identity), axis=1).mean()
    err_mean = np.linalg.norm(layout(np.zeros(m.num_identities)) - layout(identity), axis=1).mean()
    assert err_fit < 0.7 * err_mean, (err_fit, err_mean)  # measured 0.62: 68 points pin an identity only partly


def test_one_euro_reduces_jitter():
    """0.05 noise at 24 fps: on a still signal the filter cuts the frame-to-frame jitter by 4x (causal; measured
    4.4x) and 10x (forwards and backwards; measured 14.5x); on a 0.5 Hz sine the zero-phase filter's RMS error
    against the clean signal is below 0.75x the noise's (measured 0.66x; the causal one lags, so no such claim),
    and a unit step is followed within 4 frames."""
    rng = np.random.default_rng(1)
    t = np.arange(240) / 24.0
    still = rng.normal(0, 0.05, (240, 2))
    jitter = lambda y: np.sqrt((np.diff(y[24:-24], axis=0) ** 2).mean())  # noqa: E731 - ends excluded (start-up)
    assert jitter(one_euro(t, still, 1.5, 0.5)) < jitter(still) / 4
    assert jitter(one_euro_zero_phase(t, still, 1.5, 0.5)) < jitter(still) / 10
    clean = np.sin(2 * np.pi * 0.5 * t)
    noisy = clean + rng.normal(0, 0.05, t.shape)
    err = lambda y: np.sqrt(((y - clean)[24:-24] ** 2).mean())  # noqa: E731
    assert err(one_euro_zero_phase(t, noisy, 1.5, 0.5)) < 0.75 * err(noisy)
    step = np.where(t < 5, 0.0, 1.0)
    out = one_euro(t, step, 1.5, 0.5)
    assert out[119] == 0.0 and out[120 + 4] > 0.9


def test_bridge_interpolates_frames_without_a_face():
    frames = np.arange(10)
    found = np.ones(10, bool)
    found[[0, 4, 5, 6, 9]] = False
    p = np.zeros((10, POSE_DIMS + 2))
    p[:, 3] = frames * 2.0  # translation: linear
    p[:, POSE_DIMS] = frames / 10.0
    p[:, 1] = np.radians(frames * 3.0)  # yaw: 3° a frame
    q = p.copy()
    q[~found] = 99.0  # what a missing frame holds must not matter
    out = bridge(frames, found, q)
    np.testing.assert_allclose(out[1:9, 3], frames[1:9] * 2.0)
    np.testing.assert_allclose(out[1:9, POSE_DIMS], frames[1:9] / 10.0)
    np.testing.assert_allclose(out[1:9, 1], np.radians(frames[1:9] * 3.0), atol=1e-9)
    np.testing.assert_allclose(out[0], q[1])  # held before the first face
    np.testing.assert_allclose(out[9], q[8])  # and after the last
    with pytest.raises(Exception, match="no frame has a face"):
        bridge(frames, np.zeros(10, bool), q)


def test_variable_frame_rate_and_unreadable_video(tmp_path):
    check_constant_rate(np.arange(50) / 24.0, 24.0)
    t = np.arange(50) / 24.0
    t[20:] += 0.5 / 24  # one interval of 1.5 frames
    with pytest.raises(InputFileError, match="variable frame rate: frames 19 and 20 are 62.5 ms apart"):
        check_constant_rate(t, 24.0)
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(200))
    with pytest.raises(InputFileError, match="not a readable video"):
        probe_video(bad)
    with pytest.raises(InputFileError, match="video not found"):
        probe_video(tmp_path / "none.mp4")


def test_records_survive_a_line_cut_by_a_kill(tmp_path):
    path = tmp_path / "fits.jsonl"
    for i in range(3):
        append_record(path, {"frame": i, "x": [0.1 * i, 1 / 3]})
    with open(path, "ab") as f:
        f.write(b'{"frame": 3, "x": [0.')  # a kill mid-write
    got = read_records(path)
    assert [r["frame"] for r in got] == [0, 1, 2] and got[1]["x"] == [0.1, 1 / 3]
    append_record(path, {"frame": 3})
    assert [r["frame"] for r in read_records(path)] == [0, 1, 2, 3]


@pytest.fixture(scope="module")
def clip():
    pytest.importorskip("mediapipe")
    pytest.importorskip("cv2")
    if not CLIP.is_file():
        pytest.skip(f"{CLIP} not available")
    return CLIP


class _Stop(Exception):
    pass


def test_real_clip_resumes_to_identical_outputs(clip, ict_model, tmp_path):
    """Frames 150-157 of the real clip (a face throughout): interrupted once in the landmark stage and once in the
    frame fits, then resumed, the outputs equal an uninterrupted run's; landmarks agree within 4 px median RMSE
    (faces ~120 px wide); a folder holding another track is refused."""
    from sdvae_addon.fit.video import TrackConfig, track_video

    cfg = TrackConfig(frames=(150, 157), keyframes=2, video_mode=False, overlay=False)
    ref = track_video(clip, tmp_path / "ref", cfg, model=ict_model)
    assert ref["frames_tracked"] == 8 and ref["frames_with_face"] == 8
    assert ref["landmark_rmse_px"]["median"] < 4.0
    assert len(ref["keyframes"]) == 2

    def stop_at(stage, n):
        def progress(s, done, total):
            if s == stage and done == n:
                raise _Stop

        return progress

    out = tmp_path / "resumed"
    with pytest.raises(_Stop):
        track_video(clip, out, cfg, model=ict_model, progress=stop_at("landmarks", 3))
    assert len(read_records(out / "landmarks.jsonl")) == 3
    with pytest.raises(_Stop):
        track_video(clip, out, cfg, model=ict_model, progress=stop_at("frames", 5))
    assert len(read_records(out / "fits.jsonl")) == 5
    got = track_video(clip, out, cfg, model=ict_model)
    assert got["resumed"]["fits_resumed_at"] == 155 and got["resumed"]["fits_reused"] == 5
    assert got["resumed"]["landmarks_reused"] == 8
    a, b = json.loads((tmp_path / "ref" / "params.json").read_text()), json.loads((out / "params.json").read_text())
    assert a == b
    assert all(np.shape(f["sh"]) == (9, 3) for f in a["frames"])  # each frame's SH light
    with pytest.raises(InputFileError, match="other inputs or options"):
        track_video(clip, out, TrackConfig(frames=(150, 158), keyframes=2, video_mode=False), model=ict_model)


def test_track_detail_step_writes_z_id_reused_by_a_rerun(clip, ict_model, tmp_path, monkeypatch):
    """Frames 150-152, one keyframe, 2 LBFGS iterations: the detail step writes one z_id (128 values) and the
    fitted age into identity.json and params.json (every frame's age), the eq. 15 energy lowered, the zero map's
    and the fitted map's pair residuals in report.json; a rerun reads it back without fitting again;
    `--no-detail` in the same folder leaves z_id null and the age at its default."""
    from sdvae_addon.api import DetailModel
    from sdvae_addon.cli import main
    from sdvae_addon.fit import shading
    from sdvae_addon.fit.photo import DEFAULT_AGE
    from sdvae_addon.fit.video import TrackConfig, track_video

    detail_model = DetailModel.load("default")
    cfg = TrackConfig(frames=(150, 152), keyframes=1, video_mode=False, overlay=False, light=False,
                      detail_keyframes=1, shading=shading.ShadingConfig(iterations=2))  # fmt: skip
    out = tmp_path / "t"
    r = track_video(clip, out, cfg, model=ict_model, detail_model=detail_model)
    d = r["detail"]
    assert d["z_id_fitted"] and len(d["keyframes"]) == 1 and r["time_s"]["detail_fit"] > 0
    assert d["energy"][1] <= d["energy"][0] and d["pair_mse_zero"][0] > 0 and d["pair_mse_fit"][0] > 0
    ident = json.loads((out / "identity.json").read_text())
    params = json.loads((out / "params.json").read_text())
    assert len(params["z_id"]) == detail_model.latent and params["z_id"] == ident["z_id"]
    assert all(f["age_years"] == d["age_years"] == ident["detail"]["age_years"] for f in params["frames"])

    def refit(*a, **k):
        raise AssertionError("the detail step ran again")

    monkeypatch.setattr(shading, "fit_shading_sdvae_frames", refit)
    again = track_video(clip, out, cfg, model=ict_model, detail_model=detail_model)
    assert json.loads((out / "params.json").read_text()) == params and again["resumed"]["detail_reused"]
    assert main(["track", str(clip), "--out", str(out), "--frames", "150-152", "--keyframes", "1",
                 "--no-video-mode", "--no-overlay", "--no-light", "--no-detail"]) == 0  # fmt: skip
    off = json.loads((out / "params.json").read_text())
    assert off["z_id"] is None and all(f["age_years"] == DEFAULT_AGE for f in off["frames"])
    assert off["frames"] == [dict(f, age_years=DEFAULT_AGE) for f in params["frames"]]
    # another checkpoint (its file's digest) fits the detail again rather than reusing the other model's code
    from sdvae_addon.fit import video

    monkeypatch.setattr(video, "_checkpoint_digest", lambda dm: "0" * 64)
    with pytest.raises(AssertionError, match="ran again"):
        track_video(clip, out, cfg, model=ict_model, detail_model=detail_model)


def test_track_command_reports_bad_input(tmp_path, capsys):
    from sdvae_addon.cli import main
    from sdvae_addon.fit.image_commands import _ranges

    assert main(["track", str(tmp_path / "none.mp4"), "--out", str(tmp_path / "o")]) == 2
    assert "video not found" in capsys.readouterr().err
    assert main(["track", str(tmp_path / "none.mp4"), "--out", str(tmp_path / "o"), "--frames", "9-3"]) == 2
    assert "FIRST <= LAST" in capsys.readouterr().err
    assert _ranges([115, 164, 165, 166, 200]) == "115, 164-166, 200"


def test_frame_light_recovers_a_known_sh_light(ict_model):
    """The posed face painted (far to near, per triangle) with the shading of a known SH light: the per-frame SH
    estimate reproduces that shading on the visible skin within 8 % RMS (flat triangles, 8 bits, silhouettes);
    frames without light are bridged."""
    import cv2

    from sdvae_addon.fit.image_light import shade, vertex_normals
    from sdvae_addon.fit.photo import face_vertices
    from sdvae_addon.fit.video_overlay import bridge_light, frame_light

    m = ict_model
    camera = Camera.for_picture(640, 480)
    p = _params(m, 20, 5, 55, {"jawOpen": 0.2})
    v = np.asarray(m.vertices(None, p[POSE_DIMS:].astype(np.float32)), np.float64)
    cam = v @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:6]
    a, b = m.parts["face"]
    tri = m.topology.triangles()
    tri = tri[(tri >= a).all(1) & (tri <= b).all(1)]
    sh_true = np.zeros((9, 3))
    sh_true[0] = [1.2, 1.0, 0.9]
    sh_true[1:4] = [[0.2, 0.2, 0.2], [0.3, 0.25, 0.2], [0.4, 0.4, 0.35]]
    n = vertex_normals(cam, tri)
    t = cam[tri]
    fn = n[tri].mean(1)
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    lin = np.clip(shade(fn, sh_true) * 0.35, 0, 1)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    img = np.zeros((480, 640, 3), np.uint8)
    px = np.round(project(cam, camera) * 4).astype(np.int32)
    for j in np.argsort(t.mean(1)[:, 2]):
        cv2.fillConvexPoly(img, px[tri[j]], tuple(int(c) for c in np.round(srgb[j] * 255)), shift=2)
    sh = frame_light(cam, n, img, camera, face_vertices(m))
    vis = face_vertices(m)
    vis = vis[(n[vis] * -cam[vis]).sum(1) > 0.3 * np.linalg.norm(cam[vis], axis=1)]
    want, got = shade(n[vis], sh_true) * 0.35, shade(n[vis], sh)
    assert np.sqrt(((got - want) ** 2).mean()) < 0.08 * np.sqrt((want**2).mean())  # measured 6.1 %
    bridged = bridge_light(np.array([True, False, True]), [np.zeros((9, 3)), None, np.ones((9, 3))])
    np.testing.assert_allclose(bridged[1], 0.5)


def test_progress_prints_rate_and_eta():
    """Into a log (not a terminal): a line at the first frame, then every 5 s, and at the end; the rate is measured
    over the frames after the first report (here 1 s a frame, so 6 of 20 frames done leaves an ETA of 14 s)."""
    import io

    from sdvae_addon.fit.image_commands import EtaPrinter

    out = io.StringIO()
    p = EtaPrinter(out)
    clock = iter(range(100))
    p._time = lambda: float(next(clock))
    for done in range(1, 21):
        p("frames", done, 20)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("frames 1/20 (5 %)")
    assert "frames 6/20 (30 %) 1.00 s/frame, ETA 14 s" in lines[1]
    assert lines[-1].startswith("frames 20/20 (100 %) 1.00 s/frame, ETA 0 s") and len(lines) == 5
