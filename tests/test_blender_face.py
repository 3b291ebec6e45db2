"""The face object in Blender (the installed extension zip): Displace reads the map in mm, along normals, skin only."""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")


def evaluated(ob):
    dg = bpy.context.evaluated_depsgraph_get()
    oe = ob.evaluated_get(dg)
    me = oe.to_mesh()
    n = len(me.vertices)
    co = np.empty(n * 3, np.float32)
    me.vertices.foreach_get("co", co)
    nor = np.empty(n * 3, np.float32)
    me.vertices.foreach_get("normal", nor)
    uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers["UVMap"].data.foreach_get("uv", uv)
    cv = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", cv)
    group = ob.vertex_groups["SDVAE_skin"].index
    weight = np.array([next((g.weight for g in v.groups if g.group == group), 0.0) for v in me.vertices], np.float32)
    oe.to_mesh_clear()
    # Displace's per-vertex UV: the first corner that uses the vertex.
    vuv = np.full((n, 2), np.nan, np.float32)
    vuv[cv[::-1]] = uv.reshape(-1, 2)[::-1]
    return co.reshape(-1, 3), nor.reshape(-1, 3), vuv, weight


def add_face(level):
    assert bpy.ops.sdvae.add_face(subdivision_level=level) == {"FINISHED"}
    return bpy.context.active_object


def test_face_object_structure(clean_scene, ict_model):
    ob = add_face(1)
    me = ob.data
    assert len(me.vertices) == 26719 and len(me.polygons) == 26384
    keys = me.shape_keys.key_blocks
    assert [k.name for k in keys][1:] == list(ict_model.expression_names)
    assert all(k.value == 0.0 for k in keys[1:])
    sub, disp = ob.modifiers
    assert (sub.type, sub.levels, disp.type) == ("SUBSURF", 1, "DISPLACE")
    assert disp.texture.image == ob.sdvae.image and disp.texture_coords == "UV" and disp.mid_level == 0.0
    assert disp.texture.use_alpha is False and disp.vertex_group == "SDVAE_skin"
    assert disp.strength == pytest.approx(0.001)  # 1 mm map value -> 1 mm in a metre scene
    img = ob.sdvae.image
    assert img.is_float and img.colorspace_settings.name == "Non-Color" and tuple(img.size) == (256, 256)
    group = ob.vertex_groups["SDVAE_skin"].index
    in_group = np.array([any(g.group == group for g in v.groups) for v in me.vertices])
    assert in_group.sum() == len(ict_model.skin_vertices) == 11248
    assert in_group[ict_model.skin_vertices].all()


@pytest.mark.parametrize("level", [0, 1])
def test_bump_moves_skin_along_normals_only(clean_scene, addon, level):
    from sdvae_addon.detail.compose import sample_map
    from sdvae_addon.detail.patterns import gaussian_bump

    ob = add_face(level)
    base, normals, uv, weight = evaluated(ob)
    bump = gaussian_bump(256, (0.5, 0.62), 0.04, 0.3)  # 0.3 mm on the nose bridge
    addon.bridge.face_object.write_map(ob.sdvae.image, bump)
    moved = evaluated(ob)[0]
    d_m = moved - base
    expect_mm = sample_map(bump, uv) * weight  # (V',) mm: 0 outside the unit tile and off the skin
    along = (d_m * normals).sum(1) * 1000.0  # mm along the normal
    skin = expect_mm > 0.01
    assert skin.sum() > 100
    rel = np.abs(along[skin] - expect_mm[skin]) / 0.3
    assert rel.max() < 1e-3, rel.max()
    assert abs(np.linalg.norm(d_m[skin], axis=1) * 1000.0 - np.abs(along[skin])).max() < 1e-4  # purely normal
    assert expect_mm.max() > 0.25  # vertices near the bump's centre see nearly its 0.3 mm
    # The first V' vertices of a subdivided mesh are the coarse ones, in order (Blender keeps them first).
    from sdvae_addon.facemodel.ict import PARTS

    for part in ("eyeball_left", "eyeball_right", "teeth", "gums_and_tongue", "eyelashes_left"):
        lo, hi = PARTS[part]
        assert np.abs(d_m[lo : hi + 1]).max() == 0.0, part


def test_core_composition_matches_blender_level0(clean_scene, addon, ict_model):
    from sdvae_addon.detail.compose import compose_detail
    from sdvae_addon.detail.patterns import uv_grid

    ob = add_face(0)
    pattern = uv_grid(256)
    addon.bridge.face_object.write_map(ob.sdvae.image, pattern)
    blender = evaluated(ob)[0]
    core = compose_detail(ict_model.vertices(), ict_model.topology, pattern, ict_model.skin_mask())
    core_m = addon.bridge.units.cm_to_blender(core.vertices_cm)
    base_m = addon.bridge.units.cm_to_blender(ict_model.vertices())
    moved = np.linalg.norm(blender - base_m, axis=1) > 1e-5
    assert moved.sum() > 2000
    err_mm = np.abs(core_m - blender).max() * 1000
    assert err_mm < 1e-4, err_mm


def test_core_composition_matches_blender_level1(clean_scene, addon, ict_model):
    from sdvae_addon.detail.compose import compose_detail
    from sdvae_addon.detail.patterns import uv_grid
    from sdvae_addon.detail.subdivide import subdivide

    ob = add_face(1)
    pattern = uv_grid(256)
    addon.bridge.face_object.write_map(ob.sdvae.image, pattern)
    blender = evaluated(ob)[0]
    sub = subdivide(ict_model.topology, ict_model.num_vertices, 1)
    core = compose_detail(ict_model.vertices(), ict_model.topology, pattern, ict_model.skin_mask(), subdivision=sub)
    core_m = addon.bridge.units.cm_to_blender(core.vertices_cm)
    assert core_m.shape == blender.shape == (106117, 3)
    if bpy.app.version < (5, 0, 0):
        # Blender 4.5 numbers the subdivided vertices in another order (same surface): the distance from each
        # vertex of either mesh to the nearest vertex of the other (the symmetric Hausdorff distance).
        from scipy.spatial import cKDTree

        err_mm = max(cKDTree(core_m).query(blender)[0].max(), cKDTree(blender).query(core_m)[0].max()) * 1000
    else:
        err_mm = np.abs(core_m - blender).max() * 1000
    print(f"level-1 core vs Blender: {err_mm:.2e} mm")
    assert err_mm < 1e-3, err_mm


def test_map_survives_save_and_reload(clean_scene, addon, tmp_path):
    from sdvae_addon.detail.patterns import gaussian_bump

    ob = add_face(0)
    bump = gaussian_bump(256, (0.3, 0.6), 0.05, 0.3)
    addon.bridge.face_object.write_map(ob.sdvae.image, bump)
    path = tmp_path / "face.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    ob = bpy.data.objects["SDVAE Face"]
    assert ob.sdvae.is_face and ob.sdvae.image is not None
    back = addon.bridge.face_object.read_map(ob.sdvae.image)
    np.testing.assert_array_equal(back, bump)


def test_add_face_failure_leaves_scene_unchanged(clean_scene, addon, monkeypatch, tmp_path):
    addon.bridge.assets.clear()
    monkeypatch.setenv("SDVAE_ICT_FACEKIT", str(tmp_path / "missing"))
    before = {c: len(getattr(bpy.data, c)) for c in ("objects", "meshes", "images", "textures", "materials")}
    with pytest.raises(RuntimeError, match="ICT-FaceKit not found"):
        bpy.ops.sdvae.add_face()  # the operator reports the error; bpy.ops turns an ERROR report into RuntimeError
    after = {c: len(getattr(bpy.data, c)) for c in before}
    assert after == before
    monkeypatch.undo()
    addon.bridge.assets.clear()


def test_test_pattern_operator_and_poll(clean_scene):
    assert not bpy.ops.sdvae.test_pattern.poll()
    ob = add_face(0)
    assert bpy.ops.sdvae.test_pattern(pattern="bump") == {"FINISHED"}
    px = np.empty(256 * 256 * 4, np.float32)
    ob.sdvae.image.pixels.foreach_get(px)
    from sdvae_addon.detail.patterns import gaussian_bump

    np.testing.assert_allclose(px.reshape(256, 256, 4)[..., 0], gaussian_bump(256, (0.5, 0.5), 0.02, 0.3), atol=1e-7)


def test_registered_in_add_menu_and_sidebar(addon):
    funcs = bpy.types.VIEW3D_MT_mesh_add._dyn_ui_initialize()
    assert addon.panels.menu_func_add_mesh in funcs
    panel = bpy.types.VIEW3D_PT_sdvae_face
    assert (panel.bl_space_type, panel.bl_region_type, panel.bl_category) == ("VIEW_3D", "UI", "SDVAE")


def test_disable_and_enable_again(addon):
    import addon_utils

    addon_utils.disable("bl_ext.user_default.sdvae")
    assert not hasattr(bpy.ops.sdvae, "add_face") or not hasattr(bpy.types.Object, "sdvae")
    addon_utils.enable("bl_ext.user_default.sdvae", default_set=True)
    assert hasattr(bpy.types.Object, "sdvae") and bpy.ops.sdvae.add_face.poll()


def test_get_face_model_from_archive_and_offline(addon, tmp_path, monkeypatch):
    from conftest import ICT_ARCHIVE

    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    assert not bpy.app.online_access
    with pytest.raises(RuntimeError, match="Online access is off"):
        bpy.ops.sdvae.get_face_model(download=True)
    assert bpy.ops.sdvae.get_face_model(filepath=str(ICT_ARCHIVE)) == {"FINISHED"}
    assert (tmp_path / "cache" / "ict-facekit" / "FaceXModel" / "generic_neutral_mesh.obj").is_file()
    monkeypatch.delenv("SDVAE_ICT_FACEKIT")
    assert addon.bridge.assets.face_model_status() == ""  # found in the user cache now


class _Recorder:
    """A stand-in for bpy's UILayout that records what draw() asks for (panels cannot draw headless)."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.log.append((name, args, kwargs))
            return _Recorder(self.log)

        return call


def test_sidebar_panel_draws(clean_scene, monkeypatch, tmp_path):
    panel = bpy.types.VIEW3D_PT_sdvae_face
    log = []
    panel.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    assert ("operator", ("sdvae.add_face",), {"icon": "USER"}) in log
    assert any(c[0] == "label" and "Select an SDVAE face" in c[2].get("text", "") for c in log)
    add_face(0)
    log.clear()
    panel.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    props = [c[1][1] for c in log if c[0] == "prop"]
    assert {"subdivision_level", "detail_strength", "image"} <= set(props)
    monkeypatch.setenv("SDVAE_ICT_FACEKIT", str(tmp_path / "missing"))
    log.clear()
    panel.draw(type("P", (), {"layout": _Recorder(log)})(), bpy.context)
    assert any(c[0] == "operator" and c[1] == ("sdvae.get_face_model",) for c in log)
