"""Edits that keep the person, in Blender: a face whose identity was encoded from a map keeps that map and, with
Residual (its default), shows source + G(target) - G(source) on every decode; Direct decodes G(target); sampled
identities are generated (decoded at the reference state and edited from there, `DetailRuntime.generate`)."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")


def _face_from_map(addon, rt, tmp_path, map_age=40.0, map_expression=""):
    from test_blender_live import make_face

    from sdvae_addon.detail.mapio import write_exr

    ob = make_face(addon, seed=2)
    # A "scan": a decoded identity plus fine ridges the decoder cannot make, so residual and direct differ.
    v = np.arange(rt.size, dtype=np.float32)
    ridges = 0.05 * np.sin(2 * np.pi * v / 5.0)[:, None] * np.ones(rt.size, np.float32)[None]
    scan = (rt.decode(rt.sample(9), np.zeros(len(rt.expression_names), np.float32), 45.0) + ridges).astype(np.float32)
    write_exr(tmp_path / "scan.exr", scan)
    result = bpy.ops.sdvae.generate(
        source="FILE", filepath=str(tmp_path / "scan.exr"), map_age=map_age, map_expression=map_expression
    )
    assert result == {"FINISHED"}
    return ob, scan


def _set_state(ob, age, **keys):
    for kb in ob.data.shape_keys.key_blocks[1:]:
        kb.value = keys.get(kb.name, 0.0)
    ob.data.shape_keys.update_tag()
    ob.sdvae.age_years = age  # the update callback refreshes; so does the depsgraph handler
    bpy.context.evaluated_depsgraph_get()


def _code(rt, **keys):
    c = np.zeros(len(rt.expression_names), np.float32)
    for k, v in keys.items():
        c[rt.expression_names.index(k)] = v
    return c


def _shown(addon, ob):
    return addon.bridge.face_object.read_map(ob.sdvae.image)


@pytest.fixture
def rt(addon):
    return addon.bridge.live.runtime("default")


def test_residual_edit_from_map_keeps_the_map_and_adds_the_models_change(clean_scene, addon, rt, tmp_path):
    live = addon.bridge.live
    ob, scan = _face_from_map(addon, rt, tmp_path, map_age=40.0)
    props = ob.sdvae
    z = live.identity_code(ob)
    np.testing.assert_allclose(z, rt.encode(scan), atol=1e-5)
    assert props.source_map is not None and props.source_map.packed_file is not None
    assert props.edit_mode == "RESIDUAL" and live.edit_mode(ob) == "residual"
    assert props.source_age_years == pytest.approx(40.0)
    np.testing.assert_array_equal(live.edit_source(ob).map_mm, scan)  # kept exactly (float image, packed)
    s = _code(rt)
    # At the source state the face shows the map itself, bit for bit.
    _set_state(ob, 40.0)
    np.testing.assert_array_equal(_shown(addon, ob), scan)
    # Elsewhere: source + G(target) - G(source), the runtime's residual edit.
    _set_state(ob, 62.0, mouthSmile_L=0.7, browInnerUp_R=0.5)
    t = _code(rt, mouthSmile_L=0.7, browInnerUp_R=0.5)
    expected = scan + (rt.decode(z, t, 62.0) - rt.decode(z, s, 40.0))
    assert rt.edit_head is not None  # the shipped checkpoint's edit head moves the map's own detail too
    expected += rt.edit_head.change(scan, s, t, 40.0, target_age_years=62.0)
    np.testing.assert_allclose(_shown(addon, ob), expected, atol=1e-5)
    np.testing.assert_array_equal(_shown(addon, ob), rt.edit(scan, z, s, 40.0, t, 62.0))
    assert np.abs(_shown(addon, ob) - rt.decode(z, t, 62.0)).max() > 0.03  # the ridges stay: not a plain decode
    # Direct: the plain decoding, exactly.
    props.edit_mode = "DIRECT"
    assert live.edit_mode(ob) == "direct"
    np.testing.assert_array_equal(_shown(addon, ob), rt.decode(z, t, 62.0))
    props.edit_mode = "RESIDUAL"
    np.testing.assert_array_equal(_shown(addon, ob), rt.edit(scan, z, s, 40.0, t, 62.0))
    # Denoise Source: the head's reading of the source's capture noise taken out, at the source state too.
    props.denoise_source = True
    np.testing.assert_array_equal(_shown(addon, ob), rt.edit(scan, z, s, 40.0, t, 62.0, denoise=True))
    _set_state(ob, 40.0)
    np.testing.assert_allclose(_shown(addon, ob), scan + rt.edit_head.change(scan, s, s, 40.0, denoise=True), atol=1e-5)
    props.denoise_source = False
    np.testing.assert_array_equal(_shown(addon, ob), scan)


def test_residual_edit_follows_keyframes_bakes_and_survives_save(clean_scene, addon, rt, tmp_path):
    live = addon.bridge.live
    ob, scan = _face_from_map(addon, rt, tmp_path, map_age=35.0, map_expression="jawOpen=0.3")
    z = live.identity_code(ob)
    s = _code(rt, jawOpen=0.3)
    np.testing.assert_array_equal(live.edit_source(ob).code, s)
    scene = bpy.context.scene
    kb = ob.data.shape_keys.key_blocks["jawOpen"]
    for frame, age, jaw in ((1, 35.0, 0.3), (10, 70.0, 0.9)):
        ob.sdvae.age_years = age
        ob.sdvae.keyframe_insert("age_years", frame=frame)
        kb.value = jaw
        kb.keyframe_insert("value", frame=frame)
    scene.frame_set(1)
    np.testing.assert_array_equal(_shown(addon, ob), scan)  # keyed back to the source state
    scene.frame_set(10)
    np.testing.assert_array_equal(_shown(addon, ob), rt.edit(scan, z, s, 35.0, _code(rt, jawOpen=0.9), 70.0))
    # Bakes read the same maps: the exact map of a frame, and the wrinkle-map set's neutral (expression 0, 70).
    np.testing.assert_array_equal(live.compute_map(ob), rt.edit(scan, z, s, 35.0, _code(rt, jawOpen=0.9), 70.0))
    assert bpy.ops.sdvae.bake_wrinkle_maps(age_key=20.0, measure=False, replace_modifier=False) == {"FINISHED"}
    neutral = addon.bridge.face_object.read_map(bpy.data.images[f"SDVAE Wrinkles {ob.name} neutral"])
    np.testing.assert_array_equal(neutral, rt.edit(scan, z, s, 35.0, _code(rt), 70.0))
    # Saved and reopened: the source map, its state and the choice come back, and the face is live.
    ob.sdvae.edit_mode = "DIRECT"
    scene.frame_set(1)
    name, path = ob.name, tmp_path / "edit.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = bpy.data.objects[name]
    assert ob.sdvae.edit_mode == "DIRECT" and ob.sdvae.source_age_years == pytest.approx(35.0)
    np.testing.assert_array_equal(live.edit_source(ob).map_mm, scan)
    np.testing.assert_array_equal(live.edit_source(ob).code, s)
    np.testing.assert_array_equal(_shown(addon, ob), rt.decode(z, s, 35.0))  # Direct, refreshed on load
    ob.sdvae.edit_mode = "RESIDUAL"
    np.testing.assert_array_equal(_shown(addon, ob), scan)
    bpy.context.scene.frame_set(10)
    np.testing.assert_array_equal(_shown(addon, ob), rt.edit(scan, z, s, 35.0, _code(rt, jawOpen=0.9), 70.0))


def test_sampled_identity_is_generated_and_failures_keep_the_source(clean_scene, addon, rt, tmp_path):
    from test_blender_face import _Recorder

    live = addon.bridge.live
    ob, scan = _face_from_map(addon, rt, tmp_path)
    source = ob.sdvae.source_map
    # A bad file changes nothing: code, source map and its state stay.
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(RuntimeError):
        bpy.ops.sdvae.generate(source="FILE", filepath=str(tmp_path / "bad.exr"), map_age=60.0)
    assert ob.sdvae.source_map == source and ob.sdvae.source_age_years == pytest.approx(40.0)
    with pytest.raises(RuntimeError):  # an unknown expression name in the map's state
        bpy.ops.sdvae.generate(source="FILE", filepath=str(tmp_path / "scan.exr"), map_expression="smile=1")
    assert ob.sdvae.source_map == source and len(bpy.data.images) == 2  # detail + source: nothing left behind
    # The panel shows the choice.
    log = []
    bpy.types.VIEW3D_PT_sdvae_identity.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    assert any(c[0] == "prop" and "edit_mode" in c[1] for c in log), log
    # A sampled identity replaces the map's: no source, generated whatever the enum says.
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=4) == {"FINISHED"}
    assert ob.sdvae.source_map is None and live.edit_mode(ob) == "direct" and ob.sdvae.edit_mode == "RESIDUAL"
    _set_state(ob, 50.0, browDown_L=0.8)
    shown = _shown(addon, ob)
    np.testing.assert_array_equal(shown, rt.generate(rt.sample(4), _code(rt, browDown_L=0.8), 50.0))
    # Not the direct decoding: the edit head moved the person's own furrows to the brow-lower and the age.
    assert np.abs(shown - rt.decode(rt.sample(4), _code(rt, browDown_L=0.8), 50.0)).max() > 0.01
    log = []
    bpy.types.VIEW3D_PT_sdvae_identity.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    assert any("generated from its code" in c[2].get("text", "") for c in log if c[0] == "label")
