"""Live details: every SDVAE face's map follows its identity code, age and shape keys, in the viewport, on
`frame_set`, on playback and in (animation) renders.

A face whose identity was encoded from a map keeps that map (`edit_source`) and, with its edit mode Residual (the
default there), shows source + G(z, target) - G(z, source): the map's own detail plus the model's change, the
source itself at its source state. Sampled identities are generated (`DetailRuntime.generate`: decoded at the
reference state and edited from there like a source map); Direct decodes G(z, target). `face_map` is the one
place that decides, for refreshes, handlers, renders and bakes alike.

One decode per distinct state: a face's state is (checkpoint, identity code, age, expression code, edit source);
`refresh()`
compares it with the state last written and decodes only when it changed, and the runtime caches decoded maps, so
an unchanged frame never decodes again. Handlers:

- `frame_change_pre` (scene): predicts the new frame's age and shape-key values from their F-curves (and from
  simple `var` drivers of animated controller properties, as the control rig makes) and writes that map before
  Blender evaluates the frame, so the mesh is evaluated once;
- `frame_change_post` (scene, depsgraph): reads the *evaluated* age and shape-key values (animation and drivers
  applied); when they differ from the prediction (NLA, complex drivers) it writes the exact map of that same frame
  (Blender then re-evaluates the mesh), so renders and exports always see the exact map;
- `depsgraph_update_post`: an artist moved a shape-key slider (or a driver's controller): the same refresh;
- `load_post`: a reopened file refreshes its faces (the map of its current frame);
- `save_pre`: packs the detail images (pixels written after `pack()` are not saved otherwise).
Age changes from the panel call `refresh()` directly (the property's update callback). All handlers are
persistent and registered by the add-on, so saved files reopen live.
"""

from __future__ import annotations

import logging
import time
from typing import NamedTuple

import bpy
import numpy as np
from bpy.app.handlers import persistent

from ..sdvae_addon.errors import SdvaeError
from ..sdvae_addon.model import AGE_LIMITS_YEARS
from . import face_object

log = logging.getLogger(__name__)

_RUNTIMES: dict = {}  # checkpoint name or path -> DetailRuntime
_LAST: dict = {}  # object session uid -> state key last written
_ERRORS: dict = {}  # object session uid -> last error message (shown in the panel)
_SOURCES: dict = {}  # object session uid -> (image key, source map (H, W) mm), read once per image
STATS = {"decodes": 0, "refreshes": 0, "writes": 0, "last_ms": 0.0}


def runtime(checkpoint: str = "default"):
    """The decoding runtime of a checkpoint (onnxruntime when available, torch otherwise), loaded once."""
    from ..sdvae_addon.runtime import load_runtime

    key = checkpoint or "default"
    rt = _RUNTIMES.get(key)
    if rt is None:
        rt = load_runtime(key)
        _RUNTIMES[key] = rt
    return rt


def clear() -> None:
    _RUNTIMES.clear()
    _LAST.clear()
    _ERRORS.clear()
    _SOURCES.clear()


def identity_code(ob) -> np.ndarray:
    coll = ob.sdvae.identity_code
    z = np.empty(len(coll), np.float32)
    coll.foreach_get("value", z)
    return z


def set_identity_code(ob, z) -> None:
    z = np.asarray(z, np.float32).ravel()
    coll = ob.sdvae.identity_code
    coll.clear()
    for _ in range(len(z)):
        coll.add()
    coll.foreach_set("value", z)
    _LAST.pop(ob.session_uid, None)


def has_identity(ob) -> bool:
    return len(ob.sdvae.identity_code) > 0


def _floats(coll) -> np.ndarray:
    out = np.empty(len(coll), np.float32)
    coll.foreach_get("value", out)
    return out


def _set_floats(coll, values) -> None:
    values = np.asarray(values, np.float32).ravel()
    coll.clear()
    for _ in range(len(values)):
        coll.add()
    coll.foreach_set("value", values)


# --- edits of an identity encoded from a map ------------------------------------------------------------------


class EditSource(NamedTuple):
    map_mm: np.ndarray  # (H, W) float32 mm, read-only
    code: np.ndarray  # (E,) the expression the map shows
    age_years: float


def has_edit_source(ob) -> bool:
    return ob.sdvae.source_map is not None


def edit_mode(ob) -> str:
    """ "residual" or "direct" (the runtime's names): Residual only where the face has a source map."""
    return "residual" if has_edit_source(ob) and ob.sdvae.edit_mode == "RESIDUAL" else "direct"


def edit_source(ob) -> EditSource | None:
    """The map the face's identity was encoded from and the state it shows; None for sampled identities."""
    img = ob.sdvae.source_map
    if img is None:
        return None
    key = (img.as_pointer(), img.name, tuple(img.size))
    hit = _SOURCES.get(ob.session_uid)
    if hit is None or hit[0] != key:
        m = face_object.read_map(img)
        m.setflags(write=False)
        hit = (key, m)
        _SOURCES[ob.session_uid] = hit
    return EditSource(hit[1], _floats(ob.sdvae.source_code), float(np.float32(ob.sdvae.source_age_years)))


def set_edit_source(ob, map_mm, code, age_years: float, denoise: bool = False) -> None:
    """Keep `map_mm` (mm) on the face as the source of its identity (a packed float image, saved with the file)
    with the expression code and age it shows; edits become Residual (the default where there is a source).
    `denoise`: a map measured from a scan, whose capture noise the edits take out (Denoise Source)."""
    props = ob.sdvae
    props.denoise_source = bool(denoise)
    img = face_object.new_detail_image(f"{ob.name} source", int(np.shape(map_mm)[0]))
    face_object.write_map(img, map_mm, pack=True)
    _SOURCES.pop(ob.session_uid, None)
    _set_floats(props.source_code, code)
    props.source_age_years = float(age_years)
    props.edit_mode = "RESIDUAL"
    props.source_map = img
    _LAST.pop(ob.session_uid, None)


def clear_edit_source(ob) -> None:
    """The face's identity no longer comes from a map (a sampled one replaced it): decode directly."""
    props = ob.sdvae
    img = props.source_map
    props.source_map = None
    props.source_code.clear()
    _SOURCES.pop(ob.session_uid, None)
    _LAST.pop(ob.session_uid, None)
    if img is not None and img.users == 0:
        bpy.data.images.remove(img)


def edit_snapshot(ob) -> tuple:
    p = ob.sdvae
    return (p.source_map, _floats(p.source_code), float(p.source_age_years), p.edit_mode)


def restore_edit(ob, snapshot: tuple) -> None:
    """Put back what `edit_snapshot` saw (an operator that fails leaves the face as it was)."""
    img, code, age, mode = snapshot
    p = ob.sdvae
    made = p.source_map
    p.source_map = img
    _set_floats(p.source_code, code)
    p.source_age_years = age
    p.edit_mode = mode
    _SOURCES.pop(ob.session_uid, None)
    _LAST.pop(ob.session_uid, None)
    if made is not None and made != img and made.users == 0:
        bpy.data.images.remove(made)


def _edit_key(ob) -> tuple:
    img = ob.sdvae.source_map
    if edit_mode(ob) == "direct":
        return ("direct",)
    p = ob.sdvae
    code = _floats(p.source_code).tobytes()
    return ("residual", img.as_pointer(), img.name, code, p.source_age_years, p.denoise_source)


def face_map(ob, rt, z, code, age_years: float) -> np.ndarray:
    """The face's map (mm) at an expression code and age: the residual edit of its source map (Residual, with a
    source), the decoding G(z, code, age) (Direct), else the sampled identity's generated map."""
    if not has_edit_source(ob):
        return rt.generate(z, code, age_years)
    src = edit_source(ob) if edit_mode(ob) == "residual" else None
    if src is None:
        return rt.decode(z, code, age_years)
    denoise = bool(getattr(ob.sdvae, "denoise_source", False))
    return rt.edit(src.map_mm, z, src.code, src.age_years, code, age_years, mode="residual", denoise=denoise)


def expression_code(ob, names, depsgraph=None) -> np.ndarray:
    """(E,) shape-key values in the checkpoint's expression order; evaluated (animated, driven) given a depsgraph."""
    keys = ob.data.shape_keys
    code = np.zeros(len(names), np.float32)
    if keys is None:
        return code
    if depsgraph is not None:
        keys = keys.evaluated_get(depsgraph)
    blocks = keys.key_blocks
    for k, name in enumerate(names):
        kb = blocks.get(name)
        if kb is not None and not kb.mute:
            code[k] = kb.value
    return code


def current_age(ob, depsgraph=None) -> float:
    src = ob.evaluated_get(depsgraph) if depsgraph is not None else ob
    return float(np.float32(src.sdvae.age_years))


def state(ob, depsgraph=None):
    """(runtime, z, expression code, age) of a face now."""
    rt = runtime(ob.sdvae.checkpoint)
    z = identity_code(ob)
    return rt, z, expression_code(ob, rt.expression_names, depsgraph), current_age(ob, depsgraph)


# --- predicting a frame's values before Blender evaluates it -------------------------------------------------------


class _Unpredictable(Exception):
    pass


def _fcurve(idb, path: str):
    """The F-curve animating `path` on `idb`'s action (None: not animated); NLA makes it unpredictable here."""
    ad = idb.animation_data
    if ad is None:
        return None
    if ad.use_nla and len(ad.nla_tracks):
        raise _Unpredictable
    if ad.action is None:
        return None
    from .anim import channelbag

    bag = channelbag(idb)
    return bag.fcurves.find(path) if bag is not None else None


def _driver(idb, path: str):
    ad = idb.animation_data
    return ad.drivers.find(path) if ad is not None else None


def _predict(idb, path: str, current: float, frame: float) -> float:
    """The value `idb.path` will have at `frame`: its driver (a lone `var` of an ID property), else its F-curve."""
    fcd = _driver(idb, path)
    if fcd is not None and not fcd.mute:
        d = fcd.driver
        if len(d.variables) != 1:
            raise _Unpredictable
        var = d.variables[0]
        if var.type != "SINGLE_PROP" or not (
            (d.type == "SCRIPTED" and d.expression.strip() == var.name) or d.type in ("AVERAGE", "SUM")
        ):
            raise _Unpredictable
        tgt = var.targets[0]
        if tgt.id is None or not tgt.data_path.startswith('["'):
            raise _Unpredictable
        name = tgt.data_path[2:-2]
        fc = _fcurve(tgt.id, tgt.data_path)
        if fc is not None and not fc.mute:
            value = fc.evaluate(frame)
        elif name in tgt.id.keys():
            value = float(tgt.id[name])
        else:
            raise _Unpredictable
        # A driver F-curve with keys or modifiers maps the expression's value through itself.
        return fcd.evaluate(value) if len(fcd.keyframe_points) or len(fcd.modifiers) else value
    fc = _fcurve(idb, path)
    if fc is not None and not fc.mute:
        return fc.evaluate(frame)
    return current


def predicted_state(ob, frame: float):
    """(runtime, z, code, age) expected at `frame`, or None when the animation is beyond this simple model."""
    rt = runtime(ob.sdvae.checkpoint)
    try:
        age = _predict(ob, "sdvae.age_years", ob.sdvae.age_years, frame)
        lo, hi = AGE_LIMITS_YEARS
        age = float(np.float32(min(max(age, lo), hi)))  # the property's range clamps animated values too
        code = np.zeros(len(rt.expression_names), np.float32)
        keys = ob.data.shape_keys
        if keys is not None:
            blocks = keys.key_blocks
            for k, name in enumerate(rt.expression_names):
                kb = blocks.get(name)
                if kb is None or kb.mute:
                    continue
                v = _predict(keys, f'key_blocks["{name}"].value', kb.value, frame)
                code[k] = min(max(v, kb.slider_min), kb.slider_max)
    except _Unpredictable:
        return None
    return rt, identity_code(ob), code, age


def compute_map(ob, depsgraph=None) -> np.ndarray:
    """The exact map (mm) of a face in its current (or evaluated) state (its edit mode honoured)."""
    rt, z, code, age = state(ob, depsgraph)
    return face_map(ob, rt, z, code, age)


def is_live(ob) -> bool:
    return bool(
        ob is not None
        and ob.type == "MESH"
        and ob.sdvae.is_face
        and ob.sdvae.live
        and has_identity(ob)
        and face_object.detail_image(ob) is not None
    )


def refresh(ob, depsgraph=None, force: bool = False, frame: float | None = None) -> bool:
    """Decode and write the face's map if its state changed since the last write; True when it wrote.

    With `frame`, the state is the one predicted for that frame (frame_change_pre); nothing is written when it
    cannot be predicted (the post handler then writes the exact map)."""
    if not is_live(ob):
        return False
    t0 = time.perf_counter()
    if frame is not None:
        predicted = predicted_state(ob, frame)
        if predicted is None:
            return False
        rt, z, code, age = predicted
    else:
        rt, z, code, age = state(ob, depsgraph)
    key = (ob.sdvae.checkpoint, z.tobytes(), code.tobytes(), age, _edit_key(ob))
    uid = ob.session_uid
    STATS["refreshes"] += 1
    if not force and _LAST.get(uid) == key:
        _ERRORS.pop(uid, None)  # the state is readable again (e.g. a checkpoint name fixed back)
        return False
    before = rt.decodes
    m = face_map(ob, rt, z, code, age)
    STATS["decodes"] += rt.decodes - before
    face_object.write_map(own_image(ob), m, pack=False)
    _LAST[uid] = key
    STATS["writes"] += 1
    _ERRORS.pop(uid, None)
    STATS["last_ms"] = (time.perf_counter() - t0) * 1e3
    return True


def own_image(ob):
    """The face's detail image, copied first when another face uses the same one (a duplicated face shares its
    image and texture with the original, and the two would overwrite each other's maps)."""
    img = face_object.detail_image(ob)
    others = [
        o
        for o in bpy.data.objects
        if o is not ob and o.type == "MESH" and o.sdvae.is_face and face_object.detail_image(o) == img
    ]
    if not others:
        return img
    copy = img.copy()
    copy.name = f"{ob.name} detail"
    ob.sdvae.image = copy
    mod = ob.modifiers.get(face_object.DISPLACE_NAME)
    if mod is not None and mod.texture is not None:
        tex = mod.texture.copy()
        tex.image = copy
        mod.texture = tex
    return copy


def scene_enabled(scene) -> bool:
    return bool(getattr(scene, "sdvae_live_details", True))


def refresh_scene(scene, depsgraph=None, force: bool = False, frame: float | None = None) -> int:
    """Refresh every live face in the scene; errors are kept per object (a handler must never raise)."""
    if scene is None or not scene_enabled(scene):
        return 0
    n = 0
    for ob in scene.objects:
        if ob.type != "MESH" or not ob.sdvae.is_face:
            continue
        try:
            n += refresh(ob, depsgraph, force, frame)
        except Exception as e:  # noqa: BLE001 - a handler must never raise into Blender; the panel shows it
            set_error(ob, e)
    return n


def last_error(ob) -> str:
    return _ERRORS.get(ob.session_uid, "")


def set_error(ob, e: BaseException) -> None:
    """Keep an error for the face's panel (the project's errors by their message, others with their type)."""
    _ERRORS[ob.session_uid] = str(e) if isinstance(e, SdvaeError) else f"{type(e).__name__}: {e}"
    log.warning("SDVAE details of %s: %s", ob.name, e)


# --- handlers ---------------------------------------------------------------------------------------------------


@persistent
def on_frame_change_pre(scene, *_args):
    refresh_scene(scene, frame=scene.frame_current + scene.frame_subframe)


@persistent
def on_frame_change_post(scene, depsgraph=None):
    refresh_scene(scene, depsgraph)


@persistent
def on_depsgraph_update_post(scene, depsgraph=None):
    if depsgraph is None or not scene_enabled(scene):
        return
    # Only react to updates of faces or of their shape keys (a slider, a driver's controller).
    touched = False
    for upd in depsgraph.updates:
        idb = upd.id
        if isinstance(idb, bpy.types.Key) or (isinstance(idb, bpy.types.Object) and idb.sdvae.is_face):
            touched = True
            break
    if touched:
        refresh_scene(scene, depsgraph)


_MSGBUS_OWNER = object()


def _on_shape_key_value():
    """A shape-key slider moved in the UI: the message bus tells before the depsgraph evaluates, so the map is
    written first and the mesh is evaluated once (depsgraph_update_post stays the fallback; equal states never
    decode twice)."""
    context = bpy.context
    scene = getattr(context, "scene", None)
    if scene is not None:
        refresh_scene(scene)


def subscribe_msgbus() -> None:
    bpy.msgbus.clear_by_owner(_MSGBUS_OWNER)
    bpy.msgbus.subscribe_rna(
        key=(bpy.types.ShapeKey, "value"), owner=_MSGBUS_OWNER, args=(), notify=_on_shape_key_value
    )


@persistent
def on_load_post(*_args):
    subscribe_msgbus()  # file loads clear message-bus subscriptions
    _LAST.clear()
    _ERRORS.clear()
    _SOURCES.clear()
    scene = bpy.context.scene
    if scene is not None:
        refresh_scene(scene, bpy.context.evaluated_depsgraph_get(), force=True)


@persistent
def on_render_init(scene, *_args):
    # Handlers write the detail images from the render thread: lock the interface so the viewport does not read
    # them meanwhile (Blender's advice for handlers that change data during renders).
    if any(o.type == "MESH" and o.sdvae.is_face for o in scene.objects):
        scene.render.use_lock_interface = True


@persistent
def on_save_pre(*_args):
    for ob in bpy.data.objects:
        if ob.type == "MESH" and ob.sdvae.is_face:
            img = face_object.detail_image(ob)
            # Pack only what changed since the last pack: re-packing a clean packed image reloads it as empty.
            if img is not None and img.has_data and (img.is_dirty or img.packed_file is None):
                img.pack()


HANDLERS = (
    ("frame_change_pre", on_frame_change_pre),
    ("frame_change_post", on_frame_change_post),
    ("depsgraph_update_post", on_depsgraph_update_post),
    ("load_post", on_load_post),
    ("render_init", on_render_init),
    ("save_pre", on_save_pre),
)


def register_handlers() -> None:
    subscribe_msgbus()
    for name, fn in HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        for h in [h for h in lst if _same(h, fn)]:
            lst.remove(h)  # a reloaded add-on must not run its old handlers too
        lst.append(fn)


def unregister_handlers() -> None:
    bpy.msgbus.clear_by_owner(_MSGBUS_OWNER)
    for name, fn in HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        for h in [h for h in lst if _same(h, fn)]:
            lst.remove(h)
    clear()


def _same(h, fn) -> bool:
    return getattr(h, "__name__", "") == fn.__name__ and getattr(h, "__module__", "") == fn.__module__
