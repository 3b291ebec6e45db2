"""Corpus v3: skin motion from the blendshapes, anatomy in every map, per-capture texture and misregistration."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.corpus.expressions import EXPRESSION_NAMES, expression_code, expression_table


@pytest.fixture(scope="module")
def gen(ict_model):
    from sdvae_addon.corpus.generator import DetailGenerator

    return DetailGenerator(ict_model, 256)


def _near(gen, uv, r=0.02):
    u, v = gen.anatomy.uv_grid()
    return (u - uv[0]) ** 2 + (v - uv[1]) ** 2 < r**2


def test_blendshape_flow_follows_the_mesh(gen, ict_model):
    names = ict_model.expression_names
    L = gen.anatomy.landmarks_uv
    assert not gen.flow.flow(np.zeros(len(names), np.float32)).any()
    # Opening the jaw pulls the chin down the face: in ICT's UV the forehead is at high v, so the chin's flow
    # points to lower v (rows), and far more than the forehead moves.
    jaw = gen.flow.flow(expression_code({"jawOpen": 1.0}, names))
    chin = _near(gen, L[8] + [0, 0.03])
    forehead = _near(gen, [0.5, L[19, 1] + 0.08])
    assert jaw[chin, 1].mean() < -2.0, jaw[chin].mean(0)
    assert np.linalg.norm(jaw[forehead], axis=-1).mean() < 0.2 * np.linalg.norm(jaw[chin], axis=-1).mean()
    # A smile on the subject's left (high u) moves that mouth corner outwards (+u) and up (+v); linear in the code.
    smile = gen.flow.flow(expression_code({"mouthSmile_L": 1.0}, names))
    corner = _near(gen, L[54], 0.012)
    assert smile[corner, 0].mean() > 0.5 and smile[corner, 1].mean() > 0.0, smile[corner].mean(0)
    half = gen.flow.flow(expression_code({"mouthSmile_L": 0.5}, names))
    np.testing.assert_allclose(half, 0.5 * smile, atol=1e-5)
    # The mouth corner's skin is compressed towards the cheek: negative areal strain beside it.
    assert gen.flow.strain(smile)[_near(gen, L[54] + [0.02, 0.01], 0.012)].mean() < 0


def test_strain_and_shear_of_known_fields():
    from sdvae_addon.corpus.strain import ExpressionFlow

    yy, xx = np.mgrid[0:64, 0:64].astype(np.float32)
    expand = np.stack([0.1 * xx, 0.1 * yy], -1)  # divergence 0.2, no shear
    np.testing.assert_allclose(ExpressionFlow.strain(expand), 0.2, atol=1e-5)
    np.testing.assert_allclose(ExpressionFlow.shear(expand), 0.0, atol=1e-5)
    slide = np.stack([0.1 * yy, np.zeros_like(yy)], -1)  # simple shear 0.1
    np.testing.assert_allclose(ExpressionFlow.shear(slide), 0.1, atol=1e-5)
    np.testing.assert_allclose(ExpressionFlow.strain(slide), 0.0, atol=1e-5)


def test_anatomy_is_in_every_map_and_shifts_with_expression(gen, ict_model):
    table = expression_table(ict_model.expression_names)
    ident = gen.identity(0, 5, age=30.0)
    L = gen.anatomy.landmarks_uv
    lips = _near(gen, L[51], 0.03)
    cheek = _near(gen, 0.5 * (L[2] + L[31]), 0.03)
    # The lips' borders: a neutral map has far more relief at the lips than on the plain cheek.
    neutral = gen.render(ident, table[0])
    assert neutral[lips].std() > 1.3 * neutral[cheek].std()
    # A wide mouth stretch moves those outlines: the anatomy layer differs from neutral around the mouth more than
    # on the forehead, and not at all without skin motion.
    stretch = table[EXPRESSION_NAMES.index("mouth_stretch")]
    moved = gen.anatomy_map(ident, gen.flow.flow(stretch)) - ident.anatomy
    forehead = _near(gen, [0.5, L[19, 1] + 0.08], 0.04)
    assert np.abs(moved[lips]).mean() > 3 * np.abs(moved[forehead]).mean()
    assert np.abs(moved[lips]).max() > 0.01  # mm before the output scale
    assert gen.anatomy_map(ident, gen.flow.flow(table[0])) is ident.anatomy


def test_captures_rerecord_texture_but_keep_the_person(gen, ict_model):
    table = expression_table(ict_model.expression_names)
    ident = gen.identity(0, 9, age=30.0)
    mask = gen.anatomy.core_mask > 0.5
    clean = gen.render(ident, table[0])
    a = gen.render(ident, table[0], capture=0)
    b = gen.render(ident, table[0], capture=1)
    np.testing.assert_array_equal(a, gen.render(ident, table[0], capture=0))  # seeded: reproducible
    corr = lambda x, y: float(np.corrcoef(x[mask], y[mask])[0, 1])  # noqa: E731
    # Two captures of the same face differ (fresh noise, resampled texture) but stay close to the person ...
    assert 0.4 < corr(a, b) < 0.9, corr(a, b)
    assert corr(a, clean) > corr(a, b)
    # ... and much closer than another person's capture.
    other = gen.render(gen.identity(0, 10, age=30.0), table[0], capture=0)
    assert corr(a, other) < 0.3 * corr(a, b)
    # Scanner noise grows towards the face's border.
    noise = gen.capture_noise(ident, 3, 30.0)
    centre = _near(gen, gen.anatomy.landmarks_uv[33], 0.04)
    border = _near(gen, gen.anatomy.landmarks_uv[1], 0.04)
    assert noise[border].std() > 1.4 * noise[centre].std()


def test_misregistration_is_realistic_and_the_guide_is_not_the_map(gen):
    from sdvae_addon.corpus.capture import capture_rng, misregistration
    from sdvae_addon.corpus.preprocess import highpass

    mask = gen.anatomy.core_mask > 0.5
    mags = []
    for k in range(6):
        flow = misregistration(capture_rng(0, 1, k, 0xA11C), gen.anatomy, 2.2)
        mags.append(np.linalg.norm(flow, axis=-1)[mask])
    m = np.concatenate(mags)
    assert m.mean() == pytest.approx(2.2, rel=0.02)
    assert np.percentile(m, 90) > 1.4 * m.mean()  # heavy-tailed: local slips near the eyes and lips
    ident = gen.identity(0, 1, age=30.0)
    relief = highpass(ident.pores, gen.anatomy.face_mask)
    guide = highpass(ident.guide, gen.anatomy.face_mask)
    assert abs(np.corrcoef(relief[mask], guide[mask])[0, 1]) < 0.7  # v2's guide was the pore pattern itself
