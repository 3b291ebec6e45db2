"""Render a synthetic photo of a detailed face with Blender Cycles (`eval-fit image`'s independent renderer).

    python scripts/render_photo.py SCENE.npz OUT.png          (the bpy module)
    blender -b --python scripts/render_photo.py -- SCENE.npz OUT.png

SCENE.npz (written by sdvae_addon.fit.evaluate_image): the coarse face in camera space (cm; 1 Blender unit = 1 cm),
its polygons and UVs, skin weights, the detail map (mm), a linear albedo texture of the unit UV tile, the camera
(focal_px, width, height) and the light (sun direction towards the light, sun strength, sun angle, world colour),
samples. Blender's own Subdivision Surface (level 2) and Displace modifiers apply the map along the normals; a
Diffuse BSDF with the albedo texture, a sun with soft shadows and a uniform world light it. Output: an 8-bit sRGB
PNG (view transform Standard).
"""

from __future__ import annotations

import json
import sys

import numpy as np


def _args() -> list[str]:
    return sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]


def _image(bpy, name: str, pixels: np.ndarray, colorspace: str):
    h, w = pixels.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = colorspace
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = pixels if pixels.ndim == 3 else pixels[..., None]
    img.pixels.foreach_set(np.ascontiguousarray(rgba, np.float32).ravel())
    img.pack()
    return img


def main() -> int:
    scene_file, out_png = _args()[:2]
    d = np.load(scene_file, allow_pickle=False)
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    verts = d["vertices_cm"].astype(np.float64)
    cv, off = d["corner_verts"].astype(np.int64), d["poly_offsets"].astype(np.int64)
    keep = ~d["hidden_polygons"] if "hidden_polygons" in d else np.ones(len(off) - 1, bool)
    corner_keep = np.repeat(keep, np.diff(off))
    polys = [cv[a:b].tolist() for a, b, k in zip(off[:-1], off[1:], keep, strict=True) if k]
    off = np.concatenate([[0], np.cumsum(np.diff(off)[keep])])
    mesh = bpy.data.meshes.new("face")
    mesh.from_pydata(verts.tolist(), [], polys)
    uv = mesh.uv_layers.new(name="UVMap")
    corner_uv = d["uvs"][d["corner_uvs"]][corner_keep]
    uv.data.foreach_set("uv", corner_uv.astype(np.float32).ravel())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(polys), bool))
    # polygons whose UVs leave the unit tile (eyes, teeth, mouth socket) get a plain material, the eyeballs and
    # lashes (where the scene gives their colours) one that reads the vertex colours
    outside = (corner_uv < 0).any(1) | (corner_uv > 1).any(1)
    material = (np.add.reduceat(outside.astype(np.int64), off[:-1]) > 0).astype(np.int32)
    if "vertex_rgb" in d:
        material[d["eye_polygons"][keep]] = 2
        colours = mesh.color_attributes.new("eyes", "FLOAT_COLOR", "POINT")
        rgba = np.ones((len(verts), 4), np.float32)
        rgba[:, :3] = d["vertex_rgb"]
        colours.data.foreach_set("color", rgba.ravel())
    mesh.polygons.foreach_set("material_index", material)
    ob = bpy.data.objects.new("face", mesh)
    scene.collection.objects.link(ob)
    group = ob.vertex_groups.new(name="skin")
    w = d["skin_weights"]
    for value in np.unique(w):
        if value > 0:
            group.add(np.flatnonzero(w == value).tolist(), float(value), "REPLACE")
    sub = ob.modifiers.new("Subsurf", "SUBSURF")
    sub.levels = sub.render_levels = int(d["levels"])
    tex = bpy.data.textures.new("detail", "IMAGE")
    tex.image = _image(bpy, "detail", d["map_mm"].astype(np.float32), "Non-Color")
    tex.extension = "CLIP"
    tex.use_alpha = False
    disp = ob.modifiers.new("Displace", "DISPLACE")
    disp.texture, disp.texture_coords, disp.uv_layer = tex, "UV", "UVMap"
    disp.mid_level, disp.strength, disp.direction, disp.vertex_group = 0.0, 0.1, "NORMAL", "skin"  # mm -> cm

    skin = bpy.data.materials.new("skin")
    skin.use_nodes = True
    nt = skin.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    teximg = nt.nodes.new("ShaderNodeTexImage")
    teximg.image = _image(bpy, "albedo", d["albedo"].astype(np.float32), "Linear Rec.709")
    teximg.extension = "EXTEND"
    nt.links.new(teximg.outputs["Color"], bsdf.inputs["Color"])
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    plain = bpy.data.materials.new("eyes_mouth")
    plain.diffuse_color = (0.35, 0.3, 0.28, 1.0)
    plain.use_nodes = True
    plain.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.35, 0.3, 0.28, 1.0)
    mesh.materials.append(skin)
    mesh.materials.append(plain)
    eyes = bpy.data.materials.new("eyes")
    eyes.use_nodes = True
    en = eyes.node_tree
    attr = en.nodes.new("ShaderNodeVertexColor")
    attr.layer_name = "eyes"
    principled = en.nodes["Principled BSDF"]
    principled.inputs["Roughness"].default_value = 0.15  # a wet eye: a highlight, as in photos
    en.links.new(attr.outputs["Color"], principled.inputs["Base Color"])
    mesh.materials.append(eyes)

    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = float(d["sun_strength"])
    sun_data.angle = float(np.radians(d["sun_angle_deg"]))
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    towards = d["sun_direction"] / np.linalg.norm(d["sun_direction"])  # the sun shines along -towards
    sun.rotation_mode = "QUATERNION"
    from mathutils import Vector

    sun.rotation_quaternion = Vector(towards.tolist()).to_track_quat("Z", "Y")
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*d["world_rgb"].tolist(), 1.0)
    scene.world = world

    cam_data = bpy.data.cameras.new("camera")
    width, height = int(d["width"]), int(d["height"])
    cam_data.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    cam_data.sensor_width = cam_data.sensor_height = 36.0
    cam_data.lens = float(d["focal_px"]) * 36.0 / max(width, height)
    cam_data.clip_start, cam_data.clip_end = 1.0, 10000.0
    cam = bpy.data.objects.new("camera", cam_data)  # at the origin looking along -z, y up: the fit's camera
    scene.collection.objects.link(cam)
    scene.camera = cam

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(d["samples"])
    scene.cycles.use_denoising = False
    scene.cycles.seed = int(d["seed"])
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.render.filepath = out_png
    bpy.ops.render.render(write_still=True)
    print(json.dumps({"written": out_png}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
