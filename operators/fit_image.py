"""Fit to Photo: a photo (a file or an image datablock) fitted in this process (MediaPipe landmarks, pose,
identity, expression, light), then a new SDVAE face posed as fitted and a camera matching the photo's, with the
photo as its background. A params.json written by `fit-image` can be imported instead of fitting again."""

from __future__ import annotations

import bpy
from bpy.props import FloatProperty, IntProperty, StringProperty

from ..sdvae_addon.errors import SdvaeError
from .worker_job import WorkerJobMixin


def object_mode_poll(cls, context) -> bool:
    """Fit to Photo and Track Video add objects: Object Mode only, and the panel says so."""
    if context.mode != "OBJECT":
        cls.poll_message_set("Switch to Object Mode")
        return False
    return True


class SDVAE_OT_fit_image(WorkerJobMixin, bpy.types.Operator):
    bl_idname = "sdvae.fit_image"
    bl_label = "Fit to Photo"
    bl_description = (
        "Fit the face model to a photo (a file or an image in this file): a new SDVAE face with the photo's "
        "identity, expression and pose, and a camera that sees it as the photo did, the photo as its background"
    )
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="Photo", subtype="FILE_PATH",
                             description="A photo (JPEG, PNG, TIFF, WebP) or a fit-image params.json")  # fmt: skip
    image_name: StringProperty(name="Image", description="An image datablock to fit (instead of a file)")
    focal_mm: FloatProperty(name="Focal Length", default=0.0, min=0.0, max=2000.0, unit="CAMERA",
                            description="36 mm-equivalent focal length (0: a photo file's EXIF "
                                        "35 mm equivalent, else 50 mm)")  # fmt: skip
    age_years: FloatProperty(name="Age", default=40.0, min=1.0, max=100.0, description="The person's age")
    checkpoint: StringProperty(name="Checkpoint", default="default", description="SDVAE checkpoint name or path")
    seed: IntProperty(name="Seed", default=0, min=0, description="Identity code drawn for the details (no fitted one)")
    subdivision_level: IntProperty(name="Subdivision", default=1, min=0, max=4)
    filter_glob: StringProperty(default="*.jpg;*.jpeg;*.png;*.tif;*.tiff;*.webp;*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return object_mode_poll(cls, context)

    _start_text = "Fitting the photo: starting (Esc cancels)"

    def _wants_file(self, context) -> bool:
        return not self.filepath and not self.image_name

    def _finish(self, context, params, image, photo, warnings, summary) -> set[str]:
        """Main thread: the face posed as fitted and its camera, with the photo (an image datablock, else loaded
        from `photo`) as the background; on failure the scene is as it was (a photo loaded here is removed)."""
        from ..bridge import photo_fit

        images_before = set(bpy.data.images)
        try:
            image.name  # noqa: B018 - ReferenceError: the image was deleted while the fit ran
        except AttributeError:  # None: the photo is loaded from its file
            pass
        except ReferenceError:
            image = None
        try:
            if image is None and photo is not None:
                image = photo_fit.load_photo(photo)
            name = f"{image.name if image is not None else 'Photo'} SDVAE"
            face, cam = photo_fit.create_photo_face(
                context, self._model, params, image, checkpoint=self.checkpoint or "default", seed=self.seed,
                level=self.subdivision_level, name=name,
            )  # fmt: skip
        except SdvaeError as e:
            for img in set(bpy.data.images) - images_before:  # a photo loaded for the background
                if img.users == 0:
                    bpy.data.images.remove(img)
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        for w in warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"{face.name} and {cam.name}: {summary}")
        return {"FINISHED"}

    def _prepare(self, context):
        """Main thread: a params.json's (params, None, photo path or None, warnings, summary), or for a photo a
        callable (progress=(stage, fraction), cancel=() -> bool) that fits it in any thread (it reads no Blender
        data: an image datablock's pixels are read here) and returns the same. Nothing in the scene changes."""
        import json
        from pathlib import Path

        from ..bridge import assets, dependencies, photo_fit
        from ..sdvae_addon.errors import InputFileError, MissingDependencyError

        self._model = model = assets.face_model(context)
        path = Path(bpy.path.abspath(self.filepath)) if self.filepath else None
        if path is not None and path.suffix.lower() == ".json" and not self.image_name:
            try:
                params = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise InputFileError(f"{path}: not a readable params.json ({e})") from None
            photo = Path(str(params.get("image") or _report_image(path))) if isinstance(params, dict) else Path()
            return params, None, photo if photo.is_file() else None, (), f"imported {path.name}"
        missing = dependencies.fitting_missing()
        if missing:
            raise MissingDependencyError("Fit to Photo: " + "; ".join(missing))
        from ..sdvae_addon.fit.photo import PhotoFitConfig, fit_photo, params_dict

        image = None
        if self.image_name:
            image = bpy.data.images.get(self.image_name)
            if image is None:
                raise InputFileError(f"no image named {self.image_name!r} in this file")
            source = photo_fit.photo_source(image)
        elif path is not None:
            source = path
        else:
            raise InputFileError("Fit to Photo: choose a photo file or an image")
        cfg = PhotoFitConfig(focal_mm=self.focal_mm or None, age_years=self.age_years)

        def run(progress=None, cancel=None):
            fit = fit_photo(source, cfg, model=model, progress=progress, cancel=cancel)
            lm = fit.report["landmark_rmse_px"]["after"]
            summary = f"landmarks within {lm:.1f} px, focal {fit.landmark_fit.camera.focal_mm:.0f} mm"
            return params_dict(fit, model.expression_names), image, path, fit.warnings, summary

        return run


def _report_image(params_path) -> str:
    """The photo a fit-image folder was made from (its report.json's `image`), or ""."""
    import json

    try:
        return str(json.loads(params_path.with_name("report.json").read_text()).get("image") or "")
    except (OSError, ValueError, AttributeError):
        return ""
