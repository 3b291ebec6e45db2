"""Get an asset: ICT-FaceKit or MediaPipe's face landmarker, a verified copy into the user cache from a file on disk,
or downloaded."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..sdvae_addon.errors import SdvaeError


class SDVAE_OT_get_face_model(bpy.types.Operator):
    bl_idname = "sdvae.get_face_model"
    bl_label = "Get Face Model"
    bl_description = (
        "Install ICT-FaceKit (MIT) into the user cache, every file verified against the pinned release: from an "
        "archive you choose, or downloaded when online access is allowed"
    )
    bl_options = {"REGISTER"}

    asset: EnumProperty(
        name="Asset",
        items=(
            ("ict-facekit", "ICT-FaceKit", "The face model (every file checked against the pinned commit)"),
            ("mediapipe", "MediaPipe Face Landmarker", "face_landmarker.task for automatic scan landmarks (SHA-256)"),
        ),
        default="ict-facekit",
        options={"HIDDEN", "SKIP_SAVE"},
    )
    filepath: StringProperty(
        name="Archive",
        subtype="FILE_PATH",
        description="ICT-FaceKit repository archive or FaceXModel archive (empty: download)",
    )
    filter_glob: StringProperty(default="*.tar.xz;*.tar.gz;*.tgz;*.zip", options={"HIDDEN"})
    download: BoolProperty(
        name="Download",
        description="Download instead of choosing an archive",
        default=False,
        options={"HIDDEN", "SKIP_SAVE"},
    )

    def invoke(self, context, event):
        if self.download:
            return self.execute(context)
        if self.asset == "mediapipe":
            self.filter_glob = "*.task"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..bridge import assets
        from ..sdvae_addon.facemodel.fetch import fetch_ict_facekit
        from ..sdvae_addon.fit.mediapipe_model import fetch_face_landmarker

        what, fetch, file = {
            "ict-facekit": ("ICT-FaceKit", fetch_ict_facekit, "ICT-FaceKit archive"),
            "mediapipe": ("MediaPipe's face landmarker", fetch_face_landmarker, "face_landmarker.task"),
        }[self.asset]
        if self.download:
            self.filepath = ""
        if not self.filepath and not bpy.app.online_access:
            self.report(
                {"ERROR"},
                f"Online access is off: allow it in Preferences > System > Network, or choose the {file} you have "
                "on disk",
            )
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 100)

        def progress(done, total):
            if total:
                wm.progress_update(int(100 * done / total))

        try:
            path = fetch(from_file=self.filepath or None, progress=progress)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        assets.clear()
        self.report({"INFO"}, f"{what} installed and verified at {path}")
        return {"FINISHED"}
