"""Operators whose work runs in Fit to Scan's worker job from the panel (Blender stays responsive, Esc cancels) and
inline from scripts: Fit to Photo and Track Video."""

from __future__ import annotations

from ..sdvae_addon.errors import SdvaeError
from .fit_scan import SDVAE_OT_fit_scan


class WorkerJobMixin:
    """`_prepare(context)` (main thread) gives either the result itself (nothing to wait for, e.g. a params.json)
    or a callable (progress=(stage, fraction), cancel=() -> bool) that computes it in any thread; `_finish(context,
    *result)` (main thread) adds what it made. `_wants_file(context)` True opens the file browser first."""

    _start_text = "Working: starting (Esc cancels)"

    def _wants_file(self, context) -> bool:
        return not getattr(self, "filepath", "")

    def invoke(self, context, event):
        from ..bridge.scan_fit import FitJob

        if self._wants_file(context):
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        try:
            run = self._prepare(context)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if not callable(run):
            return self._finish(context, *run)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._job = FitJob(run).start()
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        self._status(context, self._start_text)
        return {"RUNNING_MODAL"}

    # Fit to Scan's modal loop (timer, progress, Esc) drives these jobs too
    modal = SDVAE_OT_fit_scan.modal
    _stop = SDVAE_OT_fit_scan._stop
    _status = SDVAE_OT_fit_scan._status

    def execute(self, context):  # blocking: scripts, background mode, redo
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            run = self._prepare(context)
            result = run(progress=lambda stage, f: wm.progress_update(int(100 * f))) if callable(run) else run
            return self._finish(context, *result)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()

    def finish_job(self, context, job) -> set[str]:
        """The worker's outcome: what `_finish` adds, or nothing added and the reason reported (cancelled: a
        warning)."""
        from ..bridge.scan_fit import report_job_failure

        if report_job_failure(self, job):
            return {"CANCELLED"}
        try:
            return self._finish(context, *job.result)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
