"""Batch export of a saved .blend for render farms: per frame each face's detail map (EXR, mm) and normal map, the
detailed mesh (modifiers applied: one OBJ per frame, or one Alembic/USD cache for the run's frames), Cycles
frames, and a face's wrinkle-map set once; idempotent and resumable through `sdvae_addon.farm.manifest`.

Runs in any Blender process with the extension enabled: `scripts/farm_export.py` (blender -b, or the bpy module)
calls `run(config)`. Every file is written atomically (a temporary name in its folder, then a rename).
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

import bpy
import numpy as np

from ..sdvae_addon import version as sdvae_version
from ..sdvae_addon.errors import ExportError, InputFileError, SdvaeError
from ..sdvae_addon.farm import blendfile, options
from ..sdvae_addon.farm import manifest as mf
from ..sdvae_addon.farm.frames import FrameRange
from ..sdvae_addon.paths import atomic_path, atomic_write_text

WRINKLE_AGE_KEY = 70.0  # the age delta's key age (as Bake Wrinkle Maps' default)
FRAME_ERRORS = (SdvaeError, OSError, RuntimeError)  # RuntimeError: a bpy operator's ERROR report
_STOP = {"requested": False}


def request_stop() -> None:
    """Ask a running export to stop after the frame it is on (a SIGTERM handler calls this: an exception raised
    inside Blender's frame handlers would be swallowed by Blender)."""
    _STOP["requested"] = True


def _check_stop() -> None:
    if _STOP["requested"]:
        raise KeyboardInterrupt


def say(msg: str) -> None:
    """Progress on stderr (stdout carries Blender's own messages and the summary JSON)."""
    print(f"[sdvae export] {msg}", file=sys.stderr, flush=True)


def open_blend(path: Path) -> None:
    """Open a .blend after checking its header and version; corrupt, truncated and newer files are refused.

    Raises:
        InputFileError: missing, not a .blend, saved by a newer Blender, or Blender cannot read it.
    """
    head = blendfile.read_header(path)
    blendfile.check_version(path, head.version, bpy.app.version)
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    except RuntimeError as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "unknown error"
        raise InputFileError(
            f"Blender cannot read {path} ({msg}): the file is corrupt or truncated; re-save or re-upload it"
        ) from None
    blendfile.check_version(path, tuple(bpy.data.version[:2]), bpy.app.version)


def find_faces(scene, need_identity: bool) -> list:
    """The scene's SDVAE faces (sorted by name).

    Raises:
        InputFileError: none, or (need_identity) a face without an identity code.
    """
    from . import live

    faces = sorted((ob for ob in scene.objects if ob.type == "MESH" and ob.sdvae.is_face), key=lambda o: o.name)
    where = Path(bpy.data.filepath).name or "the open file"
    if not faces:
        raise InputFileError(
            f"{where} has no SDVAE face in scene {scene.name!r}: add one (Add › Mesh › SDVAE Face), generate its "
            "details and save, or choose another scene with --scene"
        )
    bare = [ob.name for ob in faces if not live.has_identity(ob)]
    if need_identity and bare:
        raise InputFileError(
            f"SDVAE face(s) {', '.join(bare)} in {where} have no identity: Generate (SDVAE › Identity) and save first"
        )
    return faces


def _slug(ob) -> str:
    return bpy.path.clean_name(ob.name)


@contextlib.contextmanager
def _only_selected(scene, objects):
    """Select exactly `objects` in the scene's first view layer (exporters' selected-only), restored after."""
    layer = scene.view_layers[0]
    before = {ob.name: ob.select_get(view_layer=layer) for ob in scene.objects}
    active = layer.objects.active
    try:
        for ob in scene.objects:
            ob.select_set(ob in objects, view_layer=layer)
        layer.objects.active = objects[0]
        with bpy.context.temp_override(scene=scene, view_layer=layer):
            yield
    finally:
        for ob in scene.objects:
            ob.select_set(before.get(ob.name, False), view_layer=layer)
        layer.objects.active = active


class _Job:
    """One run over a frame range: the scene, its faces, the manifest and each kind's inputs hash."""

    def __init__(self, cfg: options.ExportConfig, scene, frames: FrameRange, blend_sha: str):
        self.cfg, self.scene, self.frames = cfg, scene, frames
        self.out = cfg.out
        self.faces = find_faces(scene, need_identity=bool({"maps", "normals", "wrinkle-set"} & set(cfg.what)))
        self.manifest = mf.Manifest(cfg.out)
        base = {
            "blend_sha256": blend_sha,
            "scene": scene.name,
            "faces": [ob.name for ob in self.faces],
            "sdvae": sdvae_version(),
            "blender": bpy.app.version_string,
        }
        exr, normals = "maps" in cfg.what, "normals" in cfg.what
        self.inputs = {
            "maps": mf.inputs_hash(**base, kind="maps", exr=exr, normal=cfg.normal_convention if normals else None),
            "mesh": mf.inputs_hash(**base, kind="mesh", format=cfg.mesh_format),
            "render": mf.inputs_hash(**base, kind="render"),
            "wrinkle-set": mf.inputs_hash(**base, kind="wrinkle-set", age_key=WRINKLE_AGE_KEY),
        }
        self.frame_kinds = [
            k
            for k, on in (
                ("maps", exr or normals),
                ("mesh", "mesh" in cfg.what and cfg.mesh_format == "obj"),
                ("render", "render" in cfg.what),
            )
            if on
        ]
        self._texel: dict = {}

    def done(self, kind: str, key: str) -> bool:
        return not self.cfg.force and self.manifest.verified(kind, key, self.inputs[kind])

    # --- per-frame writers: each returns the files it wrote ----------------------------------------------------

    def write_maps(self, frame: int, depsgraph) -> list[Path]:
        from ..operators.bake import _texel_mm, write_maps
        from . import live

        exr, normals = "maps" in self.cfg.what, "normals" in self.cfg.what
        conv = self.cfg.normal_convention if normals else "NONE"
        written = []
        for ob in self.faces:
            m = live.compute_map(ob, depsgraph) * np.float32(ob.sdvae.detail_strength)
            if normals and m.shape[0] not in self._texel:
                self._texel[m.shape[0]] = _texel_mm(bpy.context, m.shape[0])
            stem = self.out / "maps" / f"{_slug(ob)}_{frame:04d}"
            mf.remove_stale_temps([stem.with_name(stem.name + s) for s in (".exr", "_normal.png")])
            written += write_maps(bpy.context, m, stem, exr, False, conv, self._texel.get(m.shape[0]))
        return written

    def write_mesh(self, frame: int, depsgraph) -> list[Path]:
        path = self.out / "mesh" / f"faces_{frame:04d}.obj"
        mf.remove_stale_temps([path])
        path.parent.mkdir(exist_ok=True)
        with _only_selected(self.scene, self.faces), atomic_path(path) as tmp:
            bpy.ops.wm.obj_export(
                filepath=str(tmp),
                export_selected_objects=True,
                apply_modifiers=True,
                export_eval_mode="DAG_EVAL_RENDER",
                export_materials=False,
                export_animation=False,
            )
        return [path]

    def write_render(self, frame: int, depsgraph) -> list[Path]:
        render = self.scene.render
        path = self.out / "render" / f"frame_{frame:04d}{render.file_extension}"
        mf.remove_stale_temps([path])
        path.parent.mkdir(exist_ok=True)
        before = render.filepath
        try:
            with atomic_path(path) as tmp:
                render.filepath = str(tmp)
                bpy.ops.render.render(write_still=True, scene=self.scene.name)
        finally:
            render.filepath = before
        return [path]

    # --- once per run --------------------------------------------------------------------------------------------

    def write_mesh_cache(self) -> list[Path]:
        """The faces over this run's frames as one Alembic or USD cache (Blender steps the frames itself)."""
        a, b = self.frames.first, self.frames.last
        suffix = {"abc": ".abc", "usd": ".usdc"}[self.cfg.mesh_format]
        path = self.out / "mesh" / f"faces_{self.frames.label}{suffix}"
        mf.remove_stale_temps([path])
        path.parent.mkdir(exist_ok=True)
        scene = self.scene
        keep = scene.frame_start, scene.frame_end, scene.frame_current
        try:
            with _only_selected(scene, self.faces), atomic_path(path) as tmp:
                if self.cfg.mesh_format == "abc":
                    bpy.ops.wm.alembic_export(
                        filepath=str(tmp),
                        start=a,
                        end=b,
                        selected=True,
                        init_scene_frame_range=False,
                        evaluation_mode="RENDER",
                        as_background_job=False,
                    )
                else:
                    scene.frame_start, scene.frame_end = a, b  # usd_export takes the scene's range
                    bpy.ops.wm.usd_export(
                        filepath=str(tmp), selected_objects_only=True, export_animation=True, evaluation_mode="RENDER"
                    )
        finally:
            scene.frame_start, scene.frame_end = keep[:2]
            scene.frame_set(keep[2])
        return [path]

    def write_wrinkle_sets(self) -> list[Path]:
        """Each face's wrinkle-map set (neutral, one delta per expression group, age delta; EXR in mm) and its
        description, at the face's state on the scene's current frame."""
        from ..sdvae_addon.detail import wrinkle_set
        from . import image_io, live

        written = []
        for ob in self.faces:
            rt, z, _, age = live.state(ob, bpy.context.evaluated_depsgraph_get())
            ws = wrinkle_set.build(
                lambda c, a, ob=ob, rt=rt, z=z: live.face_map(ob, rt, z, c, a),
                rt.expression_names,
                age,
                WRINKLE_AGE_KEY,
            )
            folder = self.out / "wrinkle_set" / _slug(ob)
            folder.mkdir(parents=True, exist_ok=True)
            maps = {"neutral": ws.neutral, **ws.deltas, "age": ws.age_delta}
            mf.remove_stale_temps([folder / f"{n}.exr" for n in maps] + [folder / "wrinkle_set.json"])
            written += [image_io.save_exr(folder / f"{n}.exr", m) for n, m in maps.items()]
            meta = {"face": ob.name, "groups": ws.groups, "age_neutral": ws.age_neutral, "age_key": ws.age_key}
            atomic_write_text(folder / "wrinkle_set.json", json.dumps(meta, indent=1) + "\n")
            written.append(folder / "wrinkle_set.json")
        return written


def run(cfg: options.ExportConfig) -> dict:
    """Export; returns the summary (also written to cfg.summary_path). Frames whose outputs verify are skipped; a
    failing frame is reported and the others still run.

    Raises:
        InputFileError, ExportError: bad input before any frame (file, scene, faces, range, output folder).
    """
    t0 = time.perf_counter()
    _STOP["requested"] = False
    blend = Path(cfg.blend) if cfg.blend else Path(bpy.data.filepath)
    if cfg.blend is not None or not bpy.data.filepath:
        open_blend(blend)
    scene = bpy.data.scenes.get(cfg.scene) if cfg.scene else bpy.context.scene
    if scene is None:
        names = ", ".join(s.name for s in bpy.data.scenes)
        raise InputFileError(f"{blend.name} has no scene {cfg.scene!r}; its scenes: {names}")
    if bpy.context.window is not None:
        bpy.context.window.scene = scene
    frames = cfg.frames or FrameRange(scene.frame_start, scene.frame_end)
    if "render" in cfg.what and scene.camera is None:
        raise InputFileError(f"scene {scene.name!r} has no camera, so --what render cannot render: add one")
    job = _Job(cfg, scene, frames, mf.sha256_file(blend))  # checks the faces: nothing is written before
    options.prepare_output(cfg.out)
    say(
        f"{blend.name}: scene {scene.name!r}, faces {', '.join(o.name for o in job.faces)}, frames {frames}, "
        f"{', '.join(cfg.what)} -> {cfg.out}"
    )
    writers = {"maps": job.write_maps, "mesh": job.write_mesh, "render": job.write_render}
    done, skipped, failed, written = [], [], {}, 0
    here = scene.frame_current
    work_t = time.perf_counter()
    for i, f in enumerate(frames if job.frame_kinds else ()):  # none: only once-per-run outputs were asked for
        _check_stop()
        todo = [k for k in job.frame_kinds if not job.done(k, f"{f:04d}")]
        if not todo:
            skipped.append(f)
            continue
        t = time.perf_counter()
        try:
            scene.frame_set(f)
            dg = bpy.context.evaluated_depsgraph_get()
            for k in todo:
                files = writers[k](f, dg)
                job.manifest.write(k, f"{f:04d}", job.inputs[k], files, frame=f)
                written += len(files)
            done.append(f)
        except FRAME_ERRORS as e:
            failed[str(f)] = f"{type(e).__name__}: {e}"
            say(f"frame {f} FAILED: {e}")
        n = len(done) + len(failed)
        left = (len(frames) - i - 1) * (time.perf_counter() - work_t) / max(n, 1)
        say(f"frame {f} ({i + 1}/{len(frames)}) in {time.perf_counter() - t:.2f} s, about {left:.0f} s left")
    units_failed, units_done, units_skipped = {}, [], []
    once = []
    if "mesh" in cfg.what and cfg.mesh_format != "obj":
        once.append(("mesh", f"{frames.label}.{cfg.mesh_format}", job.write_mesh_cache))
    if "wrinkle-set" in cfg.what:
        once.append(("wrinkle-set", "all", job.write_wrinkle_sets))
    for kind, key, fn in once:
        _check_stop()
        if job.done(kind, key):
            units_skipped.append(f"{kind}_{key}")
            continue
        try:
            scene.frame_set(here)
            files = fn()
            job.manifest.write(kind, key, job.inputs[kind], files)
            written += len(files)
            units_done.append(f"{kind}_{key}")
            say(f"{kind} {key}: {len(files)} files")
        except FRAME_ERRORS as e:
            units_failed[f"{kind}_{key}"] = f"{type(e).__name__}: {e}"
            say(f"{kind} {key} FAILED: {e}")
    scene.frame_set(here)
    job.manifest.merge()
    seconds = time.perf_counter() - t0
    summary = {
        "format": "sdvae-export-summary-1",
        "ok": not failed and not units_failed,
        "blend": str(blend),
        "scene": scene.name,
        "faces": [ob.name for ob in job.faces],
        "frames": str(frames),
        "what": list(cfg.what),
        "mesh_format": cfg.mesh_format,
        "out": str(cfg.out),
        "frames_done": done,
        "frames_skipped": skipped,
        "frames_failed": failed,
        "units_done": units_done,  # once-per-run outputs: mesh caches (abc/usd), wrinkle-map sets
        "units_skipped": units_skipped,
        "units_failed": units_failed,
        "files_written": written,
        "seconds": round(seconds, 3),
        "frames_per_minute": round(len(done) / (time.perf_counter() - work_t) * 60, 2) if done else 0.0,
        "blender": bpy.app.version_string,
        "sdvae": sdvae_version(),
    }
    path = cfg.summary_path(frames)
    try:
        atomic_write_text(path, json.dumps(summary, indent=1) + "\n")
    except OSError as e:
        raise ExportError(f"cannot write the summary {path}: {e}") from None
    say(
        f"frames done {len(done)}, skipped {len(skipped)} (verified), failed {len(failed)}; once-per-run outputs "
        f"done {len(units_done)}, skipped {len(units_skipped)}, failed {len(units_failed)}; "
        f"{written} files in {seconds:.1f} s; summary {path}"
    )
    return summary
