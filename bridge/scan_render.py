"""Render a mesh in grey Workbench shading through orthographic cameras, for automatic scan landmarks.

Blender layer, but on purpose free of the core's imports (bpy and numpy only): the core's landmark detector
(`sdvae_addon/fit/landmarks.py`) loads this file by path when it runs outside Blender (the `bpy` module is Blender),
and the operator passes `render_views` in directly. Everything it adds to `bpy.data` (a scene, a mesh, an object,
a camera, a world) is removed again in `finally`, so the user's file is left as it was.

Camera convention (the core's `OrthoView`): `view_from_scan` (4, 4) maps scan coordinates to view coordinates
(x right, y up, the camera on +z looking along -z); the picture spans x, y in [-half_extent, half_extent].
"""

from __future__ import annotations

import os
import tempfile

import bpy
import numpy as np

_BACKGROUND = (0.05, 0.05, 0.05)
_SURFACE = (0.8, 0.8, 0.8)


def render_views(vertices: np.ndarray, faces: np.ndarray, views, size_px: int = 512) -> list[np.ndarray]:
    """One (size_px, size_px, 3) uint8 RGB picture (row 0 at the top) per view.

    Args:
        vertices: (N, 3) float, the scan's coordinates (any unit).
        faces: (F, 3) int triangles.
        views: objects with `.view_from_scan` (4, 4) and `.half_extent` (same unit as vertices).
        size_px: the square picture's side.
    """
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    prior_window_scene = bpy.context.window.scene if bpy.context.window is not None else None
    scene = bpy.data.scenes.new(".sdvae_scan_render")
    mesh = bpy.data.meshes.new(".sdvae_scan_render")
    cam_data = bpy.data.cameras.new(".sdvae_scan_render")
    world = bpy.data.worlds.new(".sdvae_scan_render")
    ob = cam = None
    folder = tempfile.mkdtemp(prefix="sdvae-scan-render-")
    try:
        mesh.vertices.add(len(vertices))
        mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
        n = len(faces)
        mesh.loops.add(3 * n)
        mesh.loops.foreach_set("vertex_index", faces.ravel())
        mesh.polygons.add(n)
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n, 3, dtype=np.int32))
        mesh.update(calc_edges=True)
        mesh.validate(clean_customdata=False)
        mesh.shade_smooth()
        ob = bpy.data.objects.new(".sdvae_scan_render", mesh)
        cam = bpy.data.objects.new(".sdvae_scan_render_camera", cam_data)
        scene.collection.objects.link(ob)
        scene.collection.objects.link(cam)
        scene.camera = cam
        world.color = _BACKGROUND
        scene.world = world
        _setup_scene(scene, size_px)
        cam_data.type = "ORTHO"
        out = []
        for i, view in enumerate(views):
            m = np.asarray(view.view_from_scan, dtype=np.float64)
            # The mesh moves into view space; the camera stays on +z looking along -z (Blender's camera axis).
            co = vertices @ m[:3, :3].T + m[:3, 3]
            mesh.vertices.foreach_set("co", co.astype(np.float32).ravel())
            mesh.update()
            depth = float(np.ptp(co[:, 2])) + 1.0
            cam.location = (0.0, 0.0, float(co[:, 2].max()) + 0.1 * depth + 1e-3)
            cam.rotation_euler = (0.0, 0.0, 0.0)
            cam_data.ortho_scale = 2.0 * float(view.half_extent)
            cam_data.clip_start = 1e-4 * depth
            cam_data.clip_end = 3.0 * depth + 1.0
            path = os.path.join(folder, f"view{i:02d}.png")
            scene.render.filepath = path
            with bpy.context.temp_override(scene=scene):
                bpy.ops.render.render(write_still=True, scene=scene.name)
            out.append(_read_png(path, size_px))
        return out
    finally:
        for block, coll in ((ob, bpy.data.objects), (cam, bpy.data.objects)):
            if block is not None:
                coll.remove(block)
        bpy.data.meshes.remove(mesh)
        bpy.data.cameras.remove(cam_data)
        bpy.data.worlds.remove(world)
        bpy.data.scenes.remove(scene)
        if prior_window_scene is not None and bpy.context.window.scene != prior_window_scene:
            bpy.context.window.scene = prior_window_scene
        for name in os.listdir(folder):
            os.remove(os.path.join(folder, name))
        os.rmdir(folder)


def _setup_scene(scene, size_px: int) -> None:
    r = scene.render
    r.engine = "BLENDER_WORKBENCH"
    r.resolution_x = r.resolution_y = size_px
    r.resolution_percentage = 100
    r.film_transparent = False
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    r.image_settings.color_depth = "8"
    scene.display_settings.display_device = "sRGB"
    scene.view_settings.view_transform = "Standard"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "SINGLE"
    shading.single_color = _SURFACE
    shading.show_cavity = False
    shading.show_shadows = False
    shading.show_specular_highlight = False
    shading.show_backface_culling = False
    scene.display.render_aa = "FXAA"  # 0.3 s a 512² picture here; 8 samples take 0.9 s


def _read_png(path: str, size_px: int) -> np.ndarray:
    img = bpy.data.images.load(path, check_existing=False)
    try:
        px = np.empty(size_px * size_px * 4, np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    # Blender's row 0 is the picture's bottom; pixels are display-referred 0..1 from the 8-bit PNG.
    rgb = px.reshape(size_px, size_px, 4)[::-1, :, :3]
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
