"""Details in Blender (the installed extension zip): generate, age and expression, animation and drivers,
performance import, bake, wrinkle-map sets, save/reopen, and generating without torch."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parent.parent


def make_face(addon, level=0, seed=3):
    assert bpy.ops.sdvae.add_face(subdivision_level=level) == {"FINISHED"}
    ob = bpy.context.active_object
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=seed) == {"FINISHED"}
    return ob


def image_map(addon, ob):
    return addon.bridge.face_object.read_map(ob.sdvae.image)


def code_of(rt, **values):
    c = np.zeros(len(rt.expression_names), np.float32)
    for k, v in values.items():
        c[rt.expression_names.index(k)] = v
    return c


@pytest.fixture
def rt(addon):
    return addon.bridge.live.runtime("default")


def test_generate_writes_the_generated_map(clean_scene, addon, rt):
    from sdvae_addon.model import REFERENCE_AGE

    ob = make_face(addon, seed=5)
    z = addon.bridge.live.identity_code(ob)
    assert z.shape == (rt.latent,) and np.abs(z).sum() > 0
    np.testing.assert_array_equal(z, rt.sample(5))  # the seeded prior sample
    m = image_map(addon, ob)
    neutral = np.zeros(len(rt.expression_names), np.float32)
    # A sampled face: decoded neutral at the reference age, then edited to its state (30 years) with the edit head.
    base = rt.decode_batch(z[None], neutral[None], np.array([REFERENCE_AGE]))[0]
    head = rt.edit_head.change(base, neutral, neutral, REFERENCE_AGE, False, 30.0)
    moved = rt.decode_batch(z[None], neutral[None], np.array([30.0]))[0] - base
    np.testing.assert_allclose(m, base + moved + head, atol=1e-6)
    assert np.abs(head).max() > 0.01  # 12 years younger: the head's age change is in the map
    assert np.abs(m).max() > 1e-3  # a real map, not zeros
    # The core's torch API generates the same map (the shipped ONNX decoder is exported from the same weights).
    from sdvae_addon.api import DetailModel

    ref = DetailModel.load("default").generate(z, None, 30.0)
    assert np.abs(ref - m).max() < 1e-4
    # Another seed, another identity; the stored code regenerates the same map.
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=6) == {"FINISHED"}
    assert np.abs(image_map(addon, ob) - m).max() > 1e-3
    addon.bridge.face_object.write_map(ob.sdvae.image, np.zeros_like(m))
    assert bpy.ops.sdvae.generate(source="STORED") == {"FINISHED"}
    np.testing.assert_array_equal(addon.bridge.live.identity_code(ob), rt.sample(6))


def test_generate_from_map_file_and_bad_file(clean_scene, addon, rt, tmp_path):
    from sdvae_addon.detail.mapio import write_exr

    ob = make_face(addon, seed=1)
    target = rt.decode(rt.sample(9), np.zeros(len(rt.expression_names), np.float32), 40.0)
    write_exr(tmp_path / "scan.exr", target)
    assert bpy.ops.sdvae.generate(source="FILE", filepath=str(tmp_path / "scan.exr")) == {"FINISHED"}
    z = addon.bridge.live.identity_code(ob)
    np.testing.assert_allclose(z, rt.encode(target), atol=1e-5)
    before = z.copy()
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(RuntimeError):  # operators report errors; bpy raises them as RuntimeError in scripts
        bpy.ops.sdvae.generate(source="FILE", filepath=str(tmp_path / "bad.exr"))
    np.testing.assert_array_equal(addon.bridge.live.identity_code(ob), before)  # nothing lost


def test_age_slider_and_shape_keys_redecode_once(clean_scene, addon, rt):
    ob = make_face(addon)
    live = addon.bridge.live
    z = live.identity_code(ob)
    n0 = rt.decodes
    ob.sdvae.age_years = 55.0  # the update callback decodes
    np.testing.assert_array_equal(image_map(addon, ob), rt.generate(z, code_of(rt), 55.0))
    assert rt.decodes == n0 + 1
    ob.sdvae.age_years = 55.0  # unchanged: no decode
    bpy.context.evaluated_depsgraph_get()
    assert rt.decodes == n0 + 1
    ob.data.shape_keys.key_blocks["browInnerUp_L"].value = 0.7
    ob.data.shape_keys.update_tag()
    bpy.context.evaluated_depsgraph_get()  # depsgraph_update_post refreshes the map
    np.testing.assert_array_equal(image_map(addon, ob), rt.generate(z, code_of(rt, browInnerUp_L=0.7), 55.0))
    assert rt.decodes == n0 + 2


def test_keyed_age_and_expression_exact_per_frame(clean_scene, addon, rt):
    ob = make_face(addon)
    z = addon.bridge.live.identity_code(ob)
    ob.sdvae.age_years = 20.0
    ob.sdvae.keyframe_insert("age_years", frame=1)
    ob.sdvae.age_years = 70.0
    ob.sdvae.keyframe_insert("age_years", frame=50)
    kb = ob.data.shape_keys.key_blocks["mouthSmile_R"]
    kb.value = 0.0
    kb.keyframe_insert("value", frame=1)
    kb.value = 1.0
    kb.keyframe_insert("value", frame=50)
    scene = bpy.context.scene
    for frame, age, smile in ((1, 20.0, 0.0), (50, 70.0, 1.0), (1, 20.0, 0.0)):
        scene.frame_set(frame)
        exact = rt.generate(z, code_of(rt, mouthSmile_R=smile), age)
        assert np.abs(image_map(addon, ob) - exact).max() < 1e-5
    scene.frame_set(25)
    dg = bpy.context.evaluated_depsgraph_get()
    age = ob.evaluated_get(dg).sdvae.age_years
    assert 20.0 < age < 70.0
    assert np.abs(image_map(addon, ob) - rt.generate(z, code_of(rt, mouthSmile_R=kb.value), age)).max() < 1e-5


def test_control_rig_drives_shape_keys_and_age(clean_scene, addon, rt):
    ob = make_face(addon)
    assert bpy.ops.sdvae.add_control_rig() == {"FINISHED"}
    ctrl = ob.sdvae.controller
    assert ctrl is not None and "age" in ctrl.keys() and "jawOpen" in ctrl.keys()
    drivers = ob.data.shape_keys.animation_data.drivers
    assert len(drivers) == len(rt.expression_names)
    assert all(d.driver.type == "SCRIPTED" and d.driver.expression == "var" for d in drivers)
    assert all(d.driver.is_simple_expression for d in drivers)  # evaluates with script auto-run off
    ctrl["jawOpen"] = 0.8
    ctrl["age"] = 62.0
    ctrl.update_tag()
    bpy.context.scene.frame_set(bpy.context.scene.frame_current)
    assert ob.data.shape_keys.key_blocks["jawOpen"].value == pytest.approx(0.8)
    z = addon.bridge.live.identity_code(ob)
    exact = rt.generate(z, code_of(rt, jawOpen=0.8), 62.0)
    assert np.abs(image_map(addon, ob) - exact).max() < 1e-5
    with pytest.raises(RuntimeError, match="already has a control rig"):
        bpy.ops.sdvae.add_control_rig()


from sdvae_addon.animation.performance import LIVE_LINK_HEADER  # noqa: E402


def write_live_link(path: Path, rows: list[tuple[str, dict]]):
    cols = LIVE_LINK_HEADER.split(",")
    lines = [LIVE_LINK_HEADER]
    for tc, vals in rows:
        lines.append(",".join([tc, "61"] + [str(vals.get(c, 0.0)) for c in cols[2:]]))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("with_rig", [False, True])
def test_live_link_import_keyframes(clean_scene, addon, tmp_path, with_rig):
    ob = make_face(addon)
    if with_rig:
        bpy.ops.sdvae.add_control_rig()
    csv = tmp_path / "take.csv"
    write_live_link(
        csv,
        [
            ("10:00:00:00.000", {"JawOpen": 0.1, "EyeBlinkLeft": 0.0, "CheekPuff": 0.2}),
            ("10:00:00:15.000", {"JawOpen": 0.5, "EyeBlinkLeft": 1.0, "CheekPuff": 0.4}),
            ("10:00:01:00.000", {"JawOpen": 0.9, "EyeBlinkLeft": 0.5, "CheekPuff": 0.6}),
        ],
    )
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    assert bpy.ops.sdvae.import_expression(filepath=str(csv), start_frame=10, source_fps=30.0) == {"FINISHED"}
    owner = ob.sdvae.controller if with_rig else ob.data.shape_keys
    fcurves = {fc.data_path: fc for fc in addon.bridge.rig.fcurves_of(owner)}
    jaw = fcurves['["jawOpen"]' if with_rig else 'key_blocks["jawOpen"].value']
    co = np.array([kp.co[:] for kp in jaw.keyframe_points])
    # 0, 0.5 and 1 s at 24 fps from frame 10
    np.testing.assert_allclose(co, [[10, 0.1], [22, 0.5], [34, 0.9]], atol=1e-5)
    for side in ("cheekPuff_L", "cheekPuff_R"):  # ARKit's single CheekPuff drives both sides
        fc = fcurves[f'["{side}"]' if with_rig else f'key_blocks["{side}"].value']
        np.testing.assert_allclose([kp.co[1] for kp in fc.keyframe_points], [0.2, 0.4, 0.6], atol=1e-6)
    assert (scene.frame_start, scene.frame_end) == (10, 34)
    scene.frame_set(22)
    assert ob.data.shape_keys.key_blocks["eyeBlink_L"].value == pytest.approx(1.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("Timecode,BlendShapeCount,JawOpen\nnot-a-timecode,1,0.5\n")
    with pytest.raises(RuntimeError, match="timecode"):
        bpy.ops.sdvae.import_expression(filepath=str(bad))


def test_bake_map_reads_back(clean_scene, addon, tmp_path, ict_model):
    from sdvae_addon.detail.mapio import read_map
    from sdvae_addon.detail.normalmap import tangent_normal_map, texel_size_mm

    ob = make_face(addon)
    ob.sdvae.age_years = 60.0
    m = image_map(addon, ob)
    stem = tmp_path / "out" / "face_detail"
    assert bpy.ops.sdvae.bake_map(filepath=str(stem), normal="DIRECTX") == {"FINISHED"}
    np.testing.assert_array_equal(read_map(tmp_path / "out" / "face_detail.exr"), m)
    png = read_map(tmp_path / "out" / "face_detail.png")
    scale = json.loads((tmp_path / "out" / "face_detail.png.json").read_text())["scale_mm"]
    clipped = np.clip(m, -scale, scale * 32767 / 32768)  # FaceScape's 16-bit range is +-0.914 mm
    assert np.abs(png - clipped).max() <= scale / 32768 * 0.5 + 1e-7
    import cv2

    n16 = cv2.imread(str(tmp_path / "out" / "face_detail_normal.png"), cv2.IMREAD_UNCHANGED)
    assert n16.dtype == np.uint16 and n16.shape == (*m.shape, 3)
    got = n16[::-1, :, ::-1].astype(np.float32) / 65535.0  # files store the top row first, BGR in OpenCV
    want = tangent_normal_map(m, texel_size_mm(ict_model, m.shape[0]), convention="DIRECTX")
    assert np.abs(got - want).max() <= 1.0 / 65535 + 1e-6
    assert (np.abs(got[..., :2] - 0.5) > 1e-3).any()  # the details tilt the normals


def test_bake_sequence_matches_each_frame(clean_scene, addon, rt, tmp_path):
    from sdvae_addon.detail.mapio import read_map

    ob = make_face(addon)
    z = addon.bridge.live.identity_code(ob)
    ob.sdvae.age_years = 25.0
    ob.sdvae.keyframe_insert("age_years", frame=1)
    ob.sdvae.age_years = 65.0
    ob.sdvae.keyframe_insert("age_years", frame=3)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 3
    assert bpy.ops.sdvae.bake_sequence(directory=str(tmp_path), prefix="d_", png16=False, normal="NONE") == {"FINISHED"}
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["d_0001.exr", "d_0002.exr", "d_0003.exr"]
    for f, age in ((1, 25.0), (2, 45.0), (3, 65.0)):
        exact = rt.generate(z, code_of(rt), age)
        assert np.abs(read_map(tmp_path / f"d_{f:04d}.exr") - exact).max() < 1e-5


def _evaluate_wrinkle_group(tree, weights):
    """Follow the group's node graph (output <- multiply-add chain <- image textures) in numpy."""
    from sdvae_addon.detail import mapio  # noqa: F401  (import check only)

    def image_of(node):
        img = node.image
        w, h = img.size
        px = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(px)
        return px.reshape(h, w, 4)[..., :3].mean(-1)

    def value(socket):
        link = socket.links[0] if socket.is_linked else None
        if link is None:
            return np.float32(socket.default_value)
        node = link.from_node
        if node.bl_idname == "ShaderNodeTexImage":
            return image_of(node)
        if node.bl_idname == "NodeGroupInput":
            return np.float32(weights[link.from_socket.name])
        assert node.bl_idname == "ShaderNodeMath" and node.operation == "MULTIPLY_ADD"
        return value(node.inputs[0]) * value(node.inputs[1]) + value(node.inputs[2])

    out = next(n for n in tree.nodes if n.bl_idname == "NodeGroupOutput")
    return value(out.inputs[0])


def test_wrinkle_map_set_reproduces_key_poses(clean_scene, addon, rt):
    ob = make_face(addon)
    z = addon.bridge.live.identity_code(ob)
    ob.sdvae.age_years = 30.0
    assert bpy.ops.sdvae.add_control_rig() == {"FINISHED"}  # the age then drives the set without the add-on
    ctrl = ob.sdvae.controller
    assert bpy.ops.sdvae.bake_wrinkle_maps(age_key=70.0, measure=False) == {"FINISHED"}
    rig = addon.bridge.rig
    node = next(
        m.node_tree.nodes["SDVAE Wrinkles"]
        for m in (s.material for s in ob.material_slots)
        if m and "SDVAE Wrinkles" in m.node_tree.nodes
    )
    tree = node.node_tree
    mat = next(s.material for s in ob.material_slots if s.material and "SDVAE Wrinkles" in s.material.node_tree.nodes)
    assert all(fc.driver.is_simple_expression for fc in mat.node_tree.animation_data.drivers)
    assert not ob.modifiers["SDVAE Detail"].show_render  # details come from the material alone
    keys = ob.data.shape_keys.key_blocks
    scene = bpy.context.scene
    from sdvae_addon.detail.wrinkle_set import GROUPS

    # The key poses: neutral, each tested group's keys at 1, and the age key.
    poses = [({}, 30.0), *[(dict.fromkeys(GROUPS[g], 1.0), 30.0) for g in ("smile_L", "brow_raise_R", "pucker")]]
    poses.append(({}, 70.0))
    for pose, age in poses:
        for kb in keys[1:]:
            ctrl[kb.name] = pose.get(kb.name, 0.0)
        ctrl["age"] = age
        ctrl.update_tag()
        scene.frame_set(scene.frame_current)  # drivers run
        assert ob.sdvae.age_years == pytest.approx(age)
        weights = rig.group_weights(ob)
        blended = _evaluate_wrinkle_group(tree, weights)
        exact = rt.generate(z, code_of(rt, **pose), age)
        assert np.abs(blended - exact).max() < 2e-5, (pose, age)
    assert rig.group_weights(ob)["age"] == pytest.approx(1.0)


def test_saved_file_reopens_live(clean_scene, addon, rt, tmp_path):
    ob = make_face(addon)
    z = addon.bridge.live.identity_code(ob)
    ob.sdvae.age_years = 20.0
    ob.sdvae.keyframe_insert("age_years", frame=1)
    ob.sdvae.age_years = 68.0
    ob.sdvae.keyframe_insert("age_years", frame=20)
    bpy.context.scene.frame_set(1)
    name = ob.name
    path = tmp_path / "face.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = bpy.data.objects[name]
    np.testing.assert_array_equal(addon.bridge.live.identity_code(ob), z)
    assert np.abs(image_map(addon, ob) - rt.generate(z, code_of(rt), 20.0)).max() < 1e-5  # packed and refreshed
    bpy.context.scene.frame_set(20)
    assert np.abs(image_map(addon, ob) - rt.generate(z, code_of(rt), 68.0)).max() < 1e-5


def test_new_panels_draw(clean_scene, addon):
    from test_blender_face import _Recorder

    ob = make_face(addon)
    ob.sdvae.age_years = 80.0
    for name in ("identity", "age_expression", "animation", "bake"):
        panel = getattr(bpy.types, f"VIEW3D_PT_sdvae_{name}")
        assert panel.poll(bpy.context)
        log = []
        panel.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
        assert log, name
        if name == "age_expression":
            assert any("Extrapolating" in c[2].get("text", "") for c in log if c[0] == "label")


def test_generates_without_torch(extension_zip, tmp_path):
    """A fresh Blender process where torch cannot be imported: the extension registers and generates (ORT)."""
    script = textwrap.dedent(
        f"""
        import os, sys
        sys.modules["torch"] = None  # `import torch` raises ImportError
        os.environ["BLENDER_USER_RESOURCES"] = {str(tmp_path / "user")!r}
        import bpy, importlib
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.extensions.package_install_files(filepath={str(extension_zip)!r}, repo="user_default",
                                                 enable_on_install=True)
        pkg = importlib.import_module("bl_ext.user_default.sdvae")
        assert bpy.ops.sdvae.add_face(subdivision_level=0) == {{"FINISHED"}}
        assert bpy.ops.sdvae.generate(source="PRIOR", seed=2) == {{"FINISHED"}}
        ob = bpy.context.active_object
        m = pkg.bridge.face_object.read_map(ob.sdvae.image)
        assert abs(m).max() > 1e-3
        rt = pkg.bridge.live.runtime("default")
        print("BACKEND", rt.backend, "TORCH" if "torch" in sys.modules and sys.modules["torch"] else "NOTORCH")
        """
    )
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "BACKEND onnxruntime NOTORCH" in out.stdout


def test_animation_render_sees_each_frames_map(clean_scene, addon, rt, tmp_path):
    """render(animation=True): the map in the image when each frame renders is that frame's exact map."""
    ob = make_face(addon)
    z = addon.bridge.live.identity_code(ob)
    importlib.import_module(addon.__name__ + ".bridge.rig").set_keyframes(ob, "sdvae.age_years", [1, 3], [22.0, 66.0])
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 3
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.render.resolution_x = scene.render.resolution_y = 8
    scene.render.filepath = str(tmp_path / "r_")
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    seen = {}

    def grab(scn, *_):
        seen[scn.frame_current] = image_map(addon, ob).copy()

    bpy.app.handlers.render_post.append(grab)
    try:
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.render_post.remove(grab)
    assert sorted(seen) == [1, 2, 3]
    for f, age in ((1, 22.0), (2, 44.0), (3, 66.0)):
        assert np.abs(seen[f] - rt.generate(z, code_of(rt), age)).max() < 1e-5


def test_control_rig_takes_over_existing_keyframes_and_predicts(clean_scene, addon, rt):
    ob = make_face(addon)
    live = addon.bridge.live
    z = live.identity_code(ob)
    ob.sdvae.age_years = 24.0
    ob.sdvae.keyframe_insert("age_years", frame=1)
    ob.sdvae.age_years = 64.0
    ob.sdvae.keyframe_insert("age_years", frame=11)
    assert bpy.ops.sdvae.add_control_rig() == {"FINISHED"}
    ctrl = ob.sdvae.controller
    rig = importlib.import_module(addon.__name__ + ".bridge.rig")
    assert '["age"]' in {fc.data_path for fc in rig.fcurves_of(ctrl)}  # the animation moved to the controller
    scene = bpy.context.scene
    writes = live.STATS["writes"]
    scene.frame_set(11)
    assert np.abs(image_map(addon, ob) - rt.generate(z, code_of(rt), 64.0)).max() < 1e-5
    assert live.STATS["writes"] == writes + 1  # predicted in frame_change_pre: one write, one evaluation
    # A duplicated face gets its own image instead of overwriting the original's.
    dup = ob.copy()
    scene.collection.objects.link(dup)
    live.set_identity_code(dup, rt.sample(11))
    live.refresh(dup, force=True)
    assert dup.sdvae.image != ob.sdvae.image
    assert np.abs(image_map(addon, ob) - rt.generate(z, code_of(rt), 64.0)).max() < 1e-5
