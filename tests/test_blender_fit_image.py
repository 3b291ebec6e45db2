"""Fit to Photo and Track Video in Blender (the installed extension): the face and camera they create see the face
where the fit put it (landmarks projected through the Blender camera within 0.3 px of the fit's own projection),
tracks are keyframed on every frame, and bad input changes nothing in the scene."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED
from scipy.spatial.transform import Rotation

bpy = pytest.importorskip("bpy")

PHOTO = SHARED / "assets" / "photos" / "obama_official_portrait.jpg"
CLIP = SHARED / "assets" / "video" / "tears_of_steel_clip01_10s.mp4"
DATA = ("objects", "meshes", "images", "textures", "materials", "cameras", "actions", "movieclips")


def _state():
    scene = bpy.context.scene
    r = scene.render
    counts = {k: len(getattr(bpy.data, k)) for k in DATA}
    return counts, (r.resolution_x, r.resolution_y, scene.camera, scene.frame_start, scene.frame_end)


def _landmarks_through_camera(ob, cam, model) -> np.ndarray:
    """(68, 2) pixels: the face's landmark vertices (shape keys applied, modifiers not: Subsurf moves vertices)
    in world space, projected by Blender's own camera maths (world_to_camera_view)."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    lv = np.asarray(model.landmark_vertices)
    keys = ob.data.shape_keys.key_blocks
    basis = np.array([keys[0].data[i].co for i in lv])
    co = basis.copy()
    for kb in keys[1:]:
        if kb.value:
            co += kb.value * (np.array([kb.data[i].co for i in lv]) - basis)
    scene = bpy.context.scene
    w, h = scene.render.resolution_x, scene.render.resolution_y
    out = []
    for p in co:
        v = world_to_camera_view(scene, cam, ob.matrix_world @ Vector(p))
        out.append((v.x * w, (1.0 - v.y) * h))
    return np.array(out)


@pytest.fixture(scope="module")
def photo_fit(ict_model, tmp_path_factory):
    """The core's fit of the Obama portrait and its params.json (written by `fit-image`'s writer)."""
    pytest.importorskip("mediapipe")
    if not PHOTO.is_file():
        pytest.skip(f"{PHOTO} not available")
    from sdvae_addon.fit.photo import fit_photo, write_photo_fit

    fit = fit_photo(PHOTO, model=ict_model)
    out = tmp_path_factory.mktemp("photo")
    write_photo_fit(fit, out, model=ict_model)
    return fit, out / "params.json"


def test_fit_image_places_face_and_camera_as_fitted(clean_scene, addon, ict_model, photo_fit):
    """Importing the fit's params.json: a face and a camera; the camera is the scene's, 910x1137, 50 mm on a 36 mm
    sensor, the photo as its background; the face's landmarks seen through it lie within 0.3 px of the fit's."""
    fit, params = photo_fit
    assert bpy.ops.sdvae.fit_image(filepath=str(params)) == {"FINISHED"}
    ob = bpy.context.active_object
    cam = bpy.context.scene.camera
    assert ob.sdvae.is_face and cam is not None and cam.type == "CAMERA"
    assert (bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y) == (910, 1137)
    assert cam.data.lens == pytest.approx(fit.landmark_fit.camera.focal_mm, rel=1e-6)
    assert cam.data.sensor_width == 36.0
    bg = cam.data.background_images[0]
    assert bg.image is not None and bg.image.size[:] == (910, 1137)
    keys = ob.data.shape_keys.key_blocks
    for name, v in zip(ict_model.expression_names, fit.landmark_fit.expression, strict=True):
        assert keys[name].value == pytest.approx(v, abs=1e-6)
    assert ob.sdvae.age_years == pytest.approx(fit.age_years)
    assert len(ob.sdvae.identity_code) > 0 and ob.sdvae.live
    got = _landmarks_through_camera(ob, cam, ict_model)
    err = np.sqrt(((got - fit.landmark_fit.landmarks_px) ** 2).sum(1)).max()
    assert err < 0.3, err


def _fit_image_op(addon, **props):
    """Fit to Photo's operator as the panel's invoke drives it (its worker job), without a window."""
    import types

    op = types.SimpleNamespace(filepath="", image_name="", focal_mm=0.0, age_years=40.0, checkpoint="default", seed=0,
                               subdivision_level=1, reports=[])  # fmt: skip
    op.__dict__.update(props)
    op.report = lambda kind, text: op.reports.append((kind, text))
    op_cls = addon.operators.fit_image.SDVAE_OT_fit_image
    op._finish = types.MethodType(op_cls._finish, op)
    return op_cls, op


def test_fit_image_fits_a_photo_file_in_a_worker(clean_scene, addon, ict_model):
    """The UI path: the operator's own fit (MediaPipe and LBFGS in Blender's process) runs in Fit to Scan's worker
    job, reporting its stages in order, and the main thread then adds the face, its camera and the photo."""
    import importlib

    pytest.importorskip("mediapipe")
    op_cls, op = _fit_image_op(addon, filepath=str(PHOTO), age_years=35.0)
    before, _ = _state()
    job = importlib.import_module(addon.__name__ + ".bridge.scan_fit").FitJob(op_cls._prepare(op, bpy.context))
    assert _state()[0] == before  # preparing reads the scene and changes nothing
    seen = []
    job._progress = lambda stage, f: seen.append((stage, f))
    job.start().wait(120)
    assert job.done and job.error is None
    assert [s for s, _ in seen] == ["landmarks", "shape", "light", "detail", "done"]
    assert [f for _, f in seen] == sorted(f for _, f in seen)
    assert op_cls.finish_job(op, bpy.context, job) == {"FINISHED"}
    after, (w, h, cam, *_) = _state()
    assert after["objects"] == before["objects"] + 2 and after["cameras"] == before["cameras"] + 1
    assert (w, h) == (910, 1137) and cam.data.background_images[0].image.filepath.endswith(PHOTO.name)
    assert bpy.context.active_object.sdvae.age_years == pytest.approx(35.0)
    assert op.reports[-1][0] == {"INFO"} and "landmarks within" in op.reports[-1][1]


def test_fit_image_job_cancelled_adds_nothing(clean_scene, addon):
    """Esc during Fit to Photo: the fit stops at its next stage, nothing is added, and a warning says so."""
    import importlib

    pytest.importorskip("mediapipe")
    op_cls, op = _fit_image_op(addon, filepath=str(PHOTO))
    job = importlib.import_module(addon.__name__ + ".bridge.scan_fit").FitJob(op_cls._prepare(op, bpy.context))
    job._progress = lambda stage, f: job.cancel()  # Esc as the first stage starts
    before = _state()
    job.start().wait(120)
    assert job.done and type(job.error).__name__ == "FitCancelled"
    assert op_cls.finish_job(op, bpy.context, job) == {"CANCELLED"}
    assert op.reports == [({"WARNING"}, "Fit to Photo cancelled: nothing was added")]
    assert _state() == before


def test_fit_image_bad_input_changes_nothing(clean_scene, addon, tmp_path):
    bad = tmp_path / "photo.png"
    bad.write_bytes(b"not a picture")
    before = _state()
    with pytest.raises(RuntimeError, match="^Error: .*not a readable picture") as e:
        bpy.ops.sdvae.fit_image(filepath=str(bad))
    assert "Traceback" not in str(e.value) and _state() == before
    grey = bpy.data.images.new("grey", 256, 256)  # an image datablock with no face on it
    grey.pixels.foreach_set(np.full(256 * 256 * 4, 0.5, np.float32))
    before = _state()
    with pytest.raises(RuntimeError, match="^Error: no face found"):
        bpy.ops.sdvae.fit_image(image_name="grey")
    assert _state() == before
    broken = tmp_path / "params.json"
    broken.write_text(json.dumps({"identity": [0.0] * 3}))
    with pytest.raises(RuntimeError, match="^Error: .*photo fit's parameters"):
        bpy.ops.sdvae.fit_image(filepath=str(broken))
    assert _state() == before


def _track_file(tmp_path, model, video=None) -> tuple:
    rng = np.random.default_rng(2)
    identity = rng.normal(0, 0.5, model.num_identities)
    frames = []
    jaw = model.expression_names.index("jawOpen")
    for k in range(4):
        e = np.zeros(model.num_expressions)
        e[jaw] = 0.2 * k
        rv = Rotation.from_euler("yx", [-10 + 8 * k, 3], degrees=True).as_rotvec()
        frames.append({"frame": 100 + k, "time_s": (100 + k) / 24, "face_found": k != 2,
                       "axis_angle_rad": rv.tolist(), "translation_cm": [2.0 - k, 1.0, -70.0], "expression": e.tolist(),
                       "age_years": 33.0})  # fmt: skip
    camera = {"focal_px": 900.0, "cx_px": 320.0, "cy_px": 180.0, "width": 640, "height": 360}
    track = {"format": "sdvae-track-1", "video": str(video) if video else None, "fps": 24.0, "camera": camera,
             "identity": identity.tolist(), "age_years": 33.0, "expression_names": list(model.expression_names),
             "frames": frames}  # fmt: skip
    path = tmp_path / "params.json"
    path.write_text(json.dumps(track))
    return path, track


def test_track_video_keyframes_every_frame(clean_scene, addon, ict_model, tmp_path):
    """A 4-frame track imported at scene frame 10: pose, expression and age keyed on frames 10-13; at each frame
    the landmarks through the camera lie within 0.3 px of the core's projection of that frame's parameters; the
    clip is the camera's background from scene frame 10 = video frame 100."""
    from sdvae_addon.fit.image_fit import Camera
    from sdvae_addon.fit.video_fit import posed_landmarks_px

    path, track = _track_file(tmp_path, ict_model, CLIP if CLIP.is_file() else None)
    assert bpy.ops.sdvae.track_video(filepath=str(path), start_frame=10) == {"FINISHED"}
    ob, scene = bpy.context.active_object, bpy.context.scene
    cam = scene.camera
    assert (scene.frame_start, scene.frame_end) == (10, 13)
    curves = {(fc.data_path, fc.array_index): fc for fc in addon.bridge.rig.fcurves_of(ob.data.shape_keys)}
    jaw = curves[('key_blocks["jawOpen"].value', 0)]
    got = np.array([tuple(k.co) for k in jaw.keyframe_points])
    np.testing.assert_allclose(got, [(10 + k, 0.2 * k) for k in range(4)], atol=1e-6)
    paths = {(fc.data_path, fc.array_index) for fc in addon.bridge.rig.fcurves_of(ob)}
    assert {("location", i) for i in range(3)} | {("rotation_quaternion", i) for i in range(4)} <= paths
    assert ("sdvae.age_years", 0) in paths

    camera = Camera(**{k: track["camera"][k] for k in ("focal_px", "cx_px", "cy_px", "width", "height")})
    for k in range(4):
        scene.frame_set(10 + k)
        f = track["frames"][k]
        p = np.concatenate([f["axis_angle_rad"], f["translation_cm"], f["expression"]])
        want = posed_landmarks_px(ict_model, np.array(track["identity"]), p, camera)
        got = _landmarks_through_camera(ob, cam, ict_model)
        assert np.sqrt(((got - want) ** 2).sum(1)).max() < 0.3, k
        assert ob.data.shape_keys.key_blocks["jawOpen"].value == pytest.approx(0.2 * k, abs=1e-6)
        assert ob.sdvae.age_years == pytest.approx(33.0)
    if CLIP.is_file():
        bg = cam.data.background_images[0]
        assert bg.source == "MOVIE_CLIP" and bg.clip.frame_start == 10 - 100


def test_track_video_bad_input_changes_nothing(clean_scene, addon, ict_model, tmp_path):
    path, track = _track_file(tmp_path, ict_model)
    del track["frames"][1]["translation_cm"]
    path.write_text(json.dumps(track))
    before = _state()
    with pytest.raises(RuntimeError, match="^Error: not a track's parameters"):
        bpy.ops.sdvae.track_video(filepath=str(path))
    assert _state() == before
    with pytest.raises(RuntimeError, match="^Error: .*video not found"):
        bpy.ops.sdvae.track_video(filepath=str(tmp_path / "none.mp4"), out_dir=str(tmp_path / "t"))
    assert _state() == before


def test_sidebar_offers_fit_image_and_track_video(clean_scene):
    from test_blender_face import _Recorder  # records every layout call

    log = []
    bpy.types.VIEW3D_PT_sdvae_face.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    ops = [c[1][0] for c in log if c[0] == "operator"]
    assert "sdvae.fit_image" in ops and "sdvae.track_video" in ops


def test_track_video_tracks_a_clip_in_blender(clean_scene, addon, ict_model, tmp_path):
    """The operator's own track (MediaPipe and the fits in Blender's process) of frames 150-153 of the real clip:
    the face keyed on scene frames 1-4, the clip as background, the track folder holding params.json; the face's
    identity code is the track's fitted z_id and its age the fitted one."""
    pytest.importorskip("mediapipe")
    if not CLIP.is_file():
        pytest.skip(f"{CLIP} not available")
    out = tmp_path / "track"
    r = bpy.ops.sdvae.track_video(filepath=str(CLIP), frames="150-153", keyframes=1, out_dir=str(out))
    assert r == {"FINISHED"}
    ob, scene = bpy.context.active_object, bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, 4)
    track = json.loads((out / "params.json").read_text())
    assert [f["frame"] for f in track["frames"]] == [150, 151, 152, 153] and all(
        f["face_found"] for f in track["frames"]
    )
    curves = {(fc.data_path, fc.array_index): fc for fc in addon.bridge.rig.fcurves_of(ob.data.shape_keys)}
    jaw = curves[('key_blocks["jawOpen"].value', 0)]
    want = [f["expression"][ict_model.expression_names.index("jawOpen")] for f in track["frames"]]
    np.testing.assert_allclose([k.co[1] for k in jaw.keyframe_points], want, atol=1e-6)
    bg = scene.camera.data.background_images[0]
    assert bg.source == "MOVIE_CLIP" and bg.clip.frame_start == 1 - 150
    assert track["z_id"] is not None
    np.testing.assert_allclose(addon.bridge.live.identity_code(ob), track["z_id"], atol=1e-6)
    assert ob.sdvae.age_years == pytest.approx(track["frames"][0]["age_years"], abs=1e-3)


def test_track_video_job_cancelled_adds_nothing_and_keeps_the_frames(clean_scene, addon, ict_model, tmp_path):
    """The UI path: the track runs in Fit to Scan's worker job; Esc (cancel) after the first frame adds nothing,
    reports a warning, and leaves the frames done in the track folder for the next run."""
    import importlib
    import types

    pytest.importorskip("mediapipe")
    if not CLIP.is_file():
        pytest.skip(f"{CLIP} not available")
    out = tmp_path / "track"
    op_cls = addon.operators.track_video.SDVAE_OT_track_video
    op = types.SimpleNamespace(filepath=str(CLIP), frames="150-153", keyframes=1, out_dir=str(out), reports=[])
    op.report = lambda kind, text: op.reports.append((kind, text))
    run = op_cls._prepare(op, bpy.context)
    job = importlib.import_module(addon.__name__ + ".bridge.scan_fit").FitJob(run)
    calls = []
    job._progress = lambda stage, f: (calls.append(f), job.cancel())  # cancelled once the first frame is done
    before = _state()
    job.start().wait(60)
    assert job.done and type(job.error).__name__ == "FitCancelled"
    assert op_cls.finish_job(op, bpy.context, job) == {"CANCELLED"}
    assert op.reports[0][0] == {"WARNING"} and "keeps the frames done" in op.reports[0][1]
    assert _state() == before
    assert calls == [pytest.approx(0.5 / 4)]  # one report reached the job; the next raised FitCancelled
    lines = (out / "landmarks.jsonl").read_text().splitlines()
    assert [json.loads(x)["frame"] for x in lines] == [150, 151]  # it stops at the next report: after 151
