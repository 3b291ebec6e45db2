"""Fit to Scan in Blender: the scan object's evaluated mesh as arrays, the fit in a worker thread (progress, Esc),
and the fitted SDVAE face built aligned to the scan. The scan object itself is only read."""

from __future__ import annotations

import threading

import bpy
import numpy as np
from mathutils import Matrix

from . import face_object, live
from .units import blender_to_cm


def evaluated_scan_arrays(context, ob) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) float64 vertices in the object's local space and (F, 3) int64 triangles (None: no faces) of its
    evaluated mesh, so modifiers count."""
    dg = context.evaluated_depsgraph_get()
    oe = ob.evaluated_get(dg)
    me = oe.to_mesh()
    try:
        n = len(me.vertices)
        co = np.empty(n * 3, np.float32)
        me.vertices.foreach_get("co", co)
        me.calc_loop_triangles()
        t = len(me.loop_triangles)
        tri = np.empty(t * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tri)
    finally:
        oe.to_mesh_clear()
    return co.reshape(-1, 3).astype(np.float64), (tri.reshape(-1, 3).astype(np.int64) if t else None)


def face_matrix_world(scan_matrix_world, similarity, scale_length: float = 1.0) -> Matrix:
    """The fitted face object's matrix: its local coordinates (Blender's face, metres x scale_length, Z up) -> model
    cm -> the scan's local space (the fit's similarity: scale scan units per cm, rotation, translation) -> world."""
    cm_from_local = np.column_stack([blender_to_cm(e, scale_length) for e in np.eye(3)]).astype(np.float64)
    m = np.eye(4)
    m[:3, :3] = similarity.scale * np.asarray(similarity.rotation, np.float64) @ cm_from_local
    m[:3, 3] = np.asarray(similarity.translation, np.float64)
    return scan_matrix_world @ Matrix(m.tolist())


class FitJob:
    """`fit(progress=..., cancel=...)` in a daemon thread; the modal operator polls `done`, `stage`, `fraction`."""

    def __init__(self, fit):
        self._fit = fit
        self._cancel = threading.Event()
        self.stage, self.fraction = "starting", 0.0
        self.result = self.error = None
        self._thread = threading.Thread(target=self._run, name="sdvae-fit-scan", daemon=True)

    def start(self) -> FitJob:
        self._thread.start()
        return self

    def _progress(self, stage: str, fraction: float) -> None:
        self.stage, self.fraction = str(stage), float(fraction)

    def _run(self) -> None:
        try:
            self.result = self._fit(progress=self._progress, cancel=self._cancel.is_set)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread, which reports or re-raises it
            self.error = e

    def cancel(self) -> None:
        self._cancel.set()

    @property
    def done(self) -> bool:
        return not self._thread.is_alive() and self._thread.ident is not None

    def wait(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)


def report_job_failure(op, job, cancelled: str | None = None) -> bool:
    """Report a finished FitJob's failure on operator `op`: cancelled as a warning (`cancelled`, else the error's
    own message), a project error as an error; True when it failed. Any other error is a bug and is raised."""
    from ..sdvae_addon.errors import FitCancelled, SdvaeError

    if isinstance(job.error, FitCancelled):
        op.report({"WARNING"}, cancelled or str(job.error))
        return True
    if isinstance(job.error, SdvaeError):
        op.report({"ERROR"}, str(job.error))
        return True
    if job.error is not None:
        raise job.error
    return False


def remove_face(ob, materials_before: set[str] | None = None) -> None:
    """Remove a face object and the data made for it (mesh, detail and source images, texture, and the preview
    materials that did not exist before, when `materials_before` names those that did)."""
    mesh = ob.data
    materials = [m for m in (mesh.materials if mesh is not None else ()) if m is not None]
    images = [ob.sdvae.image, ob.sdvae.source_map]
    textures = [m.texture for m in ob.modifiers if m.type == "DISPLACE" and m.texture is not None]
    bpy.data.objects.remove(ob)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    for tex in textures:
        if tex.users == 0:
            bpy.data.textures.remove(tex)
    for img in images:
        if img is not None and img.users == 0:
            bpy.data.images.remove(img)
    if materials_before is not None:
        for mat in {m.name: m for m in materials}.values():
            if mat.name not in materials_before and mat.users == 0:
                bpy.data.materials.remove(mat)


def create_fitted_face(context, model, fit, scan_ob, *, checkpoint: str = "default", level: int = 1,
                       detail: str = "FITTED", name: str | None = None) -> bpy.types.Object:  # fmt: skip
    """A new SDVAE face with the fit's identity (mesh), expression (shape keys), age, identity code and map,
    aligned to `scan_ob`. Nothing is left behind when it fails.

    detail: "FITTED" (the detail model's map, complete where the scan has holes) or "SCAN" (the scan's extracted
    detail where it was measured, the fitted map elsewhere); either is kept as the face's source map, so age and
    expression edits start from it (Residual). The face shows either map exactly at the fitted state (Denoise
    Source, off, lets the edit head take out what it reads as capture noise).
    """
    name = name or f"{scan_ob.name} SDVAE"
    size = int(np.shape(fit.fitted_map_mm)[0])
    materials_before = {m.name for m in bpy.data.materials}
    view_layer = context.view_layer
    active, selected = view_layer.objects.active, list(view_layer.objects.selected)
    ob = face_object.build_face_object(
        context, model, name=name, level=level, map_size=size, identity=np.asarray(fit.identity, np.float32)
    )
    try:
        ob.matrix_world = face_matrix_world(
            scan_ob.matrix_world, fit.similarity, face_object.scale_length(context.scene)
        )
        keys = ob.data.shape_keys.key_blocks
        for k, value in zip(model.expression_names, np.asarray(fit.expression, np.float64), strict=True):
            keys[k].value = float(np.clip(value, keys[k].slider_min, keys[k].slider_max))
        props = ob.sdvae
        props.checkpoint = checkpoint
        props.age_years = float(fit.age_years)
        live.set_identity_code(ob, np.asarray(fit.z_id, np.float32))
        # Scan: the scan's own detail where it was measured (denoised unless Denoise Scan was off), fitted elsewhere
        source = np.asarray(fit.completed_map_mm if detail == "SCAN" else fit.fitted_map_mm, np.float32)
        # the scan's detail is shown as measured (Denoise Source off): since the extraction averages sub-texel rays
        # on a densely refined surface, the edit head's denoising costs more than it takes out (`eval-fit scan`:
        # visible 0.0277 mm denoised against 0.0265 as measured; edits 0.0391 against 0.0388)
        live.set_edit_source(ob, source, np.asarray(fit.expression, np.float32), float(fit.age_years),
                             denoise=False)  # fmt: skip
        face_object.write_map(props.image, source)
        props.live = True
        live.refresh(ob, force=True)
    except BaseException:
        remove_face(ob, materials_before)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active
        raise
    return ob
