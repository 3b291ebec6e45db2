"""Add > Mesh > SDVAE Face: the face model as a subdivided mesh whose Displace modifier reads a detail map."""

from __future__ import annotations

import bpy
from bpy.props import IntProperty, StringProperty

from ..sdvae_addon.errors import SdvaeError


class SDVAE_OT_add_face(bpy.types.Operator):
    bl_idname = "sdvae.add_face"
    bl_label = "SDVAE Face"
    bl_description = (
        "Add the ICT-FaceKit face with one shape key per expression, a Subdivision Surface and a "
        "Displace modifier fed by a detail map in millimetres"
    )
    bl_options = {"REGISTER", "UNDO"}

    name: StringProperty(name="Name", default="SDVAE Face")
    subdivision_level: IntProperty(
        name="Subdivision", description="Subdivision Surface level under the detail", default=1, min=0, max=4
    )
    map_size: IntProperty(
        name="Map size", description="Detail map resolution in pixels (square)", default=256, min=16, max=4096
    )

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode to add a face")
            return False
        return True

    def execute(self, context):
        from ..bridge import assets, face_object

        try:
            model = assets.face_model(context)
            ob = face_object.build_face_object(
                context, model, name=self.name, level=self.subdivision_level, map_size=self.map_size
            )
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Added {ob.name}: {model.num_vertices} vertices, {model.num_expressions} shape keys")
        return {"FINISHED"}
