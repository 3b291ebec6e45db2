"""Fit to Photo and Track Video in Blender: the fit's camera as a Blender camera with the photo (or the clip) as its
background, and the SDVAE face placed, posed and expressed as fitted (keyframed per frame for a track).

World coordinates are the fit's camera space turned to Blender's axes (`units.cm_to_blender`: x right, the
camera's -z forward becomes +Y, its y up becomes +Z), so the camera sits at the origin looking along +Y.
Everything is created first and linked last; on failure what was made is removed and the scene's render size,
camera and frame range are put back.
"""

from __future__ import annotations

import contextlib

import bpy
import numpy as np
from mathutils import Matrix

from ..sdvae_addon.errors import InputFileError
from . import face_object, live, rig
from .units import blender_units_per_cm

# model cm (Y up, +Z out of the face) or camera space (y up, looking along -z) -> Blender axes (Z up)
AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
SENSOR_MM = 36.0  # the fit's focal lengths are 36 mm-equivalent on the picture's longer side


def face_matrix(rotation: np.ndarray, translation_cm: np.ndarray, scale_length: float = 1.0) -> np.ndarray:
    """(4, 4) the face object's matrix: its local coordinates (the model in Blender axes, scene units) -> world
    (the fit's camera space in Blender axes): A R Aᵀ and A t in scene units."""
    m = np.eye(4)
    m[:3, :3] = AXES @ np.asarray(rotation, np.float64) @ AXES.T
    m[:3, 3] = AXES @ np.asarray(translation_cm, np.float64) * blender_units_per_cm(scale_length)
    return m


def _check_camera(camera: dict) -> dict:
    try:
        out = {k: float(camera[k]) for k in ("focal_px", "cx_px", "cy_px")}
        out.update(width=int(camera["width"]), height=int(camera["height"]))
    except (KeyError, TypeError, ValueError) as e:
        raise InputFileError(
            f"the fit's camera is incomplete ({e}): expected focal_px, cx_px, cy_px, width, height"
        ) from None
    if out["width"] < 1 or out["height"] < 1 or not out["focal_px"] > 0:
        raise InputFileError(f"the fit's camera is invalid: {camera}")
    return out


def camera_data(name: str, camera: dict) -> bpy.types.Camera:
    """A camera datablock matching the fit's pinhole: 36 mm sensor on the longer side, its principal point by
    shift (0 for the picture's centre)."""
    c = _check_camera(camera)
    cam = bpy.data.cameras.new(name)
    longer = max(c["width"], c["height"])
    cam.sensor_fit = "HORIZONTAL" if c["width"] >= c["height"] else "VERTICAL"
    cam.sensor_width = cam.sensor_height = SENSOR_MM
    cam.lens = c["focal_px"] / longer * SENSOR_MM
    cam.shift_x = -(c["cx_px"] - c["width"] / 2) / longer
    cam.shift_y = (c["cy_px"] - c["height"] / 2) / longer
    cam.clip_start, cam.clip_end = 0.01, 100.0
    cam.show_background_images = True
    return cam


@contextlib.contextmanager
def scene_restored_on_failure(context):
    """Undo this module's scene edits (render size, active camera, frame range, selection) when the body raises."""
    scene, vl = context.scene, context.view_layer
    r = scene.render
    saved = (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y,
             scene.camera, scene.frame_start, scene.frame_end, vl.objects.active,
             list(vl.objects.selected))  # fmt: skip
    try:
        yield
    except BaseException:
        (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y, scene.camera,
         scene.frame_start, scene.frame_end, active, selected) = saved  # fmt: skip
        for o in list(vl.objects.selected):
            o.select_set(False)
        for o in selected:
            o.select_set(True)
        vl.objects.active = active
        raise


def _new_camera(context, name: str, camera: dict):
    """The camera object at the world origin (camera space = world in Blender axes), made the scene's camera,
    and the render size set to the picture's."""
    c = _check_camera(camera)
    data = camera_data(name, c)
    ob = bpy.data.objects.new(name, data)
    m = np.eye(4)
    m[:3, :3] = AXES
    ob.matrix_world = Matrix(m.tolist())
    scene = context.scene
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = c["width"], c["height"], 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    return ob


def _identity_code(context, ob, params: dict, checkpoint: str, seed: int) -> None:
    """The face's SDVAE identity code: the fit's (`z_id`, once the photo detail step gives one), else the
    checkpoint prior's sample `seed`; live details on."""
    rt = live.runtime(checkpoint)
    z = np.asarray(params["z_id"], np.float32) if params.get("z_id") is not None else rt.sample(seed)
    ob.sdvae.checkpoint = checkpoint
    live.set_identity_code(ob, z)
    ob.sdvae.live = True


def _expression_vector(model, expression) -> np.ndarray:
    """(E,) from a dict name -> value (photo params) or a list in the model's order (track frames)."""
    if isinstance(expression, dict):
        return np.array([float(expression.get(n, 0.0)) for n in model.expression_names])
    e = np.asarray(expression, np.float64)
    if e.shape != (model.num_expressions,):
        raise InputFileError(f"expected {model.num_expressions} expression values, got {e.shape}")
    return e


def _remove(created) -> None:
    for coll, block in reversed(created):
        with contextlib.suppress(ReferenceError):
            if block.name in coll:
                coll.remove(block)


def _remove_animated_face(ob, materials_before) -> None:
    """remove_face, and the actions its keyframes made."""
    from .scan_fit import remove_face

    owners = [idb for idb in (ob, ob.data.shape_keys) if idb is not None and idb.animation_data is not None]
    actions = [idb.animation_data.action for idb in owners if idb.animation_data.action is not None]
    remove_face(ob, materials_before)
    for a in actions:
        if a.users == 0:
            bpy.data.actions.remove(a)


def _link(context, objects, active) -> None:
    for ob in objects:
        context.collection.objects.link(ob)
    for o in context.view_layer.objects.selected:
        o.select_set(False)
    active.select_set(True)
    context.view_layer.objects.active = active


def load_photo(path) -> bpy.types.Image:
    """The photo as an image datablock (an already loaded one is reused)."""
    try:
        return bpy.data.images.load(str(path), check_existing=True)
    except RuntimeError as e:
        raise InputFileError(f"{path}: Blender cannot load this picture ({e})") from None


def photo_source(image: bpy.types.Image):
    """What the core's photo fit reads for an image datablock: its file when it has one on disk (EXIF
    orientation, 16-bit and CMYK handled by the core's loader), else its pixels as (H, W, 3) uint8 sRGB."""
    from pathlib import Path

    if image.source == "FILE" and image.packed_file is None and image.filepath:
        p = Path(bpy.path.abspath(image.filepath, library=image.library))
        if p.is_file():
            return p
    w, h = image.size
    if w < 1 or h < 1:
        raise InputFileError(f"image {image.name!r} has no pixels (size {w}x{h})")
    px = np.empty(w * h * image.channels, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(h, w, image.channels)[::-1]  # Blender's rows start at the bottom
    rgb = px[..., :3] if image.channels >= 3 else np.repeat(px[..., :1], 3, axis=2)
    if image.is_float:  # float buffers hold linear values: encode to sRGB as the fit expects
        rgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.clip(rgb, 0, None), 1 / 2.4) - 0.055)
    return np.ascontiguousarray(np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8))


def create_photo_face(context, model, params: dict, image: bpy.types.Image | None, *, checkpoint: str = "default",
                      seed: int = 0, level: int = 1, name: str = "Photo SDVAE") -> tuple:  # fmt: skip
    """The face (identity in the mesh, expression on its shape keys, age, pose) and its camera with `image` as
    background, from a photo fit's params (params.json's layout). Returns (face, camera); nothing is left behind
    when it fails."""
    try:
        identity = np.asarray(params["identity"], np.float32)
        rotation = np.asarray(params["pose"]["rotation"], np.float64)
        translation = np.asarray(params["pose"]["translation_cm"], np.float64)
        expression = _expression_vector(model, params["expression"])
        age = float(params.get("age_years", 40.0))
        camera = params["camera"]
    except (KeyError, TypeError, ValueError) as e:
        raise InputFileError(
            f"not a photo fit's parameters (params.json of fit-image): {type(e).__name__} {e}"
        ) from None
    if identity.shape != (model.num_identities,) or rotation.shape != (3, 3) or translation.shape != (3,):
        raise InputFileError(f"photo fit parameters of the wrong shape: identity {identity.shape}, rotation "
                             f"{rotation.shape}, translation {translation.shape}")  # fmt: skip
    created, materials_before = [], {m.name for m in bpy.data.materials}
    with scene_restored_on_failure(context):
        try:
            cam = _new_camera(context, f"{name} Camera", camera)
            created += [(bpy.data.cameras, cam.data), (bpy.data.objects, cam)]
            if image is not None:
                bg = cam.data.background_images.new()
                bg.source, bg.image, bg.alpha, bg.display_depth = "IMAGE", image, 1.0, "BACK"
            ob = face_object.build_face_object(context, model, name=name, level=level, identity=identity)
            try:
                sl = face_object.scale_length(context.scene)
                ob.matrix_world = Matrix(face_matrix(rotation, translation, sl).tolist())
                keys = ob.data.shape_keys.key_blocks
                for k, v in zip(model.expression_names, expression, strict=True):
                    keys[k].value = float(np.clip(v, keys[k].slider_min, keys[k].slider_max))
                ob.sdvae.age_years = age
                _identity_code(context, ob, params, checkpoint, seed)
                live.refresh(ob, force=True)
            except BaseException:
                from .scan_fit import remove_face

                remove_face(ob, materials_before)
                raise
            _link(context, [cam], ob)
            context.scene.camera = cam
        except BaseException:
            _remove(created)
            raise
    return ob, cam


def create_tracked_face(context, model, track: dict, clip_path: str | None = None, *, start_frame: int = 1,
                        checkpoint: str = "default", seed: int = 0, level: int = 1,
                        name: str = "Tracked SDVAE") -> tuple:  # fmt: skip
    """The face with its pose, expression (shape keys) and age keyframed on every tracked frame, and the track's
    camera with the clip as background; video frame f is scene frame start_frame + f - first. Returns (face,
    camera, (first scene frame, last))."""
    try:
        frames = track["frames"]
        identity = np.asarray(track["identity"], np.float32)
        video_frames = np.array([int(f["frame"]) for f in frames])
        rv = np.array([f["axis_angle_rad"] for f in frames], np.float64).reshape(-1, 3)
        tr = np.array([f["translation_cm"] for f in frames], np.float64).reshape(-1, 3)
        ex = np.array([_expression_vector(model, f["expression"]) for f in frames]).reshape(len(frames), -1)
        ages = np.array([float(f.get("age_years", track.get("age_years", 40.0))) for f in frames])
        camera = track["camera"]
    except (KeyError, TypeError, ValueError) as e:
        raise InputFileError(f"not a track's parameters (params.json of `track`): {type(e).__name__} {e}") from None
    if not len(frames) or identity.shape != (model.num_identities,):
        raise InputFileError(f"a track needs frames and {model.num_identities} identity values")
    from scipy.spatial.transform import Rotation

    scene_frames = (start_frame + video_frames - video_frames[0]).astype(np.float64)
    sl = face_object.scale_length(context.scene)
    mats = [face_matrix(Rotation.from_rotvec(r).as_matrix(), t, sl) for r, t in zip(rv, tr, strict=True)]
    quats = Rotation.from_matrix(np.array([m[:3, :3] for m in mats])).as_quat()[:, [3, 0, 1, 2]]  # w x y z
    for i in range(1, len(quats)):  # one hemisphere: no flips between keys
        if quats[i] @ quats[i - 1] < 0:
            quats[i] = -quats[i]
    created, materials_before = [], {m.name for m in bpy.data.materials}
    scene = context.scene
    with scene_restored_on_failure(context):
        try:
            cam = _new_camera(context, f"{name} Camera", camera)
            created += [(bpy.data.cameras, cam.data), (bpy.data.objects, cam)]
            if clip_path:
                try:
                    clip = bpy.data.movieclips.load(clip_path)
                except RuntimeError as e:
                    raise InputFileError(f"{clip_path}: Blender cannot load the clip ({e})") from None
                created.append((bpy.data.movieclips, clip))
                clip.frame_start = int(start_frame - video_frames[0])  # clip frame 1 is the video's frame 0
                bg = cam.data.background_images.new()
                bg.source, bg.clip, bg.alpha, bg.display_depth = "MOVIE_CLIP", clip, 1.0, "BACK"
                bg.use_camera_clip = False
            ob = face_object.build_face_object(context, model, name=name, level=level, identity=identity)
            try:
                ob.rotation_mode = "QUATERNION"
                for i in range(3):
                    rig.set_keyframes(ob, "location", scene_frames, [m[i, 3] for m in mats], index=i)
                for i in range(4):
                    rig.set_keyframes(ob, "rotation_quaternion", scene_frames, quats[:, i], index=i)
                keys = ob.data.shape_keys
                for k, n in enumerate(model.expression_names):
                    kb = keys.key_blocks[n]
                    rig.set_keyframes(keys, f'key_blocks["{n}"].value', scene_frames,
                                      np.clip(ex[:, k], kb.slider_min, kb.slider_max))  # fmt: skip
                rig.set_keyframes(ob, "sdvae.age_years", scene_frames, ages)
                _identity_code(context, ob, track, checkpoint, seed)
                scene.frame_start, scene.frame_end = int(scene_frames[0]), int(scene_frames[-1])
                scene.frame_set(int(scene_frames[0]))
                live.refresh(ob, force=True)
            except BaseException:
                _remove_animated_face(ob, materials_before)
                raise
            _link(context, [cam], ob)
            scene.camera = cam
        except BaseException:
            _remove(created)
            raise
    return ob, cam, (int(scene_frames[0]), int(scene_frames[-1]))
