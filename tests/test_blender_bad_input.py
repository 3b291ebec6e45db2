"""Bad input in Blender (issue 21): property callbacks report through the face's error text instead of raising, one
age rule, no silent success (missing folders, a deleted Displace modifier, out-of-range performances)."""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")


def make_face(level=0, seed=3):
    assert bpy.ops.sdvae.add_face(subdivision_level=level) == {"FINISHED"}
    ob = bpy.context.active_object
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=seed) == {"FINISHED"}
    return ob


def image_map(addon, ob):
    return addon.bridge.face_object.read_map(ob.sdvae.image)


def test_live_switch_reports_a_missing_checkpoint_on_the_face(clean_scene, addon, tmp_path):
    live = addon.bridge.live
    ob = make_face()
    before = image_map(addon, ob)
    ob.sdvae.checkpoint = str(tmp_path / "missing.safetensors")
    live._ERRORS.clear()
    ob.sdvae.live = False
    ob.sdvae.live = True  # the callback re-decodes: it must report, not raise into Blender
    assert "checkpoint not found" in live.last_error(ob) and "missing.safetensors" in live.last_error(ob)
    np.testing.assert_array_equal(image_map(addon, ob), before)
    ob.sdvae.checkpoint = "default"
    assert live.last_error(ob) == ""  # fixed: the error goes away


def test_age_nan_is_refused_at_the_property_with_the_core_message(clean_scene, addon):
    from sdvae_addon.model import AGE_LIMITS_YEARS, check_age

    live = addon.bridge.live
    ob = make_face()
    ob.sdvae.age_years = 50.0
    at50 = image_map(addon, ob)
    ob.sdvae.age_years = math.nan
    assert ob.sdvae.age_years == 50.0  # refused: the last good age stays
    with pytest.raises(Exception) as e:
        check_age(math.nan)
    assert live.last_error(ob) == str(e.value)
    np.testing.assert_array_equal(image_map(addon, ob), at50)
    ob.sdvae.age_years = -5.0  # clamped to the rule's range by the property itself
    assert ob.sdvae.age_years == AGE_LIMITS_YEARS[0] and live.last_error(ob) == ""
    ob.sdvae.age_years = 1000.0
    assert ob.sdvae.age_years == AGE_LIMITS_YEARS[1]
    prop = ob.sdvae.bl_rna.properties["age_years"]
    assert (prop.hard_min, prop.hard_max) == AGE_LIMITS_YEARS


def test_bake_map_into_a_missing_folder_fails_and_creates_nothing(clean_scene, addon, tmp_path):
    make_face()
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.sdvae.bake_map(filepath=str(tmp_path / "nonexistent" / "dir" / "x"))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.sdvae.bake_sequence(directory=str(tmp_path / "nonexistent" / "dir"), png16=False, normal="NONE")
    assert list(tmp_path.iterdir()) == []


def test_generate_restores_a_deleted_displace_modifier(clean_scene, addon):
    fo = addon.bridge.face_object
    ob = make_face(seed=3)
    ob.modifiers.remove(ob.modifiers[fo.DISPLACE_NAME])
    bpy.ops.sdvae.generate(source="PRIOR", seed=4)
    mod = ob.modifiers.get(fo.DISPLACE_NAME)
    assert mod is not None and mod.texture.image == ob.sdvae.image and mod.vertex_group == fo.SKIN_GROUP
    assert [m.type for m in ob.modifiers] == ["SUBSURF", "DISPLACE"]
    # it displaces again: the evaluated mesh moves by the map
    dg = bpy.context.evaluated_depsgraph_get()
    me = ob.evaluated_get(dg).to_mesh()
    moved = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", moved)
    ob.evaluated_get(dg).to_mesh_clear()
    base = np.empty(len(ob.data.vertices) * 3, np.float32)
    ob.data.vertices.foreach_get("co", base)
    assert np.abs(moved - base).max() > 1e-7


def test_from_map_on_a_folder_says_it_is_a_folder(clean_scene, addon, tmp_path):
    make_face()
    (tmp_path / "adir.exr").mkdir()
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.sdvae.generate(source="FILE", filepath=str(tmp_path / "adir.exr"))


def test_live_link_out_of_range_is_clamped_and_counted_and_frames_match_the_take(clean_scene, addon, tmp_path, capfd):
    from sdvae_addon.animation.performance import LIVE_LINK_HEADER

    ob = make_face()
    cols = LIVE_LINK_HEADER.split(",")
    n = 240  # a 96-frame take at 24 fps, captured at 60 fps: 4 s
    lines = [LIVE_LINK_HEADER]
    for i in range(n):
        sec, frame = divmod(i, 60)
        vals = {"JawOpen": 5.0 if i == 10 else (-3.0 if i == 11 else 0.2), "EyeBlinkLeft": 0.5}
        lines.append(",".join([f"12:00:{sec:02d}:{frame:02d}.000", "61", *(str(vals.get(c, 0)) for c in cols[2:])]))
    take = tmp_path / "take.csv"
    take.write_text("\n".join(lines) + "\n")
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    capfd.readouterr()
    assert bpy.ops.sdvae.import_expression(filepath=str(take), start_frame=1, source_fps=60.0) == {"FINISHED"}
    text = capfd.readouterr().out
    assert (scene.frame_start, scene.frame_end) == (1, 96)
    assert "frames 1-96" in text and "clamped 2 values" in text, text
    fc = next(
        f for f in addon.bridge.rig.fcurves_of(ob.data.shape_keys) if f.data_path == 'key_blocks["jawOpen"].value'
    )
    values = np.array([kp.co[1] for kp in fc.keyframe_points])
    assert values.max() == pytest.approx(1.0) and values.min() == pytest.approx(0.0)
