"""The 3D view sidebar tab "SDVAE" and the Add > Mesh entry."""

from __future__ import annotations

import bpy


class VIEW3D_PT_sdvae_face(bpy.types.Panel):
    bl_idname = "VIEW3D_PT_sdvae_face"
    bl_label = "Face"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SDVAE"

    def draw(self, context):
        from ..bridge.assets import face_model_status

        layout = self.layout
        problem = face_model_status(context)
        if problem:
            box = layout.box()
            box.label(text="Face model not found", icon="ERROR")
            row = box.row()
            row.operator("sdvae.get_face_model", text="From Archive...", icon="FILE_ARCHIVE")
            row.operator("sdvae.get_face_model", text="Download", icon="URL").download = True
        layout.operator("sdvae.add_face", icon="USER")
        ob = context.active_object
        if ob is None or not ob.sdvae.is_face:
            layout.label(text="Select an SDVAE face", icon="INFO")
            return
        props = ob.sdvae
        col = layout.column(align=True)
        col.label(text=f"Model: {props.model_id}")
        col.prop(props, "subdivision_level")
        col.prop(props, "detail_strength")
        col.prop(props, "image")
        layout.operator("sdvae.test_pattern", icon="TEXTURE")


def menu_func_add_mesh(self, context):
    self.layout.operator("sdvae.add_face", icon="USER")
