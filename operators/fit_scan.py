"""Fit to Scan: a new SDVAE face fitted to the selected mesh (its evaluated mesh), aligned to it; the scan is only
read. Landmarks come from a file or from MediaPipe on Workbench renders (main thread: it renders); the fit runs in
a worker thread from the UI (progress in the status bar, Esc cancels) and inline in scripts and background mode."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..bridge.dependencies import status_text
from ..sdvae_addon.errors import SdvaeError

_UNITS = (
    ("auto", "Auto", "The scan's unit from the fitted face's size"),
    ("mm", "Millimetres", "The mesh's local coordinates are millimetres"),
    ("cm", "Centimetres", "The mesh's local coordinates are centimetres"),
    ("m", "Metres", "The mesh's local coordinates are metres"),
)


class SDVAE_OT_fit_scan(bpy.types.Operator):
    bl_idname = "sdvae.fit_scan"
    bl_label = "Fit to Scan"
    bl_description = (
        "Fit the face model and SDVAE to the selected scan (modifiers count): a new SDVAE face aligned to it with "
        "the scan's identity, expression, age and detail, editable like any generated face. The scan is unchanged"
    )
    bl_options = {"REGISTER", "UNDO"}

    landmarks_file: StringProperty(
        name="Landmarks File",
        subtype="FILE_PATH",
        description="68 x 3 Multi-PIE landmarks in the scan's local space (.txt, .npy, .json); empty: automatic",
    )
    units: EnumProperty(name="Units", items=_UNITS, default="auto")
    checkpoint: StringProperty(name="Checkpoint", default="default", description="SDVAE checkpoint name or path")
    iterations: IntProperty(name="Iterations", default=0, min=0, description="LBFGS iterations per stage (0: default)")
    age_years: FloatProperty(
        name="Age", default=0.0, min=0.0, max=100.0,
        description="The person's age when known, kept by the detail fit (0: estimated from the scan's detail, or "
        "fitted where the scan is unlike the corpus)",
    )  # fmt: skip
    denoise_scan: BoolProperty(
        name="Denoise Scan",
        default=True,
        description="Take the scanner's noise out of the scan's measured detail before the detail fit and in the "
        "Scan detail (a CNN trained on synthetic scans); off: the detail exactly as measured",
    )
    subdivision_level: IntProperty(name="Subdivision", default=1, min=0, max=4)
    detail: EnumProperty(
        name="Detail",
        items=(
            ("FITTED", "Fitted", "The detail model's map: complete where the scan has holes, denoised, editable"),
            ("SCAN", "Scan", "The scan's own detail where it was measured, the fitted map elsewhere"),
        ),
        default="FITTED",
    )

    @classmethod
    def poll(cls, context):
        ob = context.active_object
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode")
            return False
        if ob is None or ob.type != "MESH":
            cls.poll_message_set("Select the scan: a mesh object")
            return False
        if ob.sdvae.is_face:
            cls.poll_message_set("Select a scan, not an SDVAE face")
            return False
        return True

    # --- the three steps: prepare (main thread), fit (any thread), finish (main thread) ------------------------

    def _prepare(self, context):
        """The scan as arrays, its landmarks, and the fit as a callable (progress=, cancel=) -> ScanFit. Detecting
        landmarks renders, so it runs here in the main thread (a few seconds, the progress bar's first 10 %)."""
        from ..bridge import assets, dependencies, scan_fit, scan_render
        from ..sdvae_addon.errors import MissingDependencyError
        from ..sdvae_addon.fit import scan as core
        from ..sdvae_addon.fit.mesh import clean_scan

        # torch always; mediapipe only for automatic landmarks
        missing = [m for m in dependencies.fitting_missing() if not (self.landmarks_file and m.startswith("mediapipe"))]
        if missing:
            raise MissingDependencyError("Fit to Scan: " + "; ".join(missing))
        ob = context.active_object
        vertices, faces = scan_fit.evaluated_scan_arrays(context, ob)
        scan = clean_scan(vertices, faces, name=ob.name, units=self.units)
        model = assets.face_model(context)
        if self.landmarks_file:
            from ..sdvae_addon.fit.landmark_io import read_landmarks

            landmarks = read_landmarks(bpy.path.abspath(self.landmarks_file))
        else:
            from ..sdvae_addon.fit.landmarks import detect_scan_landmarks

            wm = context.window_manager
            found = detect_scan_landmarks(
                scan, renderer=scan_render.render_views, progress=lambda _, f: wm.progress_update(int(10 * f))
            )
            landmarks = found.points
        checkpoint, iterations, units = self.checkpoint or "default", self.iterations or None, self.units
        age = self.age_years or None
        config = core.FitConfig(denoise=self.denoise_scan)

        def fit(progress=None, cancel=None):
            return core.fit_scan(scan, landmarks=landmarks, checkpoint=checkpoint, iterations=iterations,
                                 units=units, age_years=age, progress=progress, cancel=cancel,
                                 face_model=model, config=config)  # fmt: skip

        return ob, model, fit

    def _finish(self, context, scan_ob, model, fit) -> set[str]:
        from ..bridge import scan_fit

        face = scan_fit.create_fitted_face(
            context, model, fit, scan_ob, checkpoint=self.checkpoint or "default", level=self.subdivision_level,
            detail=self.detail,
        )  # fmt: skip
        for w in fit.warnings:
            self.report({"WARNING"}, w)
        after = (fit.report.get("scan_to_surface_mm") or {}).get("after_details") or {}
        tail = f", scan to surface median {after['median']:.2f} mm" if "median" in after else ""
        self.report({"INFO"}, f"{face.name}: fitted to {scan_ob.name}, age {fit.age_years:.0f}{tail}")
        return {"FINISHED"}

    def execute(self, context):  # blocking: scripts, background mode, redo
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            scan_ob, model, fit = self._prepare(context)
            result = fit(progress=lambda stage, f: wm.progress_update(10 + int(90 * f)))
            return self._finish(context, scan_ob, model, result)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()

    def invoke(self, context, event):  # from the panel: the fit runs while Blender stays responsive; Esc cancels
        from ..bridge.scan_fit import FitJob

        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            self._scan, self._model, fit = self._prepare(context)
        except SdvaeError as e:
            wm.progress_end()
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        except BaseException:
            wm.progress_end()
            raise
        self._job = FitJob(fit).start()
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        self._status(context, "Fitting: starting (Esc cancels)")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()  # the fit stops at its next check and raises FitCancelled
            self._status(context, "Fitting: cancelling...")
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if not job.done:
            context.window_manager.progress_update(10 + int(90 * job.fraction))
            self._status(context, f"Fitting: {job.stage} {100 * job.fraction:.0f} % (Esc cancels)")
            return {"RUNNING_MODAL"}
        self._stop(context)
        return self.finish_job(context, job)

    def finish_job(self, context, job) -> set[str]:
        """The worker's outcome: a face, or nothing added and the reason reported (cancelled: a warning)."""
        from ..bridge.scan_fit import report_job_failure

        if report_job_failure(self, job, "Fit to Scan cancelled: nothing was added"):
            return {"CANCELLED"}
        try:
            self._scan.name  # noqa: B018 - raises ReferenceError when the scan was deleted while the fit ran
        except ReferenceError:
            self.report({"ERROR"}, "The scan object was deleted while it was being fitted: nothing was added")
            return {"CANCELLED"}
        try:
            return self._finish(context, self._scan, self._model, job.result)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}

    def _stop(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        self._status(context, None)

    @staticmethod
    def _status(context, text):
        status_text(context, text)
