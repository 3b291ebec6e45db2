"""Generate details on an SDVAE face: an identity from the prior, from a map file, or the stored code; then the map
follows age and shape keys live (bridge.live)."""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from ..sdvae_addon.errors import SdvaeError
from ..sdvae_addon.model import AGE_LIMITS_YEARS


def face_poll(cls, context, need_identity: bool = False) -> bool:
    ob = context.active_object
    if ob is None or ob.type != "MESH" or not ob.sdvae.is_face:
        cls.poll_message_set("Select a face made by Add > Mesh > SDVAE Face")
        return False
    if context.mode != "OBJECT":
        cls.poll_message_set("Switch to Object Mode")
        return False
    if need_identity and len(ob.sdvae.identity_code) == 0:
        cls.poll_message_set("Generate details first (the face has no identity code)")
        return False
    return True


class SDVAE_OT_generate(bpy.types.Operator):
    bl_idname = "sdvae.generate"
    bl_label = "Generate Details"
    bl_description = (
        "Decode a detail map for the active face from an identity code: drawn from the model's prior, encoded "
        "from a displacement map file, or the code stored on the face"
    )
    bl_options = {"REGISTER", "UNDO"}

    source: EnumProperty(
        name="Identity",
        items=(
            ("PRIOR", "Random", "Draw an identity from the checkpoint's latent prior (seeded)"),
            ("FILE", "From Map", "Encode a displacement map file (EXR in mm, or FaceScape 16-bit PNG)"),
            ("STORED", "Stored Code", "Decode the identity code already stored on the face"),
        ),
        default="PRIOR",
    )
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed of the random identity")
    filepath: StringProperty(name="Map File", subtype="FILE_PATH", description="EXR (mm) or 16-bit PNG map")
    strength: FloatProperty(name="Strength", default=1.0, soft_min=0.0, soft_max=3.0, description="Detail multiplier")
    map_age: FloatProperty(
        name="Map Age",
        default=0.0,
        min=AGE_LIMITS_YEARS[0],
        max=AGE_LIMITS_YEARS[1],
        description="Age in years of the person in the map file (0: the face's age); residual edits start there",
    )
    map_expression: StringProperty(
        name="Map Expression",
        default="",
        description="Expression the map file shows, as name=value,... (empty: neutral); residual edits start there",
    )

    @classmethod
    def poll(cls, context):
        return face_poll(cls, context)

    filter_glob: StringProperty(default="*.exr;*.png", options={"HIDDEN"})

    def invoke(self, context, event):
        props = context.active_object.sdvae
        if not self.properties.is_property_set("seed"):
            self.seed = props.seed
        if not self.properties.is_property_set("strength"):
            self.strength = props.detail_strength
        if self.source == "FILE" and not self.filepath:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def execute(self, context):
        from ..bridge import face_object, image_io, live
        from ..sdvae_addon.corpus.expressions import parse_expression_arg
        from ..sdvae_addon.runtime import resize_map

        ob = context.active_object
        props = ob.sdvae
        wm = context.window_manager
        wm.progress_begin(0, 3)
        old_code = live.identity_code(ob)
        restored = None
        old_edit = live.edit_snapshot(ob)
        try:
            rt = live.runtime(props.checkpoint)
            wm.progress_update(1)
            if self.source == "PRIOR":
                z = rt.sample(self.seed)
            elif self.source == "FILE":
                if not self.filepath:
                    self.report({"ERROR"}, "Choose a map file to encode (EXR in mm or 16-bit PNG)")
                    return {"CANCELLED"}
                source_map = resize_map(image_io.load_map(self.filepath), rt.size)
                source_code = parse_expression_arg(self.map_expression, rt.expression_names)
                z = rt.encode(source_map)
            else:
                if not len(props.identity_code):
                    self.report({"ERROR"}, "This face has no stored identity code: generate from Random or a map")
                    return {"CANCELLED"}
                z = old_code
            if len(z) != rt.latent:
                self.report({"ERROR"}, f"The stored code has {len(z)} entries; {props.checkpoint} needs {rt.latent}")
                return {"CANCELLED"}
            wm.progress_update(2)
            img = face_object.detail_image(ob)
            if img is None:
                self.report({"ERROR"}, f"{ob.name} has no detail image (its Displace modifier was removed?)")
                return {"CANCELLED"}
            # Nothing displaces without the modifier: put it back rather than report success on nothing.
            restored = face_object.restore_displace(ob, self.strength)
            live.set_identity_code(ob, z)
            if self.source == "FILE":  # residual edits keep this map's own detail
                live.set_edit_source(ob, source_map, source_code, self.map_age or props.age_years)
            elif self.source == "PRIOR":
                live.clear_edit_source(ob)
            if self.source == "PRIOR":
                props.seed = self.seed
            props.detail_strength = self.strength
            props.live = True
            live.refresh(ob, force=True)
        except SdvaeError as e:
            if len(old_code):
                live.set_identity_code(ob, old_code)
            live.restore_edit(ob, old_edit)
            if restored is not None:
                bpy.data.textures.remove(restored.texture)
                ob.modifiers.remove(restored)
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        if restored is not None:
            self.report(
                {"WARNING"}, f"{ob.name} had no Displace modifier (deleted?): restored it, so the map displaces"
            )
        what = {"PRIOR": f"seed {self.seed}", "FILE": bpy.path.basename(self.filepath), "STORED": "stored code"}
        self.report({"INFO"}, f"Details for {ob.name} from {what[self.source]} ({rt.backend})")
        return {"FINISHED"}


class SDVAE_OT_add_control_rig(bpy.types.Operator):
    bl_idname = "sdvae.add_control_rig"
    bl_label = "Add Control Rig"
    bl_description = (
        "Add an empty whose custom properties (age and every expression) drive the face's shape keys and age "
        "through simple-expression drivers: keyframe the controller, render anywhere"
    )
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not face_poll(cls, context):
            return False
        if context.active_object.sdvae.controller is not None:
            cls.poll_message_set("This face already has a control rig")
            return False
        return True

    def execute(self, context):
        from ..bridge import rig

        ob = context.active_object
        try:
            ctrl = rig.add_control_rig(context, ob)
        except SdvaeError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{ctrl.name}: age and {len(ctrl.keys()) - 1} expressions drive {ob.name}")
        return {"FINISHED"}


class SDVAE_OT_import_expression(bpy.types.Operator):
    bl_idname = "sdvae.import_expression"
    bl_label = "Import Performance"
    bl_description = (
        "Keyframe a performance: a Live Link Face CSV (ARKit blendshapes) or a plain CSV/JSON of expression "
        "coefficients, on the control rig when there is one, else on the shape keys"
    )
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.csv;*.json", options={"HIDDEN"})
    start_frame: IntProperty(name="Start Frame", default=1, description="Scene frame of the first sample")
    source_fps: FloatProperty(
        name="Source FPS", default=0.0, min=0.0, description="Capture rate (0: from the file, or inferred)"
    )
    target: EnumProperty(
        name="Keyframe",
        items=(
            ("AUTO", "Automatic", "The control rig if the face has one, else the shape keys"),
            ("CONTROLLER", "Control Rig", "The controller's custom properties"),
            ("SHAPE_KEYS", "Shape Keys", "The face's shape-key values"),
        ),
        default="AUTO",
    )
    set_frame_range: bpy.props.BoolProperty(name="Set Frame Range", default=True)

    @classmethod
    def poll(cls, context):
        return face_poll(cls, context)

    def invoke(self, context, event):
        self.start_frame = context.scene.frame_start
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..bridge import rig
        from ..sdvae_addon.animation.performance import read_performance

        ob = context.active_object
        names = tuple(rig.expression_names(ob))
        try:
            perf = read_performance(bpy.path.abspath(self.filepath), names, fps=self.source_fps or None)
            blocks = ob.data.shape_keys.key_blocks
            lo = [blocks[n].slider_min for n in perf.names]
            hi = [blocks[n].slider_max for n in perf.names]
            perf, clamped = perf.clamped(lo, hi)  # the face model's range: the shape keys' slider range
            scene = context.scene
            fps = scene.render.fps / scene.render.fps_base
            frames, values = perf.keyframes(fps, self.start_frame)
            first, last = perf.frame_range(fps, self.start_frame)
            target = self.target
            ctrl = ob.sdvae.controller
            if target == "AUTO":
                target = "CONTROLLER" if ctrl is not None else "SHAPE_KEYS"
            if target == "CONTROLLER" and ctrl is None:
                self.report({"ERROR"}, "This face has no control rig: add one or keyframe the shape keys")
                return {"CANCELLED"}
            for k, name in enumerate(perf.names):
                if target == "CONTROLLER":
                    rig.set_keyframes(ctrl, f'["{name}"]', frames, values[:, k])
                else:
                    rig.set_keyframes(ob.data.shape_keys, f'key_blocks["{name}"].value', frames, values[:, k])
        except (SdvaeError, ValueError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if self.set_frame_range:
            scene.frame_start, scene.frame_end = first, last
        ignored = (
            f"; ignored {', '.join(perf.ignored[:4])}{'...' if len(perf.ignored) > 4 else ''}" if perf.ignored else ""
        )
        if clamped:
            self.report(
                {"WARNING"},
                f"clamped {clamped} values of {perf.source} to the face's range (its shape keys' slider range)",
            )
        self.report(
            {"INFO"},
            f"{len(frames)} samples x {len(perf.names)} expressions at {perf.fps:g} fps -> frames "
            f"{first}-{last}{ignored}",
        )
        return {"FINISHED"}


classes = (SDVAE_OT_generate, SDVAE_OT_add_control_rig, SDVAE_OT_import_expression)
