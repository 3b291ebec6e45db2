"""What a synthetic photo of an ICT face needs to look like a photo to a face detector (bpy-free).

A bare ICT head rendered opaque shows no eyes (its eye-occlusion, lacrimal-fluid and eye-blend shells are meant to
be blended over the eyeballs, and the eyeballs carry no iris) and no eyebrows. MediaPipe then guesses where eyes and
brows are, and guesses differently under every light and pose: on `eval-fit image`'s renders its brow points sat
7-17 px below the brow landmarks of ~230 px wide faces. Real photos have both, so the renders that evaluate photo
fitting (`evaluate_image`) and the renders that derive the photo landmark table (`scripts/build_landmark_table.py
--photo`) draw them:

- `eye_colours`: per-vertex colours of the eyeballs (sclera, iris, pupil by the angle from each eyeball's axis,
  so they follow the eyeLook blendshapes) and dark eyelashes;
- `hidden_polygons`: the overlay shells, left out;
- `paint_face`: eyebrows (a dark band under the 68 brow landmarks' UV polyline, thicker inside, broken by hair
  streaks) and a lip tint, painted into the albedo texture of the unit UV tile.
"""

from __future__ import annotations

import numpy as np

from ..corpus.anatomy import BROW_L, BROW_R, LIPS_OUTER, landmark_uvs, polyline_distance

OVERLAY_PARTS = (
    "lacrimal_fluid_left", "lacrimal_fluid_right", "eye_blend_left", "eye_blend_right",
    "eye_occlusion_left", "eye_occlusion_right",
)  # fmt: skip
PUPIL_DEG, IRIS_DEG = 8.0, 21.0  # half-angles from the eyeball's axis (ICT's eyeballs: about 1.6 cm radius)
SCLERA_RGB = np.array([0.72, 0.68, 0.64])
PUPIL_RGB = np.array([0.02, 0.02, 0.02])
LASH_RGB = np.array([0.03, 0.025, 0.02])
IRIS_RGB = np.array(
    [[0.10, 0.05, 0.02], [0.18, 0.10, 0.04], [0.12, 0.10, 0.05], [0.10, 0.16, 0.22], [0.12, 0.14, 0.10]]
)  # dark brown, brown, hazel, blue, grey-green (linear)
BROW_RGB = np.array([[0.02, 0.015, 0.01], [0.05, 0.03, 0.015], [0.10, 0.06, 0.03], [0.25, 0.17, 0.09]])
BROW_THICK_UV = (0.032, 0.016)  # brow height in v, inner end to tail (about 1.4 and 0.7 cm on the forehead)


def _part_range(model, name: str) -> np.ndarray:
    a, b = model.parts[name]
    return np.arange(a, b + 1)


def eye_colours(model, rng) -> np.ndarray:
    """(V, 3) linear colours, meaningful on the eyeballs and eyelashes only (skin uses its texture)."""
    v = np.asarray(model.neutral_cm, np.float64)
    out = np.full((model.num_vertices, 3), 0.5)
    iris = IRIS_RGB[rng.integers(len(IRIS_RGB))] * rng.uniform(0.7, 1.3)
    for side in ("left", "right"):
        idx = _part_range(model, f"eyeball_{side}")
        p = v[idx]
        centre = (p.min(0) + p.max(0)) / 2
        d = p - centre
        ang = np.degrees(np.arccos(np.clip(d[:, 2] / np.linalg.norm(d, axis=1).clip(1e-9), -1, 1)))
        col = np.where((ang < PUPIL_DEG)[:, None], PUPIL_RGB, np.where((ang < IRIS_DEG)[:, None], iris, SCLERA_RGB))
        out[idx] = col
        out[_part_range(model, f"eyelashes_{side}")] = LASH_RGB
    return out


def _polygons_on(model, parts, every: bool) -> np.ndarray:
    """(P,) bool: the polygons with every corner (or, every=False, any corner) on one of `parts`."""
    on = np.zeros(model.num_vertices, bool)
    for name in parts:
        on[_part_range(model, name)] = True
    off = model.topology.poly_offsets
    count = np.add.reduceat(on[model.topology.corner_verts].astype(np.int64), off[:-1])
    return count == np.diff(off) if every else count > 0


def hidden_polygons(model) -> np.ndarray:
    """(P,) bool: the polygons of the overlay shells (every corner on one of OVERLAY_PARTS)."""
    return _polygons_on(model, OVERLAY_PARTS, every=True)


def paint_face(albedo: np.ndarray, model, rng) -> np.ndarray:
    """The albedo (H, W, 3 linear, row 0 = v 0) with eyebrows and a lip tint painted in."""
    from scipy.ndimage import gaussian_filter

    h, w = albedo.shape[:2]
    uv = landmark_uvs(model)
    vv, uu = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    grid = np.stack([uu, vv], -1)
    out = albedo.astype(np.float64).copy()
    hair = gaussian_filter(rng.normal(size=(h, w)), (0.6, 2.5))  # streaks along u, the hair's direction
    hair = (hair - hair.mean()) / max(hair.std(), 1e-9)
    darkness = rng.uniform(0.85, 0.97)
    hair_rgb = BROW_RGB[rng.integers(len(BROW_RGB))]
    brow = np.zeros((h, w))
    for inner_first, sl in ((False, BROW_R), (True, BROW_L)):  # 17-21 run tail -> inner
        pts = uv[sl] if inner_first else uv[sl][::-1]
        # the landmarks trace the brow's upper edge: the band hangs below it
        dist, along = polyline_distance(pts, grid)
        thick = BROW_THICK_UV[0] + (BROW_THICK_UV[1] - BROW_THICK_UV[0]) * along
        below = np.interp(uu, np.sort(pts[:, 0]), pts[np.argsort(pts[:, 0]), 1]) - vv  # > 0 under the line
        inside = (below > -0.003) & (below < thick) & (dist < thick + 0.004)
        edge = np.clip(1 - np.abs(below - thick / 2) / (thick / 2 + 0.003), 0, 1) ** 0.25
        brow = np.maximum(brow, np.where(inside, edge, 0.0))
    brow = gaussian_filter(brow, 0.8) * np.clip(0.95 + 0.15 * hair, 0, 1)
    cover = (darkness * brow)[..., None]
    out = out * (1 - cover) + hair_rgb * cover
    # lips: the outer mouth contour (landmarks 48-59) tinted towards red
    from matplotlib.path import Path as PolyPath

    lips = PolyPath(uv[LIPS_OUTER]).contains_points(grid.reshape(-1, 2)).reshape(h, w)
    lips = gaussian_filter(lips.astype(np.float64), 1.5)
    out *= 1 + lips[..., None] * (np.array([0.05, -0.25, -0.2]) * rng.uniform(0.7, 1.2))
    return np.clip(out, 0.01, 0.95).astype(np.float32)


def appearance(model, albedo: np.ndarray, rng) -> dict:
    """The scene keys `scripts/render_photo.py` reads for eyes, lashes, brows and lips."""
    eyes = [f"{part}_{side}" for part in ("eyeball", "eyelashes") for side in ("left", "right")]
    eye_polys = _polygons_on(model, eyes, every=False)
    return {"albedo": paint_face(albedo, model, rng), "vertex_rgb": eye_colours(model, rng).astype(np.float32),
            "eye_polygons": eye_polys, "hidden_polygons": hidden_polygons(model)}  # fmt: skip
