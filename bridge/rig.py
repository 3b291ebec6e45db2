"""Animation plumbing: the control rig (an empty whose custom properties drive age and every shape key), bulk
keyframes through the channel-bag API (Blender 4.5 and 5.0: `anim.channelbag`), and the wrinkle-map node group
with its drivers.

Drivers use simple expressions only (`var`, `max(a, b)`, arithmetic), which Blender evaluates without Python, so
files render on farms with script auto-run off, and with or without the add-on installed.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..sdvae_addon.errors import ShapeError
from ..sdvae_addon.model import AGE_LIMITS_YEARS
from . import anim, face_object, units

AGE_PROP = "age"
RIG_SUFFIX = " Controls"


# --- keyframes --------------------------------------------------------------------------------------------------


def fcurve_for(idb, data_path: str, index: int = 0, frame: float = 1.0):
    """The F-curve animating `data_path` on `idb`, created (with its action and slot) if needed."""
    ad = idb.animation_data
    if ad is None or ad.action is None:
        idb.keyframe_insert(data_path, frame=frame)  # creates the action, its slot and channel bag
    bag = anim.channelbag(idb, ensure=True)
    fc = bag.fcurves.find(data_path, index=index)
    if fc is None:
        fc = bag.fcurves.new(data_path, index=index)
    return fc


def set_keyframes(idb, data_path: str, frames, values, index: int = 0, interpolation: str = "LINEAR"):
    """Replace the keys of one F-curve with (frames, values) in one go (foreach_set: ~0.2 ms for 100 keys)."""
    frames = np.asarray(frames, np.float32)
    values = np.asarray(values, np.float32)
    if frames.shape != values.shape or frames.ndim != 1 or len(frames) == 0:
        raise ShapeError(f"frames and values must be equal-length 1-D arrays, got {frames.shape} and {values.shape}")
    fc = fcurve_for(idb, data_path, index, float(frames[0]))
    fc.keyframe_points.clear()
    fc.keyframe_points.add(len(frames))
    fc.keyframe_points.foreach_set("co", np.stack([frames, values], 1).ravel())
    interp = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[interpolation].value
    fc.keyframe_points.foreach_set("interpolation", np.full(len(frames), interp, np.int32))
    fc.update()
    return fc


def fcurves_of(idb):
    bag = anim.channelbag(idb)
    return list(bag.fcurves) if bag is not None else []


# --- control rig ------------------------------------------------------------------------------------------------


def _add_driver(idb, data_path: str, variables, expression: str = "var"):
    """A scripted driver on idb.data_path (replacing any): `variables` are (name, id_type, id, data_path) of
    single-property targets; the value is exactly `expression` (no mapping curve)."""
    idb.driver_remove(data_path)
    fcd = idb.driver_add(data_path)
    _plain(fcd)
    d = fcd.driver
    d.type = "SCRIPTED"
    for name, id_type, target_id, target_path in variables:
        v = d.variables.new()
        v.name = name
        v.type = "SINGLE_PROP"
        v.targets[0].id_type = id_type
        v.targets[0].id = target_id
        v.targets[0].data_path = target_path
    d.expression = expression
    return fcd


def _plain(fcd) -> None:
    """Python's driver_add maps the driver's value through a (0, 0)-(1, 1) curve, which rounds (0.5 -> 0.49999994);
    without keys or modifiers the driven value is the expression's, exactly."""
    for m in list(fcd.modifiers):
        fcd.modifiers.remove(m)
    while len(fcd.keyframe_points):
        fcd.keyframe_points.remove(fcd.keyframe_points[0])


def _take_animation(idb, data_path: str, ctrl, prop: str) -> bool:
    """Move the F-curve animating idb.data_path onto ctrl[prop] (so a driver from ctrl keeps the animation)."""
    bag = anim.channelbag(idb)
    fc = bag.fcurves.find(data_path) if bag is not None else None
    if fc is None or not len(fc.keyframe_points):
        return False
    co = np.empty(2 * len(fc.keyframe_points), np.float32)
    fc.keyframe_points.foreach_get("co", co)
    interp = np.empty(len(fc.keyframe_points), np.int32)
    fc.keyframe_points.foreach_get("interpolation", interp)
    new = fcurve_for(ctrl, f'["{prop}"]', frame=float(co[0]))
    new.keyframe_points.clear()
    new.keyframe_points.add(len(interp))
    new.keyframe_points.foreach_set("co", co)
    new.keyframe_points.foreach_set("interpolation", interp)
    new.update()
    bag.fcurves.remove(fc)
    return True


def expression_names(ob) -> list[str]:
    keys = ob.data.shape_keys
    if keys is None:
        return []
    return [kb.name for kb in keys.key_blocks[1:]]


def add_control_rig(context, ob) -> bpy.types.Object:
    """An empty beside the face with an `age` property and one property per shape key, driving them."""
    names = expression_names(ob)
    if not names:
        raise ShapeError(f"{ob.name} has no expression shape keys to control")
    created = []
    try:
        ctrl = bpy.data.objects.new(ob.name + RIG_SUFFIX, None)
        created.append(ctrl)
        ctrl.empty_display_type = "CIRCLE"
        sl = face_object.scale_length(context.scene)
        ctrl.empty_display_size = 0.05 / sl
        ctrl.location = ob.matrix_world.translation + ob.matrix_world.to_3x3() @ _vec(0.14 / sl, 0.0, 0.0)
        ctrl[AGE_PROP] = float(ob.sdvae.age_years)
        ctrl.id_properties_ui(AGE_PROP).update(
            min=AGE_LIMITS_YEARS[0],
            max=AGE_LIMITS_YEARS[1],
            soft_min=16.0,
            soft_max=68.0,
            description="Apparent age in years (drives the face)",
        )
        blocks = ob.data.shape_keys.key_blocks
        for name in names:
            ctrl[name] = float(blocks[name].value)
            kb = blocks[name]
            ctrl.id_properties_ui(name).update(
                min=kb.slider_min, max=kb.slider_max, soft_min=0.0, soft_max=1.0, description=f"Drives {name}"
            )
        for coll in ob.users_collection[:1] or [context.collection]:
            coll.objects.link(ctrl)
        key = ob.data.shape_keys
        # Existing keyframes move onto the controller, so the drivers do not silently override them.
        for name in names:
            _take_animation(key, f'key_blocks["{name}"].value', ctrl, name)
            _add_driver(key, f'key_blocks["{name}"].value', [("var", "OBJECT", ctrl, f'["{name}"]')])
        _take_animation(ob, "sdvae.age_years", ctrl, AGE_PROP)
        _add_driver(ob, "sdvae.age_years", [("var", "OBJECT", ctrl, f'["{AGE_PROP}"]')])
    except BaseException:
        for block in created:
            bpy.data.objects.remove(block)
        raise
    ob.sdvae.controller = ctrl
    return ctrl


def _vec(x, y, z):
    from mathutils import Vector

    return Vector((x, y, z))


# --- wrinkle-map node group -------------------------------------------------------------------------------------

WRINKLE_OUTPUT = "Height (mm)"


def _float_image(name: str, m: np.ndarray) -> bpy.types.Image:
    img = bpy.data.images.get(name)
    if img is not None and tuple(img.size) != (m.shape[1], m.shape[0]):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = face_object.new_detail_image(name, m.shape[0])
    face_object.write_map(img, m, pack=True)
    return img


def build_wrinkle_group(name: str, ws) -> bpy.types.ShaderNodeTree:
    """A shader node group: neutral + Σ weight·delta (+ age weight·age delta) sampled on the UV map, in mm."""
    old = bpy.data.node_groups.get(name)
    if old is not None:
        bpy.data.node_groups.remove(old)
    tree = bpy.data.node_groups.new(name, "ShaderNodeTree")
    inputs = [*ws.deltas.keys(), "age"]
    for g in inputs:
        tree.interface.new_socket(g, in_out="INPUT", socket_type="NodeSocketFloat")
    tree.interface.new_socket(WRINKLE_OUTPUT, in_out="OUTPUT", socket_type="NodeSocketFloat")
    n_in = tree.nodes.new("NodeGroupInput")
    n_out = tree.nodes.new("NodeGroupOutput")
    uv = tree.nodes.new("ShaderNodeUVMap")
    uv.uv_map = face_object.UV_LAYER

    def tex(label, m, y):
        node = tree.nodes.new("ShaderNodeTexImage")
        node.image = _float_image(f"{name} {label}", m)
        node.interpolation = "Linear"
        node.extension = "CLIP"
        node.label = label
        node.location = (-300, y)
        tree.links.new(uv.outputs["UV"], node.inputs["Vector"])
        return node

    acc = tex("neutral", ws.neutral, 0).outputs["Color"]
    maps = [(g, ws.deltas[g]) for g in ws.deltas] + [("age", ws.age_delta)]
    for i, (g, m) in enumerate(maps):
        t = tex(g, m, -250 * (i + 1))
        madd = tree.nodes.new("ShaderNodeMath")
        madd.operation = "MULTIPLY_ADD"
        madd.location = (0, -250 * (i + 1))
        madd.label = g
        tree.links.new(t.outputs["Color"], madd.inputs[0])
        tree.links.new(n_in.outputs[g], madd.inputs[1])
        tree.links.new(acc, madd.inputs[2])
        acc = madd.outputs["Value"]
    tree.links.new(acc, n_out.inputs[WRINKLE_OUTPUT])
    n_out.location = (300, 0)
    n_in.location = (-600, 0)
    return tree


def install_wrinkle_material(context, ob, tree, ws) -> list:
    """Put the group into the face's skin material (Displacement node -> material output) and drive its inputs:
    each group by max() of its shape keys, age by the controller's `age` (or the face's age property)."""
    mats = [slot.material for slot in ob.material_slots if slot.material is not None]
    skin = next((m for m in mats if m.name.startswith("SDVAE skin")), mats[0] if mats else None)
    if skin is None:
        raise ShapeError(f"{ob.name} has no material to carry the wrinkle maps")
    if not skin.get("sdvae_wrinkles_of") == ob.name:  # the preview materials are shared by name: copy
        own = skin.copy()
        own["sdvae_wrinkles_of"] = ob.name
        own.name = f"{skin.name} {ob.name}"
        for slot in ob.material_slots:
            if slot.material == skin:
                slot.material = own
        skin = own
    nt = skin.node_tree
    for n in [n for n in nt.nodes if n.name.startswith("SDVAE Wrinkles")]:
        nt.nodes.remove(n)
    group = nt.nodes.new("ShaderNodeGroup")
    group.node_tree = tree
    group.name = group.label = "SDVAE Wrinkles"
    disp = nt.nodes.new("ShaderNodeDisplacement")
    disp.name = "SDVAE Wrinkles Displacement"
    disp.inputs["Midlevel"].default_value = 0.0
    disp.inputs["Scale"].default_value = ob.sdvae.detail_strength * units.displace_strength_per_mm(
        face_object.scale_length(context.scene)
    )
    nt.links.new(group.outputs[WRINKLE_OUTPUT], disp.inputs["Height"])
    out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    nt.links.new(disp.outputs["Displacement"], out.inputs["Displacement"])
    skin.displacement_method = "BOTH"
    key = ob.data.shape_keys
    for g, keys in ws.groups.items():
        variables = [(f"k{j}", "KEY", key, f'key_blocks["{k}"].value') for j, k in enumerate(keys)]
        names = [v[0] for v in variables]
        expression = names[0] if len(names) == 1 else f"max({', '.join(names)})"
        _add_driver(nt, f'nodes["{group.name}"].inputs["{g}"].default_value', variables, expression)
    path = f'nodes["{group.name}"].inputs["age"].default_value'
    nt.driver_remove(path)
    ctrl = ob.sdvae.controller
    if ctrl is None or AGE_PROP not in ctrl.keys():
        # The add-on's age property does not exist where the add-on is not installed: without a control rig
        # (a plain custom property) the set keeps the current age.
        group.inputs["age"].default_value = ws.weights(np.zeros(0), (), ob.sdvae.age_years)["age"]
        return [skin]
    expression = f"(age - {ws.age_neutral!r}) / {ws.age_key - ws.age_neutral!r}"
    _add_driver(nt, path, [("age", "OBJECT", ctrl, f'["{AGE_PROP}"]')], expression)
    return [skin]


def group_weights(ob) -> dict[str, float]:
    """The wrinkle group node's input values as they are now (after drivers), by socket name."""
    for slot in ob.material_slots:
        m = slot.material
        if m is None or m.node_tree is None:
            continue
        node = m.node_tree.nodes.get("SDVAE Wrinkles")
        if node is not None:
            return {s.name: float(s.default_value) for s in node.inputs}
    return {}
