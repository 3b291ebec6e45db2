"""The core's bilinear sampling equals Blender's Displace image sampling, CLIP and REPEAT, borders included."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.detail.compose import sample_map

bpy = pytest.importorskip("bpy")


@pytest.mark.parametrize("extension", ["CLIP", "REPEAT"])
def test_displace_sampling_matches_core(extension):
    rng = np.random.default_rng(0)
    n = 300
    uvs = rng.uniform(-0.01, 1.01, (n, 2)).astype(np.float32)
    uvs[:40, 0] = rng.uniform(0, 0.004, 40)  # inside the half-texel border bands
    uvs[40:80, 0] = rng.uniform(0.996, 1, 40)
    verts, faces, corner_uv = [], [], []
    for i, uv in enumerate(uvs):  # one tiny flat triangle per sample, all three corners at the same UV
        b = len(verts)
        verts += [(i, 0, 0), (i + 0.5, 0, 0), (i, 0.5, 0)]
        faces.append((b, b + 1, b + 2))
        corner_uv += [uv] * 3
    me = bpy.data.meshes.new("sampling")
    me.from_pydata(verts, [], faces)
    me.uv_layers.new(name="UVMap").data.foreach_set("uv", np.array(corner_uv, np.float32).ravel())
    ob = bpy.data.objects.new("sampling", me)
    bpy.context.scene.collection.objects.link(ob)
    h = w = 16
    m = rng.normal(size=(h, w)).astype(np.float32)
    img = bpy.data.images.new("sampling", w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    px = np.ones((h, w, 4), np.float32)
    px[..., :3] = m[..., None]
    img.pixels.foreach_set(px.ravel())
    tex = bpy.data.textures.new("sampling", "IMAGE")
    tex.image, tex.use_alpha, tex.extension = img, False, extension
    mod = ob.modifiers.new("D", "DISPLACE")
    mod.texture, mod.texture_coords, mod.uv_layer, mod.mid_level, mod.strength = tex, "UV", "UVMap", 0.0, 1.0
    try:
        dg = bpy.context.evaluated_depsgraph_get()
        oe = ob.evaluated_get(dg)
        em = oe.to_mesh()
        co = np.empty(len(em.vertices) * 3, np.float32)
        em.vertices.foreach_get("co", co)
        oe.to_mesh_clear()
        blender = co.reshape(-1, 3)[0::3, 2]  # flat triangles: the normal is +z
        core = sample_map(m, uvs, extension)
        np.testing.assert_allclose(core, blender, atol=2e-6)
        assert np.abs(blender[:80]).max() > 0.05  # the border band reads real values, not zeros
    finally:
        for coll, block in (
            (bpy.data.objects, ob),
            (bpy.data.meshes, me),
            (bpy.data.textures, tex),
            (bpy.data.images, img),
        ):
            coll.remove(block)
