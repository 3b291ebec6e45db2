"""The photo fit's detail step (paper eq. 15, fit/shading.py): the energy's gradient, visibility of the pairs, and
the fit recovering a known map from shading computed by the same model; eval-fit image's missing-corpus message."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sdvae_addon.detail.compose import CornerIndex, vertex_normals
from sdvae_addon.facemodel.base import FaceTopology
from sdvae_addon.fit import shading
from sdvae_addon.fit.image_fit import Camera
from sdvae_addon.fit.image_light import Lighting, visible_vertices


def _grid_problem(n: int = 12, seed: int = 0) -> shading.ShadingProblem:
    """A bumpy n × n quad grid 40 cm in front of the camera, UVs over the unit tile, random light and target."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0.05, 0.95, n), np.linspace(0.05, 0.95, n))
    z = -40.0 + 0.3 * np.sin(3 * u) * np.cos(2 * v)
    base = np.stack([(u - 0.5) * 10, (v - 0.5) * 10, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    uv = np.stack([u, v], -1).reshape(-1, 2).astype(np.float32)
    topo = FaceTopology(quads.ravel().astype(np.int32), np.arange(0, 4 * len(quads) + 1, 4, dtype=np.int32), uv,
                        quads.ravel().astype(np.int32))  # fmt: skip
    corners = CornerIndex.of(topo)
    normals = vertex_normals(base, corners)
    e = np.unique(np.sort(np.concatenate([quads[:, [0, 1]], quads[:, [1, 2]]]), axis=1), axis=0)
    sh = rng.normal(size=(9, 3)) * 0.2
    sh[0] += 1.5
    return shading.ShadingProblem(base, normals, uv, np.ones(n * n, np.float32), 0.5 + 0.3 * rng.random((n * n, 3)),
                                  rng.random((n * n, 3)), e, np.ones(n * n, bool), sh, corners, topo,
                                  Camera.for_picture(200, 200), np.arange(n * n))  # fmt: skip


def test_energy_gradient_matches_finite_differences():
    p = _grid_problem()
    rng = np.random.default_rng(1)
    m = torch.tensor(rng.normal(size=(16, 16)) * 0.3, dtype=torch.float64, requires_grad=True)
    e = shading.energy_terms(p, m)
    (g,) = torch.autograd.grad(e, m)
    eps = 1e-4  # mm
    texels = [(4, 4), (8, 3), (11, 12), (7, 9), (2, 13)]
    for y, x in texels:
        d = torch.zeros_like(m)
        d[y, x] = eps
        with torch.no_grad():
            fd = (shading.energy_terms(p, m + d) - shading.energy_terms(p, m - d)) / (2 * eps)
        assert abs(float(fd) - float(g[y, x])) <= 1e-5 * abs(float(g[y, x])) + 1e-9, (y, x, float(fd), float(g[y, x]))
    assert float(g.abs().max()) > 1e-3  # the map moves the energy


def test_too_few_pairs_is_a_fit_error(detail_model):
    from sdvae_addon.errors import FitError

    p = dataclasses.replace(_grid_problem(), pairs=np.zeros((0, 2), np.int64))
    with pytest.raises(FitError, match="only 0 visible, lit vertex pairs"):
        shading.fit_shading_sdvae(p, detail_model, np.zeros(53), 40.0)


def test_quad_normals_match_blenders():
    p = _grid_problem()
    n = shading._Energy(p).normals_of(torch.as_tensor(p.base_cm, dtype=torch.float32)).numpy()
    angle = np.degrees(np.arccos(np.clip((n * p.normals).sum(1), -1, 1)))
    assert angle.max() < 0.5  # measured 0.04° median, under 1° at p99 on the ICT face


@pytest.fixture(scope="module")
def detail_model():
    from sdvae_addon.api import DetailModel

    return DetailModel.load("default")


def _posed(model, yaw_deg: float, depth_cm: float = 50.0):
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    v = np.asarray(model.vertices(np.zeros(100, np.float32), np.zeros(53, np.float32)), np.float64)
    return v @ r.T + [0.0, 0.0, -depth_cm]


def _lighting(model, verts, cam) -> Lighting:
    from sdvae_addon.fit.image_light import vertex_normals as area_normals
    from sdvae_addon.fit.photo import face_vertices

    n = area_normals(verts, model.topology.triangles())
    vis = visible_vertices(verts, n, cam, face_vertices(model))
    sh = np.zeros((9, 3))
    sh[0], sh[1], sh[2], sh[3] = 2.0, 0.6, 0.8, 0.9  # ambient + a light from the upper right front
    return Lighting(sh, np.where(vis[:, None], 1.0, np.nan) * np.ones((len(verts), 3)), vis, vis, 0.0, 0.0)


def test_pairs_are_visible_only(ict_model):
    cam = Camera.for_picture(512, 512)
    v = _posed(ict_model, 70.0)  # nearly in profile: the far cheek faces away, the nose hides part of the face
    p = shading.build_problem(ict_model, v, _lighting(ict_model, v, cam), np.full((512, 512, 3), 128, np.uint8), cam)
    to_cam = -p.base_cm / np.linalg.norm(p.base_cm, axis=1, keepdims=True)
    facing = (p.normals * to_cam).sum(1)
    assert p.usable[p.pairs].all() and len(p.pairs) > 3000
    assert (facing[p.usable] > 0.05).all()
    back = facing < -0.1
    assert back.sum() > 2000 and not p.usable[back].any()  # measured: ~9,800 back-facing face vertices
    # the far half of the face (model x > 0 turned away at +70° yaw) is almost all excluded
    model_x = (p.base_cm - [0, 0, -50.0]) @ np.array([np.cos(np.radians(70)), 0, -np.sin(np.radians(70))])
    assert p.usable[model_x > 3.0].mean() < 0.02 < p.usable[model_x < -3.0].mean()


def test_fit_recovers_a_map_from_its_own_shading(ict_model, detail_model):
    """Shading of a sampled identity's generated map (what the product shows), by the same model plus noise: eq. 15
    with SDVAE brings the map error in the visible texels well below the zero map's, and reads the age off it."""
    cam = Camera.for_picture(512, 512)
    v = _posed(ict_model, 15.0, 45.0)
    p = shading.build_problem(ict_model, v, _lighting(ict_model, v, cam), np.full((512, 512, 3), 128, np.uint8), cam)
    expression = np.zeros(53)
    truth = detail_model.generate(detail_model.sample(1, seed=3)[0], expression, 60.0)  # a sampled face, as shown
    with torch.no_grad():
        target = shading._Energy(p).rendered(torch.as_tensor(truth)).numpy().astype(np.float64)
    target += np.random.default_rng(0).normal(size=target.shape) * 0.005
    p = dataclasses.replace(p, target=target)
    fit = shading.fit_shading_sdvae(p, detail_model, expression, 40.0, shading.ShadingConfig(iterations=40))
    vis = shading.visible_texels(p, 256)
    zero = float(np.sqrt(np.mean(truth[vis] ** 2)))
    err = float(np.sqrt(np.mean((fit.map_mm - truth)[vis] ** 2)))
    print(f"zero {zero:.4f} mm, fit {err:.4f} mm, age {fit.age_years:.1f}, {fit.stats}")
    # measured (40 iterations, the corpus-v3 default, the generated map fitted): 0.121 -> 0.0044 mm, pair MSE 0.026x
    # the zero map's, age 63.6 for a truth of 60: its decoder hardly depends on age, the edit head's age part does
    # (fitting the bare decoding read 42.6, its start). The corpus-v2 checkpoint: 0.093 -> 0.015 mm, 67-68 years.
    assert err < 0.1 * zero and fit.stats["pair_mse_fit"] < 0.1 * fit.stats["pair_mse_zero"]
    assert 50.0 < fit.age_years < 75.0  # the deep wrinkles of 60 are neither a young face's nor the start's (40)
    assert vis.sum() > 20000


def test_eval_image_without_corpus_says_how_to_make_it(tmp_path, capsys):
    from sdvae_addon.cli import main

    rc = main(["eval-fit", "image", "--out", str(tmp_path / "r.json"), "--corpus", str(tmp_path / "none")])
    assert rc == 2 and "make corpus" in capsys.readouterr().err and not (tmp_path / "r.json").exists()
