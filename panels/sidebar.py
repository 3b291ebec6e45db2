"""The 3D view sidebar tab "SDVAE" (Face, Identity, Age & Expression, Animation, Bake) and the Add > Mesh entry."""

from __future__ import annotations

import bpy

from ..sdvae_addon.model import AGE_MAX as AGE_MAX_TRAINED
from ..sdvae_addon.model import AGE_MIN as AGE_MIN_TRAINED


def _face(context):
    ob = context.active_object
    return ob if ob is not None and ob.type == "MESH" and ob.sdvae.is_face else None


class _SDVAEPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SDVAE"


class _FaceSection(_SDVAEPanel):
    """A sub-panel of Face, shown when the active object is an SDVAE face."""

    bl_parent_id = "VIEW3D_PT_sdvae_face"

    @classmethod
    def poll(cls, context):
        return _face(context) is not None


class VIEW3D_PT_sdvae_face(_SDVAEPanel, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_face"
    bl_label = "Face"

    def draw(self, context):
        from ..bridge.assets import face_model_status

        layout = self.layout
        problem = face_model_status(context)
        if problem:
            box = layout.box()
            box.label(text="Face model not found", icon="ERROR")
            row = box.row()
            row.operator("sdvae.get_face_model", text="Install from Archive...", icon="FILE_ARCHIVE")
            row.operator("sdvae.get_face_model", text="Download", icon="URL").download = True
        layout.operator("sdvae.add_face", icon="USER")
        ob = _face(context)
        if ob is None:
            active = context.active_object
            if active is not None and active.type == "MESH":
                from ..bridge.dependencies import fitting_missing

                box = layout.box()
                box.label(text=f"Scan: {active.name}", icon="MESH_DATA")
                from ..bridge.properties import draw_mediapipe_model

                box.operator("sdvae.fit_scan", icon="MOD_SHRINKWRAP")
                for line in fitting_missing():
                    box.label(text=line, icon="ERROR")
                draw_mediapipe_model(box)
            row = layout.row(align=True)
            row.operator("sdvae.fit_image", icon="IMAGE_DATA")
            row.operator("sdvae.track_video", icon="SEQUENCE")
            layout.label(text="Select an SDVAE face", icon="INFO")
            return
        props = ob.sdvae
        col = layout.column(align=True)
        col.label(text=f"Model: {props.model_id}")
        col.prop(props, "subdivision_level")
        col.prop(props, "detail_strength")
        col.prop(props, "image")
        layout.operator("sdvae.test_pattern", icon="TEXTURE")


class VIEW3D_PT_sdvae_identity(_FaceSection, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_identity"
    bl_label = "Identity"

    def draw(self, context):
        from ..bridge import live

        layout = self.layout
        ob = _face(context)
        props = ob.sdvae
        layout.prop(props, "checkpoint")
        row = layout.row(align=True)
        row.prop(props, "seed")
        op = row.operator("sdvae.generate", text="Random", icon="FILE_REFRESH")
        op.source, op.seed = "PRIOR", props.seed
        row = layout.row(align=True)
        row.operator("sdvae.generate", text="From Map...", icon="IMAGE_DATA").source = "FILE"
        row.operator("sdvae.generate", text="Stored Code", icon="DECORATE_KEYFRAME").source = "STORED"
        n = len(props.identity_code)
        layout.label(text=f"Identity code: {n} values" if n else "No identity yet: generate one", icon="INFO")
        col = layout.column(align=True)
        row = col.row(align=True)
        row.enabled = props.source_map is not None  # sampled identities have no map to edit: they are generated
        row.prop(props, "edit_mode", expand=True)
        if props.source_map is None:
            col.label(text="Sampled identity: generated from its code")
        else:
            col.prop(props, "source_age_years")
            col.prop(props, "denoise_source")
            keys = sum(abs(v.value) > 1e-4 for v in props.source_code)
            col.label(text=f"Source: {props.source_map.name} ({'neutral' if not keys else f'{keys} keys'})")
        err = live.last_error(ob)
        if err:
            layout.label(text=err[:120], icon="ERROR")


class VIEW3D_PT_sdvae_age_expression(_FaceSection, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_age_expression"
    bl_label = "Age & Expression"

    def draw(self, context):
        layout = self.layout
        ob = _face(context)
        props = ob.sdvae
        ctrl = props.controller
        if ctrl is not None and "age" in ctrl.keys():
            layout.prop(ctrl, '["age"]', text="Age (rig)")
            age = float(ctrl["age"])
        else:
            layout.prop(props, "age_years")
            age = props.age_years
        if not AGE_MIN_TRAINED <= age <= AGE_MAX_TRAINED:
            layout.label(text=f"Extrapolating: trained on {AGE_MIN_TRAINED:g}-{AGE_MAX_TRAINED:g} years", icon="ERROR")
        layout.prop(props, "live")
        layout.prop(context.scene, "sdvae_live_details", text="Live Details (scene)")
        from ..bridge import live

        err = live.last_error(ob)  # what the age, the switches or the last refresh refused
        if err:
            layout.label(text=err[:120], icon="ERROR")
        keys = ob.data.shape_keys
        if keys is not None:
            active = [kb for kb in keys.key_blocks[1:] if abs(kb.value) > 1e-4]
            layout.label(text=f"Expression: {len(active)} of {len(keys.key_blocks) - 1} shape keys active")
            layout.template_list("MESH_UL_shape_keys", "", keys, "key_blocks", ob, "active_shape_key_index", rows=4)


class VIEW3D_PT_sdvae_animation(_FaceSection, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_animation"
    bl_label = "Animation"

    def draw(self, context):
        layout = self.layout
        ob = _face(context)
        ctrl = ob.sdvae.controller
        if ctrl is None:
            layout.operator("sdvae.add_control_rig", icon="EMPTY_AXIS")
        else:
            layout.label(text=f"Controls: {ctrl.name}", icon="EMPTY_AXIS")
        layout.operator("sdvae.import_expression", text="Import Performance...", icon="IMPORT")


class VIEW3D_PT_sdvae_bake(_FaceSection, bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_bake"
    bl_label = "Bake"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.operator("sdvae.bake_map", text="Bake Map...", icon="RENDER_STILL")
        col.operator("sdvae.bake_sequence", text="Bake Frame Range...", icon="RENDER_ANIMATION")
        col.operator("sdvae.bake_wrinkle_maps", icon="NODE_MATERIAL")


def menu_func_add_mesh(self, context):
    self.layout.operator("sdvae.add_face", icon="USER")
