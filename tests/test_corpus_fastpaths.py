"""The corpus generator's fast paths compute exactly what the plain formulations did (the stored corpus and every
figure measured on it stay valid): furrow drawing, multi-channel warps, flow lengths, the UV skin scale, the
expression flow cache, skipped warps, and workers that inherit the generator."""

from __future__ import annotations

import numpy as np
import pytest

from sdvae_addon.corpus.wrinkles import Furrow, draw_furrows


def _draw_furrows_stacked(size, furrows, shoulder=0.45):
    """The (N, S, 2)-stack formulation `draw_furrows` replaced, kept here as the reference."""
    out = np.zeros((size, size), np.float32)
    for f in furrows:
        pts = np.asarray(f.points_uv, np.float64) * size - 0.5
        reach = 3.5 * float(np.max(f.width_px)) + 2
        x0, y0 = np.floor(pts.min(0) - reach).astype(int)
        x1, y1 = np.ceil(pts.max(0) + reach).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size - 1), min(y1, size - 1)
        if x1 < x0 or y1 < y0:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1, dtype=np.float64), np.arange(y0, y1 + 1, dtype=np.float64))
        p = np.stack([xs.ravel(), ys.ravel()], 1)
        a, b = pts[:-1], pts[1:]
        ab = b - a
        denom = np.maximum((ab**2).sum(1), 1e-12)
        t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(-1) / denom[None], 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        d2 = ((p[:, None, :] - closest) ** 2).sum(-1)
        seg = d2.argmin(1)
        rows = np.arange(len(p))
        dist2, tt = d2[rows, seg], t[rows, seg]
        depth = f.depth_mm[seg] * (1 - tt) + f.depth_mm[seg + 1] * tt
        width = f.width_px[seg] * (1 - tt) + f.width_px[seg + 1] * tt
        profile = -np.exp(-0.5 * dist2 / width**2) + shoulder * np.exp(-0.5 * dist2 / (2.2 * width) ** 2)
        out[y0 : y1 + 1, x0 : x1 + 1] += (depth * profile).reshape(xs.shape).astype(np.float32)
    return out


def test_draw_furrows_matches_the_stacked_formula():
    rng = np.random.default_rng(3)
    furrows = []
    for _ in range(40):
        n = int(rng.integers(2, 12))
        start = rng.uniform(-0.05, 1.0, 2)  # some reach past the map's edge
        pts = start + np.cumsum(rng.normal(0, 0.02, (n, 2)), 0)
        furrows.append(Furrow(pts.astype(np.float32), rng.uniform(0.01, 0.2, n).astype(np.float32),
                              rng.uniform(0.5, 3.0, n).astype(np.float32)))  # fmt: skip
    fast, plain = draw_furrows(128, furrows), _draw_furrows_stacked(128, furrows)
    assert np.abs(plain).max() > 0.05  # the case draws something
    np.testing.assert_array_equal(fast, plain)


def test_warp_channels_together_and_flow_lengths():
    from sdvae_addon.corpus.preprocess import flow_magnitude, warp, warp_flow

    rng = np.random.default_rng(0)
    images = rng.normal(size=(64, 64, 2)).astype(np.float32)
    flow = rng.normal(0, 2, (64, 64, 2)).astype(np.float32)
    for cubic in (True, False):
        together = warp(images, flow, cubic=cubic)
        apart = np.stack([warp(np.ascontiguousarray(images[..., k]), flow, cubic=cubic) for k in range(2)], -1)
        np.testing.assert_array_equal(together, apart)
        assert np.abs(together - images).mean() > 0.3  # it moved them
    np.testing.assert_array_equal(warp_flow(images, flow), warp(images, flow, cubic=False))
    np.testing.assert_array_equal(flow_magnitude(flow), np.linalg.norm(flow, axis=-1))


def test_uv_skin_scale_matches_the_per_polygon_loop(ict_model):
    from scipy import ndimage

    from sdvae_addon.corpus.anatomy import uv_anatomy

    size = 64
    a = uv_anatomy(ict_model, size)
    topo = ict_model.topology
    polys = topo.polygons()
    poly_uv = np.split(topo.uvs[topo.corner_uvs], topo.poly_offsets[1:-1])
    skin = np.zeros(ict_model.num_vertices, bool)
    skin[ict_model.skin_vertices] = True
    face = [p for p in range(len(polys)) if ((poly_uv[p] >= 0) & (poly_uv[p] <= 1)).all() and skin[polys[p]].all()]
    scale, weight = np.zeros((size, size)), np.zeros((size, size))
    v_cm = ict_model.neutral_cm
    for p in face:  # the loop uv_anatomy replaced
        idx, puv = polys[p], poly_uv[p]
        e3d = np.linalg.norm(v_cm[np.roll(idx, -1)] - v_cm[idx], axis=1).sum() * 10.0
        e2d = np.linalg.norm(np.roll(puv, -1, axis=0) - puv, axis=1).sum() * size
        if e2d <= 1e-9:
            continue
        cu, cv = puv.mean(0)
        i, j = min(int(cu * size), size - 1), min(int(cv * size), size - 1)
        scale[j, i] += e3d / e2d
        weight[j, i] += 1
    num, den = ndimage.gaussian_filter(scale, 3), ndimage.gaussian_filter(weight, 3)
    mm = np.where(den > 1e-6, num / np.maximum(den, 1e-12), np.nan)
    mm = np.nan_to_num(mm, nan=np.nanmedian(mm)).astype(np.float32)
    np.testing.assert_array_equal(a.mm_per_texel, mm)
    assert 3.0 < float(np.median(mm)) < 6.0  # mm of skin per texel of a 64² map: 4.4 (1.1 at 256²)


def test_expression_flow_cache(ict_model, tmp_path, monkeypatch):
    from sdvae_addon.corpus import strain
    from sdvae_addon.corpus.anatomy import uv_anatomy

    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(strain, "_CACHE", {})
    size = 32
    mask = uv_anatomy(ict_model, size).face_mask
    path = strain.flow_cache_path(ict_model, size, mask)
    assert path.parent.parent == tmp_path and not path.exists()
    computed = strain.cached_expression_flow(ict_model, size, mask).flow_px
    assert path.exists() and computed.shape == (53, size, size, 2) and np.abs(computed).max() > 0.1
    np.testing.assert_array_equal(computed, strain.expression_flow(ict_model, size, mask).flow_px)

    strain._CACHE.clear()
    np.save(path, np.full_like(computed, 7.0))  # what is on disk is what a later process uses
    assert (strain.cached_expression_flow(ict_model, size, mask).flow_px == 7.0).all()
    strain._CACHE.clear()
    path.write_bytes(path.read_bytes()[:1000])  # truncated: computed again, and rewritten
    np.testing.assert_array_equal(strain.cached_expression_flow(ict_model, size, mask).flow_px, computed)
    np.testing.assert_array_equal(np.load(path), computed)
    assert strain.flow_cache_path(ict_model, size, mask * 0.5) != path  # another mask: another file
    assert strain.flow_cache_path(ict_model, 64, uv_anatomy(ict_model, 64).face_mask) != path


def test_skipped_warps_and_workers_change_no_map(ict_model, tmp_path):
    from sdvae_addon.corpus import synth
    from sdvae_addon.corpus.store import Corpus

    synth._init_worker(None, 64)
    kept = synth.make_identity(2, seed=4, misalign_px=2.2, align=True, keep_captured=True)
    plain = synth.make_identity(2, seed=4, misalign_px=2.2, align=True)
    np.testing.assert_array_equal(kept["maps"], plain["maps"])
    assert kept["epe"] == plain["epe"]
    # the captured maps are the misregistered ones: further from the aligned result than the aligned one is
    unaligned = synth.make_identity(2, seed=4, misalign_px=2.2, align=False)["maps"]
    np.testing.assert_array_equal(unaligned[1:], kept["captured"][1:])
    assert not np.array_equal(unaligned[1:], plain["maps"][1:])

    one = synth.synthesize(tmp_path / "one", synth.SynthConfig(identities=3, seed=4, size=64, workers=1))
    two = synth.synthesize(tmp_path / "two", synth.SynthConfig(identities=3, seed=4, size=64, workers=2))
    assert one.maps == two.maps == 60
    a, b = Corpus(tmp_path / "one"), Corpus(tmp_path / "two")
    np.testing.assert_array_equal(a.maps(np.arange(60)), b.maps(np.arange(60)))
    assert (one.epe_before_px, one.epe_after_px) == pytest.approx((two.epe_before_px, two.epe_after_px), rel=1e-12)
