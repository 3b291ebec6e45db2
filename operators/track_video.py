"""Track Video: a clip tracked in this process (`sdvae_addon.fit.video`, resumable in its output folder), or a
track's params.json imported; then a new SDVAE face with its pose, expression and age keyframed on every frame,
its live details following, and the track's camera with the clip as its background."""

from __future__ import annotations

import bpy
from bpy.props import IntProperty, StringProperty

from .fit_image import object_mode_poll
from .worker_job import WorkerJobMixin


class SDVAE_OT_track_video(WorkerJobMixin, bpy.types.Operator):
    bl_idname = "sdvae.track_video"
    bl_label = "Track Video"
    bl_description = (
        "Track a face through a video (one identity, pose and expression per frame) or import a track's "
        "params.json: a new SDVAE face keyframed on every frame and a camera with the clip as its background"
    )
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="Video", subtype="FILE_PATH",
                             description="A video (MP4, MOV, MKV, AVI) or the params.json of a track")  # fmt: skip
    out_dir: StringProperty(name="Track Folder", subtype="DIR_PATH",
                            description="Where the track is written and resumed (empty: the cache)")  # fmt: skip
    frames: StringProperty(name="Frames", default="", description="FIRST-LAST video frames, 0-based (empty: all)")
    keyframes: IntProperty(name="Keyframes", default=5, min=1, max=20, description="Frames the identity is fitted on")
    start_frame: IntProperty(name="Start Frame", default=1, description="Scene frame of the first tracked frame")
    checkpoint: StringProperty(name="Checkpoint", default="default", description="SDVAE checkpoint name or path")
    seed: IntProperty(name="Seed", default=0, min=0, description="Identity code drawn for the details")
    subdivision_level: IntProperty(name="Subdivision", default=1, min=0, max=4)
    filter_glob: StringProperty(default="*.mp4;*.mov;*.mkv;*.avi;*.webm;*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return object_mode_poll(cls, context)

    _start_text = "Tracking: starting (Esc cancels)"

    def _wants_file(self, context) -> bool:  # from the panel: a video is tracked while Blender stays responsive
        if self.filepath:
            return False
        self.start_frame = context.scene.frame_start
        return True

    def _finish(self, context, track, video, summary) -> set[str]:
        """Main thread: the keyframed face and its camera from a track's params."""
        from ..bridge import photo_fit

        face, cam, (first, last) = photo_fit.create_tracked_face(
            context, self._model, track, video, start_frame=self.start_frame,
            checkpoint=self.checkpoint or "default", seed=self.seed, level=self.subdivision_level,
            name=f"{bpy.path.display_name_from_filepath(video or self.filepath)} SDVAE",
        )  # fmt: skip
        self.report({"INFO"}, f"{face.name}: frames {first}-{last} keyframed, camera {cam.name}; {summary}")
        return {"FINISHED"}

    def _prepare(self, context):
        """Main thread: a params.json's (track, video or None, summary), or for a video a callable
        (progress=(stage, fraction), cancel=() -> bool) that tracks it (any thread; writes only into the track
        folder) and returns the same."""
        import json
        from pathlib import Path

        from ..bridge import assets, dependencies
        from ..sdvae_addon.errors import FitCancelled, InputFileError, MissingDependencyError

        self._model = model = assets.face_model(context)
        if not self.filepath:
            raise InputFileError("Track Video: choose a video or a track's params.json")
        path = Path(bpy.path.abspath(self.filepath))
        if path.suffix.lower() == ".json":
            try:
                track = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise InputFileError(f"{path}: not a readable params.json ({e})") from None
            if not isinstance(track, dict):
                raise InputFileError(f"{path}: not a track's parameters (expected an object with frames)")
            video = track.get("video")
            video = video if isinstance(video, str) and Path(video).is_file() else None
            return track, video, f"imported {path.name}"
        missing = dependencies.fitting_missing()
        if missing:
            raise MissingDependencyError("Track Video: " + "; ".join(missing))
        from ..sdvae_addon.fit.video import TrackConfig, parse_frames, track_video

        if self.out_dir:
            out = Path(bpy.path.abspath(self.out_dir))
        else:
            out = (
                Path(bpy.utils.extension_path_user(dependencies.ADDON_PACKAGE, path="tracks", create=True)) / path.stem
            )
        cfg = TrackConfig(frames=parse_frames(self.frames) if self.frames else None, keyframes=self.keyframes)
        stages = {"landmarks": (0.0, 0.5), "frames": (0.5, 0.45)}

        def run(progress=None, cancel=None):
            def step(stage, done, total):
                if cancel is not None and cancel():
                    raise FitCancelled(f"Track Video cancelled: nothing was added; {out} keeps the frames done, "
                                       "track again to continue")  # fmt: skip
                if progress is not None:
                    a, span = stages.get(stage, (0.95, 0.05))
                    progress(stage, a + span * done / max(total, 1))

            report = track_video(path, out, cfg, model=model, progress=step)
            track = json.loads((out / "params.json").read_text())
            lm = report["landmark_rmse_px"]["median"]
            gaps = len(report["frames_without_face"])
            return track, str(path), f"landmarks median {lm:.1f} px, {gaps} frames without a face, in {out}"

        return run
