"""What synthetic photos show (`fit/photo_scene.py`, `scripts/render_photo.py`): eyes with an iris, no overlay
shells, eyebrows and lips in the albedo; and the photo landmark table built from such renders."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.fit import photo_scene


def _part(model, name):
    a, b = model.parts[name]
    return np.arange(a, b + 1)


def test_eye_colours_follow_the_eyeball_axis(ict_model):
    rgb = photo_scene.eye_colours(ict_model, np.random.default_rng(0))
    for side in ("left", "right"):
        idx = _part(ict_model, f"eyeball_{side}")
        p = ict_model.neutral_cm[idx]
        front = idx[np.argmax(p[:, 2])]  # the cornea's apex looks along +z
        back = idx[np.argmin(p[:, 2])]
        assert rgb[front].sum() < 0.1  # the pupil
        assert rgb[back].sum() > 1.5  # sclera
        shares = np.unique(rgb[idx].round(4), axis=0, return_counts=True)[1] / len(idx)
        assert len(shares) == 3 and shares.max() > 0.6  # pupil, iris, and mostly sclera
        assert (rgb[_part(ict_model, f"eyelashes_{side}")].sum(1) < 0.1).all()


def test_only_the_overlay_shells_are_hidden(ict_model):
    hidden = photo_scene.hidden_polygons(ict_model)
    topo = ict_model.topology
    corners = np.split(topo.corner_verts, topo.poly_offsets[1:-1])
    overlay = np.zeros(ict_model.num_vertices, bool)
    for name in photo_scene.OVERLAY_PARTS:
        overlay[_part(ict_model, name)] = True
    in_overlay = np.array([overlay[c].all() for c in corners])
    assert hidden.sum() > 100 and (hidden == in_overlay).all()
    a, b = ict_model.parts["face"]
    assert not any(hidden[p] for p in range(len(corners)) if corners[p].max() <= b)


def test_eyebrows_and_lips_are_painted_where_the_landmarks_are(ict_model):
    size = 512
    base = np.full((size, size, 3), [0.5, 0.35, 0.3], np.float32)
    out = photo_scene.paint_face(base, ict_model, np.random.default_rng(1))
    uv = ict_model.topology.vertex_uvs(ict_model.num_vertices)[ict_model.landmark_vertices]

    def at(u, v):  # row 0 = v 0
        return out[int(v * size), int(u * size)]

    for k in (19, 24):  # the middle of each brow: the band hangs just under the landmark line
        u, v = uv[k]
        assert at(u, v - 0.012).sum() < 0.6 * base[0, 0].sum()  # the lightest brows are 0.44x this skin
        assert np.allclose(at(u, v + 0.04), base[0, 0], atol=1e-6)  # the forehead above is untouched
    assert np.allclose(at(0.5, 0.62), base[0, 0], atol=1e-6)  # the nose
    lip = at(uv[51][0], uv[51][1] - 0.006)  # just inside the upper lip's border (v runs up the face)
    assert lip[0] / lip[1] > 1.2 * base[0, 0, 0] / base[0, 0, 1]  # redder


def test_render_shows_eyes_and_brows(ict_model, tmp_path):
    """One small Cycles render (a Blender child process, ~10 s): the pupil is dark, the sclera light, the brows
    darker than the forehead above them, at the pixels the landmark vertices project to."""
    pytest.importorskip("bpy")
    from sdvae_addon.fit.evaluate_image import cycles_scene, render
    from sdvae_addon.fit.image_fit import Camera, project

    rng = np.random.default_rng(3)
    v = np.asarray(ict_model.neutral_cm, np.float64) + [0.0, -2.0, -40.0]
    cam = Camera.for_picture(192, 192)
    scene = cycles_scene(ict_model, v, cam, np.zeros((256, 256), np.float32), rng, samples=4, levels=1)
    scene["sun_direction"] = np.array([0.0, 0.3, 1.0]) / np.hypot(0.3, 1.0)
    rgb = render(scene, tmp_path / "face.png").astype(np.float64).sum(2)

    def pixel(points):
        x, y = np.round(project(np.atleast_2d(points), cam)).astype(int).T
        return rgb[y, x]

    for side in ("left", "right"):
        idx = _part(ict_model, f"eyeball_{side}")
        apex = v[idx[np.argmax(ict_model.neutral_cm[idx, 2])]]
        corner = v[ict_model.landmark_vertices[36 if side == "right" else 45]]
        sclera = apex + 0.55 * (corner - apex)  # between the pupil and the eye's outer corner
        assert pixel(apex)[0] < 0.5 * pixel(sclera)[0]
    lm = v[ict_model.landmark_vertices]
    for k in (19, 24):  # the band under the brow's landmark line against the forehead 1.5 cm above it
        brow = pixel(lm[k] + np.array([[0.0, -dy, 0.0] for dy in (0.1, 0.3, 0.5)])).mean()
        assert brow < 0.75 * pixel(lm[k] + [0.0, 1.5, 0.0])[0]


def test_photo_table_is_a_table_of_its_own():
    from sdvae_addon.fit.landmarks import PHOTO_TABLE_PATH, TABLE_PATH, load_landmark_table

    photo, scan = load_landmark_table(PHOTO_TABLE_PATH), load_landmark_table(TABLE_PATH)
    np.testing.assert_array_equal(photo.landmark_vertices, scan.landmark_vertices)
    np.testing.assert_allclose(photo.weights.sum(1), 1.0, atol=1e-5)
    assert photo.meta["renders"] >= 40 and photo.meta["fit_residual_face_widths_median"] < 0.02
    assert not np.allclose(photo.weights, scan.weights)


def test_the_shading_fit_leaves_out_brows_lips_and_lash_lines(ict_model):
    from sdvae_addon.fit.shading import hair_and_lips

    uv = ict_model.topology.vertex_uvs(ict_model.num_vertices)[ict_model.landmark_vertices].astype(np.float64)
    probes = {
        "brow middle, under its line": (uv[19] + [0, -0.02], True),
        "brow tail": (uv[26] + [0, -0.01], True),
        "forehead": (uv[19] + [0, 0.06], False),
        "upper lip": (uv[51] + [0, -0.006], True),
        "above the lip border": (uv[51] + [0, 0.03], False),
        "lower eyelid rim": (uv[41] + [0, -0.005], True),
        "cheek": (uv[41] + [0, -0.08], False),
        "nose tip": (uv[30], False),
        "glabella between the brows": ((uv[21] + uv[22]) / 2 + [0, 0.03], False),
    }
    got = hair_and_lips(ict_model, np.array([p for p, _ in probes.values()]))
    assert dict(zip(probes, got.tolist(), strict=True)) == {k: v for k, (_, v) in probes.items()}
    # a small share of the face: 7.1 % of the face mask's texels at 256² (measured)
    n = 256
    vv, uu = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
    from sdvae_addon.corpus.anatomy import uv_anatomy

    face = uv_anatomy(ict_model, n).face_mask
    share = (hair_and_lips(ict_model, np.column_stack([uu.ravel(), vv.ravel()])).reshape(n, n) * face).sum()
    assert 0.05 < share / face.sum() < 0.10
