"""Write a test pattern into the active face's detail map (checks orientation, units and the skin mask)."""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty

from ..sdvae_addon.errors import SdvaeError


class SDVAE_OT_test_pattern(bpy.types.Operator):
    bl_idname = "sdvae.test_pattern"
    bl_label = "Detail Test Pattern"
    bl_description = "Fill the active face's detail map with a test pattern (UV grid, a 0.3 mm bump, or zero)"
    bl_options = {"REGISTER", "UNDO"}

    pattern: EnumProperty(
        name="Pattern",
        items=(
            ("grid", "UV Grid", "Raised lines every 1/16 in UV, 0.6 mm, with a marker at UV (0.75, 0.75)"),
            ("bump", "Bump", "A 0.3 mm Gaussian bump at UV (0.5, 0.5)"),
            ("zero", "Zero", "Clear the map"),
        ),
        default="grid",
    )

    @classmethod
    def poll(cls, context):
        ob = context.active_object
        if ob is None or not ob.sdvae.is_face:
            cls.poll_message_set("Select a face made by Add > Mesh > SDVAE Face")
            return False
        if ob.sdvae.image is None:
            cls.poll_message_set("The active face has no detail image")
            return False
        return True

    def execute(self, context):
        from ..bridge import face_object
        from ..sdvae_addon.detail.patterns import pattern

        img = context.active_object.sdvae.image
        try:
            face_object.write_map(img, pattern(self.pattern, img.size[0]))
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}
