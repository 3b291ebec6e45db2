"""Fit to Scan in Blender (the installed extension): the evaluated scan goes in, a face aligned to it comes out with
the fit's identity, expression, age, code and map, the scan is untouched, and a failed or cancelled fit adds nothing.

The core fit (`sdvae_addon.fit.scan.fit_scan`, a colleague's branch) is replaced by a fake that returns a ScanFit of
known values, so these tests check the Blender side exactly and stay fast.
"""

from __future__ import annotations

import importlib
import sys
import types

import numpy as np
import pytest
from conftest import need_mediapipe

bpy = pytest.importorskip("bpy")

DATA = ("objects", "meshes", "images", "textures", "materials", "scenes", "cameras", "worlds")


def _counts():
    return {k: len(getattr(bpy.data, k)) for k in DATA}


LIFT = 0.05  # the scan object's modifier moves it this far along its local z (scan units)


def _scan_object(model, vertices_cm, similarity, name="Scan"):
    """A mesh object whose *evaluated* mesh is the model's opaque parts at `similarity` (scan units per cm): the
    mesh itself sits LIFT lower and a Displace modifier (no texture, local Z) lifts it back. Its object matrix is
    not the identity."""
    from mathutils import Matrix

    from sdvae_addon.fit.landmarks import model_render_triangles

    s, r, t = similarity
    v = s * vertices_cm @ r.T + t - [0.0, 0.0, LIFT]
    me = bpy.data.meshes.new(name)
    me.from_pydata(v.tolist(), [], model_render_triangles(model).tolist())
    ob = bpy.data.objects.new(name, me)
    bpy.context.collection.objects.link(ob)
    mod = ob.modifiers.new("lift", "DISPLACE")
    mod.direction, mod.space, mod.mid_level, mod.strength = "Z", "LOCAL", 0.0, LIFT
    ob.matrix_world = Matrix.Translation((0.3, -0.2, 0.1)) @ Matrix.Rotation(0.4, 4, "Z")
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob
    return ob


def _evaluated_local(ob):
    """(N, 3) the evaluated mesh's local coordinates (the bridge's reader; the fit's input is checked against the
    original mesh plus LIFT, independently of it)."""
    scan_fit = importlib.import_module("bl_ext.user_default.sdvae.bridge.scan_fit")
    return scan_fit.evaluated_scan_arrays(bpy.context, ob)[0]


def _errors():
    """The installed extension's errors module: what its operator catches (not the test tree's twin classes)."""
    return importlib.import_module("bl_ext.user_default.sdvae.sdvae_addon.errors")


def _fake_fit(model, similarity, latent, *, fail=None, seen=None):
    from sdvae_addon.fit.align import Similarity

    rng = np.random.default_rng(4)
    identity = rng.normal(0, 1, 100)
    expression = np.clip(rng.normal(0, 0.3, 53), 0, 1)
    fitted = rng.normal(0, 0.05, (256, 256)).astype(np.float32)
    extracted = rng.normal(0, 0.05, (256, 256)).astype(np.float32)
    denoised = (0.8 * extracted).astype(np.float32)
    mask = np.zeros((256, 256), bool)
    mask[64:192, 64:192] = True
    sim = Similarity(float(similarity[0]), np.asarray(similarity[1]), np.asarray(similarity[2]))
    result = types.SimpleNamespace(
        identity=identity, expression=expression, age_years=47.0, z_id=rng.normal(0, 1, latent).astype(np.float32),
        similarity=sim, units="cm", mm_per_unit=10.0, extracted_map_mm=extracted, mask=mask, fitted_map_mm=fitted,
        denoised_map_mm=denoised, completed_map_mm=np.where(mask, denoised, fitted),
        report={"scan_to_surface_mm": {"after_details": {"median": 0.4}}},
        warnings=("a warning from the fit",),
    )  # fmt: skip

    def fit_scan(scan, *, landmarks=None, checkpoint="default", iterations=None, units="auto", progress=None,
                 cancel=None, **kw):  # fmt: skip
        if seen is not None:
            seen.update(scan=scan, landmarks=landmarks, units=units, checkpoint=checkpoint, **kw)
        for f in (0.0, 0.5, 1.0):
            if progress:
                progress("fake", f)
            if cancel is not None and cancel():
                raise _errors().FitCancelled("cancelled")
        if fail is not None:
            raise fail
        return result

    return fit_scan, result


@pytest.fixture
def fake_core(addon, monkeypatch):
    """Install a fake `fit_scan` where the operator looks for it: returns a setter(fit_scan function)."""
    name = addon.__name__ + ".sdvae_addon.fit.scan"
    try:
        real = importlib.import_module(name)
    except ImportError:  # the colleague's scan.py is not merged yet: a module of the contract's shape
        real = None

    def install(fn):
        if real is not None:
            monkeypatch.setattr(real, "fit_scan", fn)
        else:
            monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(fit_scan=fn))

    return install


@pytest.fixture
def scene_with_scan(clean_scene, ict_model):
    rng = np.random.default_rng(11)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r = q if np.linalg.det(q) > 0 else -q
    sim = (0.01, r, np.array([0.05, -0.02, 0.3]))  # a scan in metres (0.01 m per cm), turned and moved
    ob = _scan_object(ict_model, ict_model.neutral_cm.astype(np.float64), sim)
    return ob, sim


def _landmarks_file(tmp_path, ob, ict_model):
    co = _evaluated_local(ob)
    path = tmp_path / "scan.landmarks.npy"
    np.save(path, co[ict_model.landmark_vertices])
    return path


def _world_vertices(ob):
    m = np.array(ob.matrix_world)
    return _evaluated_local(ob) @ m[:3, :3].T + m[:3, 3]


def test_fit_scan_builds_an_aligned_editable_face(scene_with_scan, fake_core, addon, ict_model, tmp_path):
    ob, sim = scene_with_scan
    before_co = np.array([v.co[:] for v in ob.data.vertices])
    before_matrix = np.array(ob.matrix_world)
    before_trs = (ob.location[:], ob.rotation_euler[:], ob.scale[:], [m.name for m in ob.modifiers])
    latent = addon.bridge.live.runtime("default").latent
    seen = {}
    fn, fit = _fake_fit(ict_model, sim, latent, seen=seen)
    fake_core(fn)
    path = _landmarks_file(tmp_path, ob, ict_model)
    assert bpy.ops.sdvae.fit_scan(landmarks_file=str(path), units="m", age_years=52.0, denoise_scan=False) == {
        "FINISHED"
    }
    face = bpy.context.active_object
    assert face is not ob and face.sdvae.is_face and face.name == "Scan SDVAE"
    # What the core got: the scan's evaluated mesh (the modifier's lift included) in its local space, the file's
    # landmarks, the unit, the known age (0 would be "fit it": None), Denoise Scan off.
    assert seen["units"] == "m" and seen["age_years"] == 52.0 and seen["config"].denoise is False
    used = np.unique(np.array([p.vertices[:] for p in ob.data.polygons]))  # the core drops loose vertices
    np.testing.assert_array_equal(used, np.arange(len(used)))
    np.testing.assert_allclose(seen["scan"].vertices, before_co[used] + [0.0, 0.0, LIFT], atol=1e-6)
    np.testing.assert_allclose(seen["landmarks"], seen["scan"].vertices[ict_model.landmark_vertices], atol=1e-6)
    # The scan is untouched.
    np.testing.assert_array_equal(np.array([v.co[:] for v in ob.data.vertices]), before_co)
    assert (ob.location[:], ob.rotation_euler[:], ob.scale[:], [m.name for m in ob.modifiers]) == before_trs
    # Aligned: the face's identity + expression mesh, through its matrix, is the model's surface under the fit's
    # similarity, in the scan object's space (world = scan matrix @ similarity).
    want_cm = ict_model.vertices(fit.identity.astype(np.float32), fit.expression.astype(np.float32))
    s, r, t = sim
    want = (s * np.asarray(want_cm, np.float64) @ r.T + t) @ before_matrix[:3, :3].T + before_matrix[:3, 3]
    face.sdvae.subdivision_level = 0
    face.modifiers["SDVAE Detail"].show_viewport = False  # the detail moves skin by up to a fraction of a mm
    got = _world_vertices(face)
    assert np.abs(got - want).max() < 2e-6  # metres: float32 round-off at this scale
    face.modifiers["SDVAE Detail"].show_viewport = True
    # The fit's state: shape keys = expression, age, identity code, the fitted map shown exactly at that state.
    keys = face.data.shape_keys.key_blocks
    np.testing.assert_allclose([keys[n].value for n in ict_model.expression_names], fit.expression, atol=1e-6)
    assert face.sdvae.age_years == pytest.approx(47.0)
    np.testing.assert_allclose(addon.bridge.live.identity_code(face), fit.z_id, atol=1e-6)
    shown = addon.bridge.face_object.read_map(face.sdvae.image)
    np.testing.assert_allclose(shown, fit.fitted_map_mm, atol=1e-6)
    assert face.sdvae.source_map is not None and face.sdvae.edit_mode == "RESIDUAL"
    # Editable: 30 years older moves the map (the model's change on top of the fitted detail).
    face.sdvae.age_years = 77.0
    older = addon.bridge.face_object.read_map(face.sdvae.image)
    assert np.abs(older - fit.fitted_map_mm).max() > 1e-3


def test_scan_detail_option_keeps_measured_detail(scene_with_scan, fake_core, addon, ict_model, tmp_path):
    ob, sim = scene_with_scan
    fn, fit = _fake_fit(ict_model, sim, addon.bridge.live.runtime("default").latent)
    fake_core(fn)
    path = _landmarks_file(tmp_path, ob, ict_model)
    assert bpy.ops.sdvae.fit_scan(landmarks_file=str(path), detail="SCAN") == {"FINISHED"}
    face = bpy.context.active_object
    # the scan's detail is its source map: the scan denoiser's map where it was measured (Denoise Source off)
    assert not face.sdvae.denoise_source
    shown = addon.bridge.face_object.read_map(face.sdvae.image)
    np.testing.assert_allclose(shown[fit.mask], fit.denoised_map_mm[fit.mask], atol=1e-6)
    np.testing.assert_allclose(shown[~fit.mask], fit.fitted_map_mm[~fit.mask], atol=1e-6)
    rt = addon.bridge.live.runtime("default")
    source = np.where(fit.mask, fit.denoised_map_mm, fit.fitted_map_mm).astype(np.float32)
    code = np.asarray(fit.expression, np.float32)
    face.sdvae.denoise_source = True  # on: the edit head's capture noise taken out at every state
    want = source + rt.edit_head.change(source, code, code, fit.age_years, denoise=True)
    shown = addon.bridge.face_object.read_map(face.sdvae.image)
    np.testing.assert_allclose(shown, want, atol=1e-5)
    assert np.abs(shown - source).max() > 1e-3  # the denoising did something


def test_failed_fit_leaves_the_scene_as_it_was(scene_with_scan, fake_core, addon, ict_model, tmp_path):
    ob, sim = scene_with_scan
    path = _landmarks_file(tmp_path, ob, ict_model)
    latent = addon.bridge.live.runtime("default").latent
    before = _counts()
    fn, _ = _fake_fit(ict_model, sim, latent, fail=_errors().FitError("the fit diverged: check the landmarks file"))
    fake_core(fn)
    with pytest.raises(RuntimeError, match="^Error: the fit diverged") as e:  # the operator's ERROR report
        bpy.ops.sdvae.fit_scan(landmarks_file=str(path))
    assert "Traceback" not in str(e.value)  # reported, not raised
    assert _counts() == before and bpy.context.active_object is ob
    # A failure while building the face (an identity code the checkpoint cannot decode) removes what it made.
    fn, fit = _fake_fit(ict_model, sim, latent + 3)
    fake_core(fn)
    with pytest.raises(RuntimeError):
        bpy.ops.sdvae.fit_scan(landmarks_file=str(path))
    assert _counts() == before and bpy.context.active_object is ob


def test_cancelled_job_adds_nothing(scene_with_scan, addon, ict_model):
    ob, sim = scene_with_scan
    fn, _ = _fake_fit(ict_model, sim, addon.bridge.live.runtime("default").latent)
    job = importlib.import_module(addon.__name__ + ".bridge.scan_fit").FitJob(lambda **kw: fn(None, **kw))
    job.cancel()
    job.start().wait(10)
    assert job.done and type(job.error).__name__ == "FitCancelled" and job.result is None
    before = _counts()
    op = types.SimpleNamespace(reports=[])
    op.report = lambda kind, text: op.reports.append((kind, text))
    result = addon.operators.fit_scan.SDVAE_OT_fit_scan.finish_job(op, bpy.context, job)
    assert result == {"CANCELLED"} and op.reports == [({"WARNING"}, "Fit to Scan cancelled: nothing was added")]
    assert _counts() == before
    # The job reports progress as the fit goes.
    fn2, fit = _fake_fit(ict_model, sim, 8)
    job = importlib.import_module(addon.__name__ + ".bridge.scan_fit").FitJob(lambda **kw: fn2(None, **kw)).start()
    job.wait(10)
    assert job.done and job.error is None and job.result is fit and (job.stage, job.fraction) == ("fake", 1.0)
    # The scan deleted while the fit ran: reported, nothing added.
    op.reports.clear()
    op._scan = ob
    bpy.data.objects.remove(ob)
    before = _counts()
    assert addon.operators.fit_scan.SDVAE_OT_fit_scan.finish_job(op, bpy.context, job) == {"CANCELLED"}
    assert op.reports[0][0] == {"ERROR"} and "deleted" in op.reports[0][1] and _counts() == before


def test_automatic_landmarks_in_blender(scene_with_scan, fake_core, addon, ict_model):
    need_mediapipe()
    ob, sim = scene_with_scan
    seen = {}
    fn, _ = _fake_fit(ict_model, sim, addon.bridge.live.runtime("default").latent, seen=seen)
    fake_core(fn)
    before_scenes = len(bpy.data.scenes)
    assert bpy.ops.sdvae.fit_scan() == {"FINISHED"}
    assert seen["age_years"] is None  # Age 0: fitted
    assert seen["config"].denoise  # Denoise Scan is on by default
    lm = seen["landmarks"]
    co = _evaluated_local(ob)[ict_model.landmark_vertices]
    err_mm = np.linalg.norm(lm - co, axis=1) / sim[0] * 10.0
    ok = np.isfinite(err_mm)
    assert ok.sum() >= 60 and np.median(err_mm[ok]) < 2.0
    assert len(bpy.data.scenes) == before_scenes  # the renders' scene is gone


def test_poll_and_missing_dependencies_say_why(scene_with_scan, addon, ict_model, tmp_path, monkeypatch):
    ob, _ = scene_with_scan
    path = _landmarks_file(tmp_path, ob, ict_model)
    deps = addon.bridge.dependencies
    real = deps._installed
    before = _counts()
    monkeypatch.setattr(deps, "_installed", lambda m: (None, None) if m == "mediapipe" else real(m))
    with pytest.raises(RuntimeError, match="mediapipe is not installed .*automatic scan landmarks"):
        bpy.ops.sdvae.fit_scan()
    monkeypatch.setattr(deps, "_installed", lambda m: (None, None) if m == "torch" else real(m))
    with pytest.raises(RuntimeError, match=r"torch is not installed \(needed for fitting"):
        bpy.ops.sdvae.fit_scan(landmarks_file=str(path))  # a landmarks file needs no mediapipe, but torch
    assert _counts() == before
    ob.select_set(False)
    bpy.context.view_layer.objects.active = None
    assert not bpy.ops.sdvae.fit_scan.poll()  # nothing selected
    bpy.ops.sdvae.add_face()
    assert not bpy.ops.sdvae.fit_scan.poll()  # an SDVAE face is not a scan


class _Layout:
    """Records what a draw function puts on a layout."""

    def __init__(self):
        self.lines = []

    def row(self):
        return self

    def label(self, text="", icon="NONE"):
        self.lines.append(("label", text, icon))

    def operator(self, idname, text="", icon="NONE"):
        self.lines.append(("operator", idname, text))
        return types.SimpleNamespace()


def test_get_the_mediapipe_model_from_blender(clean_scene, addon, tmp_path, monkeypatch):
    from conftest import MEDIAPIPE_MODEL

    if not MEDIAPIPE_MODEL.exists():
        pytest.skip("no MediaPipe bundle in ../shared")
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("SDVAE_MEDIAPIPE_MODEL", raising=False)
    layout = _Layout()
    addon.bridge.properties.draw_mediapipe_model(layout)
    assert layout.lines[0][2] == "ERROR" and ("operator", "sdvae.get_face_model", "Download") in layout.lines
    assert bpy.ops.sdvae.get_face_model(asset="mediapipe", filepath=str(MEDIAPIPE_MODEL)) == {"FINISHED"}
    installed = tmp_path / "mediapipe" / "face_landmarker.task"
    assert installed.read_bytes() == MEDIAPIPE_MODEL.read_bytes()
    layout = _Layout()
    addon.bridge.properties.draw_mediapipe_model(layout)
    assert layout.lines == [("label", f"MediaPipe face landmarker: {installed}", "CHECKMARK")]


def test_sidebar_offers_fit_to_scan_on_a_scan(scene_with_scan):
    from test_blender_face import _Recorder  # records every layout call

    log = []
    bpy.types.VIEW3D_PT_sdvae_face.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    assert ("operator", ("sdvae.fit_scan",), {"icon": "MOD_SHRINKWRAP"}) in log
    assert any(c[0] == "label" and c[2].get("text") == "Scan: Scan" for c in log)


def test_install_mediapipe_operator(clean_scene, addon, monkeypatch):
    import sys

    deps = addon.bridge.dependencies
    system = bpy.context.preferences.system
    online = system.use_online_access
    try:
        system.use_online_access = False
        assert not bpy.ops.sdvae.install_mediapipe.poll()  # offline: greyed out
        system.use_online_access = True
        fail = [sys.executable, "-c", "import sys; print('no matching mediapipe'); sys.exit(1)"]
        monkeypatch.setattr(deps, "mediapipe_install_command", lambda: fail)
        with pytest.raises(RuntimeError, match=r"Installing mediapipe failed \(pip exit 1\).*no matching mediapipe"):
            bpy.ops.sdvae.install_mediapipe()
        monkeypatch.setattr(deps, "mediapipe_install_command", lambda: [sys.executable, "-c", "print('ok')"])
        assert bpy.ops.sdvae.install_mediapipe() == {"FINISHED"}  # the venv's mediapipe is importable
        cmd = deps._mediapipe_command("/x")
        assert cmd[-2:] == ["mediapipe==1.2.3", f"numpy=={np.__version__}"] and cmd[4:6] == ["--target", "/x"]
    finally:
        system.use_online_access = online
