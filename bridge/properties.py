"""Blender properties: `Object.sdvae` (age, identity code, model id, detail image) and the add-on preferences."""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..sdvae_addon.errors import SdvaeError
from ..sdvae_addon.model import AGE_LIMITS_YEARS, check_age

ADDON_PACKAGE = __package__.rpartition(".")[0]  # bl_ext.<repo>.sdvae: never hard-coded
_ACCEPTED_AGE: dict = {}  # object session uid -> the last age the rule accepted (restored when one is refused)


def _reporting(fn):
    """An update callback whose errors go to the face's error text (the panel shows it): never into Blender's UI."""

    def update(self, context):
        from . import live

        try:
            fn(self, context)
        except Exception as e:  # noqa: BLE001 - a callback must not raise into the UI; the panel shows the error
            ob = self.id_data
            if isinstance(ob, bpy.types.Object):
                live.set_error(ob, e)
            else:
                raise

    return update


@_reporting
def _update_subdivision(self, context):
    from .face_object import set_subdivision

    set_subdivision(self.id_data, self.subdivision_level)


@_reporting
def _update_strength(self, context):
    from .face_object import set_strength

    set_strength(self.id_data, self.detail_strength)


@_reporting
def _update_detail(self, context):
    """Identity or checkpoint changed: re-decode now (one decode; unchanged states decode nothing)."""
    from . import live

    ob = self.id_data
    if ob is not None and live.is_live(ob):
        live.refresh(ob)


@_reporting
def _update_age(self, context):
    """The age changed: refused (the last accepted age is restored) unless the one age rule accepts it."""
    from . import live

    ob = self.id_data
    uid = ob.session_uid
    try:
        check_age(self.age_years)
    except SdvaeError as e:
        # NaN (the property clamps the rest): refused; back to the age of the map shown, else the last accepted one
        shown = live._LAST.get(uid)
        self.age_years = shown[3] if shown is not None else _ACCEPTED_AGE.get(uid, 30.0)
        live.set_error(ob, e)
        return
    _ACCEPTED_AGE[uid] = self.age_years
    if live.is_live(ob):
        live.refresh(ob)


@_reporting
def _update_live(self, context):
    from . import live

    ob = self.id_data
    if ob is not None and self.live:
        live.refresh(ob, force=True)


def _update_scene_live(self, context):
    from . import live

    if self.sdvae_live_details:
        live.refresh_scene(self, force=True)  # reports per face itself


class SDVAE_PG_float(bpy.types.PropertyGroup):
    """One latent coordinate (a collection keeps codes of any length; vector properties stop at 32)."""

    value: FloatProperty(name="Value")


class SDVAE_PG_object(bpy.types.PropertyGroup):
    is_face: BoolProperty(name="SDVAE face", description="This object was made by Add SDVAE Face", default=False)
    model_id: StringProperty(name="Face model", description="The large-scale face model the mesh comes from")
    checkpoint: StringProperty(
        name="Detail model",
        description="Name or path of the SDVAE checkpoint",
        default="default",
        update=_update_detail,
    )
    live: BoolProperty(
        name="Live Details",
        description="Re-decode the detail map whenever age, shape keys or identity change (playback, renders)",
        default=True,
        update=_update_live,
    )
    seed: IntProperty(name="Seed", description="Seed of the identity drawn from the latent prior", default=0, min=0)
    controller: PointerProperty(
        type=bpy.types.Object, name="Controls", description="The control rig whose properties drive this face"
    )
    age_years: FloatProperty(
        name="Age",
        description="Apparent age in years (16-68 is the trained range; outside it is extrapolation)",
        default=30.0,
        min=AGE_LIMITS_YEARS[0],
        max=AGE_LIMITS_YEARS[1],
        soft_min=10.0,
        soft_max=90.0,
        update=_update_age,
    )
    identity_code: CollectionProperty(
        type=SDVAE_PG_float, name="Identity code", description="The SDVAE identity latent code of this face"
    )
    image: PointerProperty(
        type=bpy.types.Image, name="Detail map", description="Float image (mm) that the Displace modifier reads"
    )
    subdivision_level: IntProperty(
        name="Subdivision",
        description="Subdivision Surface level under the detail",
        default=1,
        min=0,
        max=4,
        update=_update_subdivision,
    )
    detail_strength: FloatProperty(
        name="Strength",
        description="Multiplier of the detail map (1 = its millimetres)",
        default=1.0,
        soft_min=0.0,
        soft_max=3.0,
        update=_update_strength,
    )
    # Edits of an identity encoded from a map (bridge.live.edit_source): the map, and the state it shows.
    edit_mode: EnumProperty(
        name="Edit",
        description="How an identity encoded from a map follows age and expression (sampled identities: Direct)",
        items=(
            (
                "RESIDUAL",
                "Residual",
                "Keep the source map's own detail and add the model's change: "
                "source + G(target) - G(source); at the source state the map is the source itself",
            ),
            ("DIRECT", "Direct", "Decode the identity code alone: G(target)"),
        ),
        default="RESIDUAL",
        update=_update_detail,
    )
    denoise_source: BoolProperty(
        name="Denoise Source",
        description="Residual edits also take out what the checkpoint's edit head reads as the source map's "
        "capture noise, at every state (for maps from scans and fits; leave off for clean, sculpted maps)",
        default=False,
        update=_update_detail,
    )
    source_map: PointerProperty(
        type=bpy.types.Image,
        name="Source map",
        description="The map (mm, packed) the identity code was encoded from; residual edits keep its detail",
        update=_update_detail,
    )
    source_code: CollectionProperty(
        type=SDVAE_PG_float, name="Source expression", description="The expression code the source map shows"
    )
    source_age_years: FloatProperty(
        name="Source Age",
        description="Age in years of the person in the source map",
        default=30.0,
        min=AGE_LIMITS_YEARS[0],
        max=AGE_LIMITS_YEARS[1],
        update=_update_detail,
    )


class SDVAE_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    ict_facekit_path: StringProperty(
        name="ICT-FaceKit",
        subtype="FILE_PATH",
        description="FaceXModel folder or its .tar.xz archive (empty: $SDVAE_ICT_FACEKIT, then the user cache)",
    )

    def draw(self, context):
        from ..sdvae_addon.errors import SdvaeError
        from ..sdvae_addon.facemodel import ict

        layout = self.layout
        layout.prop(self, "ict_facekit_path")
        try:
            located = ict.locate_ict(self.ict_facekit_path or None)
            layout.label(text=f"Face model: {located.path} ({located.how})", icon="CHECKMARK")
        except SdvaeError as e:
            col = layout.column()
            col.label(text="Face model not found", icon="ERROR")
            col.label(text=str(e)[:200])
        row = layout.row()
        row.operator("sdvae.get_face_model", text="Install from Archive...", icon="FILE_ARCHIVE")
        row.operator("sdvae.get_face_model", text="Download", icon="URL").download = True
        draw_mediapipe_model(layout)
        from .dependencies import draw_dependencies

        draw_dependencies(layout)


def draw_mediapipe_model(layout) -> None:
    """Where MediaPipe's face landmarker bundle is (automatic scan landmarks), or the buttons that get it."""
    from ..sdvae_addon.fit.mediapipe_model import locate_face_landmarker

    try:
        layout.label(text=f"MediaPipe face landmarker: {locate_face_landmarker()}", icon="CHECKMARK")
        return
    except SdvaeError:
        pass
    layout.label(text="MediaPipe face landmarker not installed: needed for automatic scan landmarks", icon="ERROR")
    row = layout.row()
    op = row.operator("sdvae.get_face_model", text="Install from File...", icon="FILE")
    op.asset = "mediapipe"
    op = row.operator("sdvae.get_face_model", text="Download", icon="URL")
    op.asset, op.download = "mediapipe", True


classes = (SDVAE_PG_float, SDVAE_PG_object, SDVAE_AddonPreferences)


def register_props():
    bpy.types.Object.sdvae = PointerProperty(type=SDVAE_PG_object)
    bpy.types.Scene.sdvae_live_details = BoolProperty(
        name="Live Details",
        description="Update the detail maps of SDVAE faces on frame changes and edits (off: maps stay as they are)",
        default=True,
        update=_update_scene_live,
    )


def unregister_props():
    del bpy.types.Scene.sdvae_live_details
    del bpy.types.Object.sdvae


def preferences(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None
