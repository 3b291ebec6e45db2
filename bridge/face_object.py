"""Build the SDVAE face object (mesh, UVs, shape keys, skin group, Subsurf + Displace, detail image) and feed maps."""

from __future__ import annotations

import bpy
import numpy as np

from ..sdvae_addon.detail.subdivide import SUBSURF_SETTINGS, mesh_edges
from ..sdvae_addon.errors import ShapeError
from . import units

UV_LAYER = "UVMap"
SKIN_GROUP = "SDVAE_skin"
SUBSURF_NAME = "SDVAE Subdivision"
DISPLACE_NAME = "SDVAE Detail"
BASIS_KEY = "Basis"


# Simple preview materials by the model's material groups (ICT's `usemtl` names).
_MATERIALS = {
    "skin": ((0.62, 0.42, 0.34, 1.0), 0.5),
    "sclera": ((0.85, 0.83, 0.80, 1.0), 0.1),
    "iris": ((0.20, 0.12, 0.07, 1.0), 0.1),
    "teeth": ((0.85, 0.82, 0.72, 1.0), 0.3),
    "gums": ((0.55, 0.20, 0.20, 1.0), 0.4),
    "lashes": ((0.05, 0.04, 0.03, 1.0), 0.6),
    "overlay": ((1.0, 1.0, 1.0, 0.0), 0.1),  # eye occlusion, lacrimal fluid, eye blend: invisible in the preview
}
_GROUP_TO_MATERIAL = {
    "M_Face": "skin",
    "M_BackHead": "skin",
    "M_GumsTongue": "gums",
    "M_Teeth": "teeth",
    "M_ScleraLeft": "sclera",
    "M_ScleraRight": "sclera",
    "M_IrisLeft": "iris",
    "M_IrisRight": "iris",
    "M_LacrimalFluid": "overlay",
    "M_EyeBlend": "overlay",
    "M_EyeOcclusion": "overlay",
    "M_EyeLashes": "lashes",
}


def scale_length(scene) -> float:
    return float(scene.unit_settings.scale_length) or 1.0


def build_mesh(name: str, model, identity=None, scene=None) -> bpy.types.Mesh:
    """A mesh of the face model in scene units, with its UV map and one shape key per expression."""
    scene = scene or bpy.context.scene
    sl = scale_length(scene)
    topo = model.topology
    base_cm = model.vertices(identity)
    me = bpy.data.meshes.new(name)
    # Edges in the core's order: Blender's subdivided vertex order follows the edge order, and an order Blender
    # computes itself depends on its thread count.
    edges = mesh_edges(topo)
    me.vertices.add(model.num_vertices)
    me.edges.add(len(edges))
    me.loops.add(len(topo.corner_verts))
    me.polygons.add(topo.num_polygons)
    me.vertices.foreach_set("co", units.cm_to_blender(base_cm, sl).ravel())
    me.edges.foreach_set("vertices", edges.astype(np.int32).ravel())
    me.loops.foreach_set("vertex_index", topo.corner_verts.astype(np.int32))
    me.polygons.foreach_set("loop_start", topo.poly_offsets[:-1].astype(np.int32))
    uv = me.uv_layers.new(name=UV_LAYER)
    uv.data.foreach_set("uv", topo.uvs[topo.corner_uvs].astype(np.float32).ravel())
    me.update(calc_edges=True)
    if me.validate(verbose=False):
        raise ShapeError(f"the face model {model.name} produced an invalid mesh (Blender had to correct it)")
    me.shade_smooth()
    return me


def add_shape_keys(ob, model, identity=None) -> None:
    """Basis + one shape key per expression; the key values are the expression code the detail model reads."""
    sl = scale_length(bpy.context.scene)
    base_cm = model.vertices(identity)
    ob.shape_key_add(name=BASIS_KEY, from_mix=False)
    eye = np.eye(model.num_expressions, dtype=np.float32)
    for k, name in enumerate(model.expression_names):
        kb = ob.shape_key_add(name=name, from_mix=False)
        co = units.cm_to_blender(model.vertices(identity, eye[k]), sl)
        kb.points.foreach_set("co", co.ravel())
        kb.slider_min, kb.slider_max = 0.0, 1.0
        kb.value = 0.0  # new keys start at 1.0 in bpy 5.0; the neutral face has every coefficient at 0
    ob.data.shape_keys.use_relative = True
    del base_cm


def expression_code(ob, model) -> np.ndarray:
    """(E,) the expression code read from the object's shape-key values, in the model's expression order."""
    keys = ob.data.shape_keys
    code = np.zeros(model.num_expressions, dtype=np.float32)
    if keys is None:
        return code
    blocks = keys.key_blocks
    for k, name in enumerate(model.expression_names):
        kb = blocks.get(name)
        if kb is not None:
            code[k] = kb.value
    return code


def assign_materials(ob, model) -> None:
    mats = {}
    for key, (color, rough) in _MATERIALS.items():
        name = f"SDVAE {key}"
        mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
        if mat.node_tree is None:  # Blender 5 materials come with nodes; use_nodes goes away in 6.0
            mat.use_nodes = True
        bsdf = mat.node_tree.nodes.get("Principled BSDF")
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = color
            bsdf.inputs["Roughness"].default_value = rough
            bsdf.inputs["Alpha"].default_value = color[3]
        mats[key] = mat
    order = list(mats)
    for key in order:
        ob.data.materials.append(mats[key])
    groups = model.meta.get("groups")
    poly_groups = model.meta.get("poly_groups")
    if groups is None or poly_groups is None:
        return
    lut = np.array([order.index(_GROUP_TO_MATERIAL.get(g, "skin")) for g in groups] + [0], dtype=np.int32)
    index = lut[poly_groups]
    index[_cornea_polygons(model)] = order.index("overlay")
    ob.data.polygons.foreach_set("material_index", index)


def _cornea_polygons(model) -> np.ndarray:
    """Sclera polygons in front of the iris: ICT's sclera mesh is a closed ball, so its front hides the iris."""
    groups, poly_groups = model.meta["groups"], model.meta["poly_groups"]
    topo = model.topology
    centroids = np.add.reduceat(model.neutral_cm[topo.corner_verts], topo.poly_offsets[:-1], axis=0)
    centroids /= topo.polygon_sizes[:, None]
    out = np.zeros(len(poly_groups), dtype=bool)
    for sclera, iris in (("M_ScleraLeft", "M_IrisLeft"), ("M_ScleraRight", "M_IrisRight")):
        if sclera not in groups or iris not in groups:
            continue
        iris_c = centroids[poly_groups == groups.index(iris)]
        centre = iris_c.mean(0)
        radius = 0.85 * np.percentile(np.linalg.norm(iris_c[:, :2] - centre[:2], axis=1), 95)
        is_sclera = poly_groups == groups.index(sclera)
        near_axis = np.linalg.norm(centroids[:, :2] - centre[:2], axis=1) < radius
        out |= is_sclera & near_axis & (centroids[:, 2] > centre[2])  # +Z is out of the face
    return out


def new_detail_image(name: str, size: int) -> bpy.types.Image:
    """A float, Non-Color, packed image holding a map in mm (R = G = B = mm, alpha 1)."""
    img = bpy.data.images.new(name, size, size, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    write_map(img, np.zeros((size, size), np.float32))
    return img


def write_map(img: bpy.types.Image, map_mm: np.ndarray, pack: bool = True) -> None:
    """Write a (H, W) map in mm (row 0 = v 0) into a detail image and tag it so the Displace modifier re-reads it.

    `pack=False` for live updates: packing encodes an EXR each time; the save_pre handler packs before saving."""
    map_mm = np.asarray(map_mm, dtype=np.float32)
    h, w = img.size[1], img.size[0]
    if map_mm.shape != (h, w):
        if img.packed_file is not None or img.source == "GENERATED":
            img.scale(map_mm.shape[1], map_mm.shape[0])
            h, w = map_mm.shape
        else:
            raise ShapeError(f"map is {map_mm.shape}, image {img.name!r} is {(h, w)}")
    if not np.isfinite(map_mm).all():
        raise ShapeError("the detail map contains NaN or infinity; nothing was written")
    rgba = np.empty((h, w, 4), dtype=np.float32)
    rgba[..., :3] = map_mm[..., None]
    rgba[..., 3] = 1.0
    img.pixels.foreach_set(rgba.ravel())
    if pack:
        img.pack()  # float images pack as OpenEXR; pixels edited after pack() are not saved
    img.update_tag()


def read_map(img: bpy.types.Image) -> np.ndarray:
    """(H, W) float32 map in mm from a detail image (the mean of RGB, as the Displace modifier reads it)."""
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[..., :3].astype(np.float64).mean(-1).astype(np.float32)


def add_detail_modifiers(ob, img, level: int, strength: float = 1.0) -> None:
    """Subdivision Surface then Displace (IMAGE texture on UVs, mid level 0, no alpha, skin group, mm -> scene)."""
    sub = ob.modifiers.new(SUBSURF_NAME, "SUBSURF")
    sub.levels = sub.render_levels = level
    for k, v in SUBSURF_SETTINGS.items():
        setattr(sub, k, v)
    _add_displace(ob, img)
    set_strength(ob, strength)


def restore_displace(ob, strength: float = 1.0):
    """Re-add a deleted Displace modifier reading the face's detail image, right after its Subdivision Surface;
    returns the new modifier, or None when the face has one (or has no detail image to read)."""
    img = ob.sdvae.image
    if ob.modifiers.get(DISPLACE_NAME) is not None or img is None:
        return None
    mod = _add_displace(ob, img)
    sub = ob.modifiers.find(SUBSURF_NAME)
    if sub >= 0:
        ob.modifiers.move(len(ob.modifiers) - 1, sub + 1)
    set_strength(ob, strength)
    return mod


def _add_displace(ob, img):
    tex = bpy.data.textures.new(f"{img.name} texture", "IMAGE")
    tex.image = img
    tex.extension = "CLIP"  # other UV tiles (head back, teeth, lashes) read 0
    tex.use_alpha = False
    tex.use_interpolation = True
    tex.filter_size = 1.0
    mod = ob.modifiers.new(DISPLACE_NAME, "DISPLACE")
    mod.texture = tex
    mod.texture_coords = "UV"
    mod.uv_layer = UV_LAYER
    mod.direction = "NORMAL"
    mod.mid_level = 0.0
    mod.vertex_group = SKIN_GROUP
    return mod


def set_strength(ob, strength: float) -> None:
    mod = ob.modifiers.get(DISPLACE_NAME)
    if mod is not None:
        mod.strength = strength * units.displace_strength_per_mm(scale_length(bpy.context.scene))


def set_subdivision(ob, level: int) -> None:
    sub = ob.modifiers.get(SUBSURF_NAME)
    if sub is not None:
        sub.levels = sub.render_levels = level


def build_face_object(
    context, model, name: str = "SDVAE Face", level: int = 1, map_size: int = 256, identity=None
) -> bpy.types.Object:
    """Create and link the face object; everything is created first and linked last, so a failure adds nothing."""
    created: list = []  # (collection, datablock) to remove if anything fails
    try:
        me = build_mesh(name, model, identity, context.scene)
        created.append((bpy.data.meshes, me))
        ob = bpy.data.objects.new(name, me)
        created.append((bpy.data.objects, ob))
        add_shape_keys(ob, model, identity)
        vg = ob.vertex_groups.new(name=SKIN_GROUP)
        vg.add(model.skin_vertices.tolist(), 1.0, "REPLACE")
        assign_materials(ob, model)
        img = new_detail_image(f"{name} detail", map_size)
        created.append((bpy.data.images, img))
        add_detail_modifiers(ob, img, level)
        created.append((bpy.data.textures, ob.modifiers[DISPLACE_NAME].texture))
    except BaseException:
        for coll, block in reversed(created):
            coll.remove(block)
        raise
    props = ob.sdvae
    props.is_face = True
    props.model_id = model.name
    props.image = img
    props.subdivision_level = level
    context.collection.objects.link(ob)
    for o in context.view_layer.objects.selected:
        o.select_set(False)
    ob.select_set(True)
    context.view_layer.objects.active = ob
    return ob


def detail_image(ob) -> bpy.types.Image | None:
    """The object's detail image (the one its Displace texture reads)."""
    img = getattr(ob.sdvae, "image", None)
    if img is not None:
        return img
    mod = ob.modifiers.get(DISPLACE_NAME)
    return mod.texture.image if mod is not None and mod.texture is not None else None
