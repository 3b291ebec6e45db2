"""Bake: the current map (EXR in mm, FaceScape 16-bit PNG, tangent-space normal map), a frame range as an image
sequence, and a wrinkle-map set with its node group and drivers (renders without the add-on)."""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..sdvae_addon.errors import SdvaeError
from ..sdvae_addon.model import AGE_LIMITS_YEARS
from .generate import face_poll

_NORMAL_ITEMS = (
    ("OPENGL", "OpenGL (Y+)", "Green = +v: Blender, glTF, Unity"),
    ("DIRECTX", "DirectX (Y-)", "Green flipped: Unreal, 3ds Max"),
    ("NONE", "No Normal Map", "Only the displacement maps"),
)


def _texel_mm(context, size: int):
    from ..bridge import assets
    from ..sdvae_addon.detail.normalmap import texel_size_mm

    return texel_size_mm(assets.face_model(context), size)


def current_map(ob) -> np.ndarray:
    """The map as the Displace modifier applies it, in mm (the image times the strength multiplier)."""
    from ..bridge import face_object

    img = face_object.detail_image(ob)
    return face_object.read_map(img) * np.float32(ob.sdvae.detail_strength)


def write_maps(
    context, m: np.ndarray, stem: Path, exr: bool, png16: bool, normal: str, texel=None, clipped: list | None = None
) -> list[Path]:
    """Write the chosen files for one map; texels clipped by the PNG's range are counted into `clipped`."""
    from ..bridge import image_io
    from ..sdvae_addon.detail.normalmap import tangent_normal_map

    out = []
    if exr:
        out.append(image_io.save_exr(stem.with_name(stem.name + ".exr"), m))
    if png16:
        path, n = image_io.save_png16(stem.with_name(stem.name + ".png"), m)
        out.append(path)
        if clipped is not None:
            clipped.append(n)
    if normal != "NONE":
        texel = _texel_mm(context, m.shape[0]) if texel is None else texel
        n = tangent_normal_map(m, texel, convention=normal)
        out.append(image_io.save_normal_png(stem.with_name(stem.name + "_normal.png"), n))
    return out


class _BakeOptions:
    exr: BoolProperty(name="EXR (mm)", default=True, description="Float EXR, one value per texel in millimetres")
    png16: BoolProperty(
        name="16-bit PNG", default=True, description="FaceScape convention, with its scale in a .json sidecar"
    )
    normal: EnumProperty(name="Normal Map", items=_NORMAL_ITEMS, default="OPENGL")


class SDVAE_OT_bake_map(_BakeOptions, bpy.types.Operator):
    bl_idname = "sdvae.bake_map"
    bl_label = "Bake Map"
    bl_description = "Save the current detail map as EXR (mm), 16-bit PNG and a tangent-space normal map"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", description="Output path without extension (suffixes are added)")

    @classmethod
    def poll(cls, context):
        return face_poll(cls, context)

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.clean_name(context.active_object.name) + "_detail"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if not (self.exr or self.png16 or self.normal != "NONE"):
            self.report({"ERROR"}, "Choose at least one output (EXR, PNG or a normal map)")
            return {"CANCELLED"}
        stem = Path(bpy.path.abspath(self.filepath))
        if stem.suffix.lower() in (".exr", ".png"):
            stem = stem.with_suffix("")
        clipped = []
        try:
            written = write_maps(
                context, current_map(context.active_object), stem, self.exr, self.png16, self.normal, clipped=clipped
            )
        except (SdvaeError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if sum(clipped):
            self.report(
                {"WARNING"}, f"{sum(clipped)} texels beyond the 16-bit PNG's ±0.914 mm were clipped (EXR keeps them)"
            )
        self.report({"INFO"}, "Baked " + ", ".join(p.name for p in written))
        return {"FINISHED"}


class SDVAE_OT_bake_sequence(_BakeOptions, bpy.types.Operator):
    bl_idname = "sdvae.bake_sequence"
    bl_label = "Bake Frame Range"
    bl_description = "Step through the scene's frame range and save each frame's detail map (an image sequence)"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", description="Folder of the sequence")
    prefix: StringProperty(name="Prefix", default="detail_", description="File names: <prefix>0001.exr, ...")

    @classmethod
    def poll(cls, context):
        return face_poll(cls, context, need_identity=True)

    def invoke(self, context, event):
        self.png16 = False
        self.normal = "NONE"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..bridge import live

        if not self.directory:
            self.report({"ERROR"}, "Choose a folder for the sequence")
            return {"CANCELLED"}
        scene = context.scene
        ob = context.active_object
        folder = Path(bpy.path.abspath(self.directory))
        if not folder.is_dir() and not folder.parent.is_dir():  # one new folder at most, never a mistyped tree
            self.report({"ERROR"}, f"the folder {folder.parent} does not exist: create it or choose another")
            return {"CANCELLED"}
        made = not folder.exists()
        if made:
            folder.mkdir()
        frames = range(scene.frame_start, scene.frame_end + 1)
        wm = context.window_manager
        here = scene.frame_current
        written = []
        wm.progress_begin(0, len(frames))
        try:
            texel = _texel_mm(context, live.runtime(ob.sdvae.checkpoint).size) if self.normal != "NONE" else None
            strength = np.float32(ob.sdvae.detail_strength)
            for i, f in enumerate(frames):
                scene.frame_set(f)
                # The exact map of this frame's evaluated state (also when live details are off).
                m = live.compute_map(ob, context.evaluated_depsgraph_get()) * strength
                stem = folder / f"{self.prefix}{f:04d}"
                written += write_maps(context, m, stem, self.exr, self.png16, self.normal, texel)
                wm.progress_update(i + 1)
        except (SdvaeError, OSError) as e:
            self.report({"ERROR"}, f"{e} (wrote {len(written)} files)")
            if made and not written:
                folder.rmdir()
            return {"CANCELLED"}
        finally:
            scene.frame_set(here)
            wm.progress_end()
        self.report({"INFO"}, f"Baked frames {frames[0]}-{frames[-1]}: {len(written)} files in {folder}")
        return {"FINISHED"}


class SDVAE_OT_bake_wrinkle_maps(bpy.types.Operator):
    bl_idname = "sdvae.bake_wrinkle_maps"
    bl_label = "Bake Wrinkle Maps"
    bl_description = (
        "Bake a neutral map, one delta map per expression group and an age delta into a shader node group "
        "blended by simple-expression drivers of the shape keys: the file renders with details without the add-on"
    )
    bl_options = {"REGISTER", "UNDO"}

    age_key: FloatProperty(
        name="Age Key",
        default=70.0,
        min=AGE_LIMITS_YEARS[0],
        max=AGE_LIMITS_YEARS[1],
        description="Age of the age delta",
    )
    replace_modifier: BoolProperty(
        name="Material Only",
        default=True,
        description="Turn the live Displace modifier off, so the details come from the material alone",
    )
    measure: BoolProperty(
        name="Measure Error", default=True, description="Compare the blend with exact decoding over the frame range"
    )

    @classmethod
    def poll(cls, context):
        return face_poll(cls, context, need_identity=True)

    def execute(self, context):
        from ..bridge import face_object, live, rig
        from ..sdvae_addon.detail import wrinkle_set

        ob = context.active_object
        scene = context.scene
        try:
            rt, z, _, age = live.state(ob)
            names = rt.expression_names
            ws = wrinkle_set.build(lambda c, a: live.face_map(ob, rt, z, c, a), names, age, self.age_key)
            tree = rig.build_wrinkle_group(f"SDVAE Wrinkles {ob.name}", ws)
            rig.install_wrinkle_material(context, ob, tree, ws)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        mod = ob.modifiers.get(face_object.DISPLACE_NAME)
        if self.replace_modifier and mod is not None:
            mod.show_viewport = mod.show_render = False
            ob.sdvae.live = False  # nothing reads the live map now: do not decode for it
        elif mod is not None and mod.show_render:
            self.report({"WARNING"}, "The Displace modifier is still on: renders get the details twice")
        msg = f"Wrinkle maps: neutral + {len(ws.deltas)} groups + age, drivers on {ob.name}'s shape keys"
        if self.measure:
            err = measure_blend_error(context, ob, ws, rt, z)
            msg += f"; blend vs exact over frames {scene.frame_start}-{scene.frame_end}: RMSE {err['rmse_mm']:.4f} mm"
        self.report({"INFO"}, msg)
        return {"FINISHED"}


def animation_states(context, ob, frames=None):
    """(codes (F, E), ages (F,)) of the face over frames (the scene's range), read after each frame_set."""
    from ..bridge import live

    scene = context.scene
    frames = list(frames or range(scene.frame_start, scene.frame_end + 1))
    names = live.runtime(ob.sdvae.checkpoint).expression_names
    here = scene.frame_current
    codes, ages = [], []
    try:
        for f in frames:
            scene.frame_set(f)
            dg = context.evaluated_depsgraph_get()
            codes.append(live.expression_code(ob, names, dg))
            ages.append(live.current_age(ob, dg))
    finally:
        scene.frame_set(here)
    return np.array(codes, np.float32), np.array(ages, np.float32)


def measure_blend_error(context, ob, ws, rt, z, frames=None) -> dict:
    from ..bridge import live
    from ..sdvae_addon.detail import wrinkle_set

    codes, ages = animation_states(context, ob, frames)
    mask = np.abs(ws.neutral) > 0
    exact = lambda c, a: live.face_map(ob, rt, z, c, a)  # noqa: E731 - the face's edit mode honoured
    return wrinkle_set.blend_error(ws, exact, codes, ages, rt.expression_names, mask)


classes = (SDVAE_OT_bake_map, SDVAE_OT_bake_sequence, SDVAE_OT_bake_wrinkle_maps)
