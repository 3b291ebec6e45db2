"""Detail composition (eq. 3): normals, bilinear sampling and displacement against naive loops; torch gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sdvae_addon.detail.compose import compose_detail, sample_map, vertex_normals
from sdvae_addon.errors import ShapeError
from sdvae_addon.facemodel.base import FaceTopology


def tiny_mesh():
    """A bumpy open 4x3 grid of quads with two triangles, and a UV seam on one corner."""
    rng = np.random.default_rng(0)
    xs, ys = np.meshgrid(np.arange(5.0), np.arange(4.0))
    verts = np.stack([xs.ravel(), ys.ravel(), rng.normal(0, 0.3, xs.size)], 1).astype(np.float32)
    polys = []
    for j in range(3):
        for i in range(4):
            a = j * 5 + i
            if (i, j) == (1, 1):
                polys += [[a, a + 1, a + 6], [a, a + 6, a + 5]]
            else:
                polys.append([a, a + 1, a + 6, a + 5])
    corner_verts = np.concatenate(polys).astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int32)
    uvs = np.concatenate([verts[:, :2] / [4.0, 3.0] * 0.9 + 0.05, [[0.99, 0.01]]]).astype(np.float32)
    corner_uvs = corner_verts.copy()
    corner_uvs[-1] = len(uvs) - 1  # a seam: the last corner of the last polygon has its own UV
    return verts, FaceTopology(corner_verts, offsets, uvs, corner_uvs)


def naive_normals(verts, topo):
    out = np.zeros((len(verts), 3))
    for poly in topo.polygons():
        p = verts[poly].astype(np.float64)
        n = np.zeros(3)
        for k in range(len(poly)):
            n += np.cross(p[k] - p[0], p[(k + 1) % len(poly)] - p[0])
        n /= np.linalg.norm(n)
        for k, vi in enumerate(poly):
            a = p[k - 1] - p[k]
            b = p[(k + 1) % len(poly)] - p[k]
            angle = math.acos(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b))
            out[vi] += angle * n
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def naive_sample(m, u, v, clip=True):
    h, w = m.shape
    if clip and not (0 <= u <= 1 and 0 <= v <= 1):
        return 0.0
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    total = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wt = (x - x0 if dx else 1 - (x - x0)) * (y - y0 if dy else 1 - (y - y0))
            if clip and not (0 <= xi < w and 0 <= yi < h):
                continue  # Blender's CLIP: texels beyond the border read 0
            total += wt * m[yi % h, xi % w]
    return total


def test_vertex_normals_against_naive_loop():
    verts, topo = tiny_mesh()
    # Blender's acos approximation is within 4.5e-5 rad of acos: the exact-acos reference agrees to ~1e-4.
    np.testing.assert_allclose(vertex_normals(verts, topo), naive_normals(verts, topo), atol=2e-4)
    flat = verts.copy()
    flat[:, 2] = 0
    np.testing.assert_allclose(vertex_normals(flat, topo), np.tile([0, 0, 1.0], (len(verts), 1)), atol=1e-6)


@pytest.mark.parametrize("extension", ["CLIP", "REPEAT"])
def test_sample_map_against_naive_loop(extension):
    rng = np.random.default_rng(2)
    m = rng.normal(size=(8, 16)).astype(np.float32)
    uv = rng.uniform(-0.05, 1.05, size=(300, 2)).astype(np.float32)
    uv[:20] = [[0.01, 0.5], [0.999, 0.5], [0.5, 0.001], [0.5, 0.999]] * 5  # the half-texel border band
    got = sample_map(m, uv, extension)
    want = [naive_sample(m, u, v, clip=extension == "CLIP") for u, v in uv.astype(np.float64)]
    np.testing.assert_allclose(got, want, atol=1e-5)
    # Row 0 is v = 0: a map that is 1 on its first row reads 1 at the texel centre (u, 0.5/H).
    marker = np.zeros((8, 16), np.float32)
    marker[0] = 1
    assert sample_map(marker, np.array([[0.5, 0.5 / 8]]))[0] == pytest.approx(1.0)
    assert sample_map(marker, np.array([[0.5, 1 - 0.5 / 8]]))[0] == pytest.approx(0.0)


def test_compose_moves_vertices_along_normals_by_map_mm():
    verts, topo = tiny_mesh()
    m = np.full((4, 4), 0.3, np.float32)  # a constant 0.3 mm
    weights = np.ones(len(verts), np.float32)
    weights[3] = 0.0  # off the skin
    out = compose_detail(verts, topo, m, weights, strength=2.0)
    d_cm = out.vertices_cm - verts
    n = vertex_normals(verts, topo)
    uv = topo.vertex_uvs(len(verts))
    want_mm = np.array([naive_sample(m, u, v) for u, v in uv]) * weights * 2.0
    np.testing.assert_allclose((d_cm * n).sum(1) * 10.0, want_mm, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(d_cm, axis=1) * 10.0, np.abs(want_mm), atol=1e-5)
    assert want_mm[3] == 0 and want_mm.max() == pytest.approx(0.6)


def test_vertex_uv_is_first_corner():
    verts, topo = tiny_mesh()
    uv = topo.vertex_uvs(len(verts))
    last_vertex = topo.corner_verts[-1]
    first_corner = np.flatnonzero(topo.corner_verts == last_vertex)[0]
    np.testing.assert_array_equal(uv[last_vertex], topo.uvs[topo.corner_uvs[first_corner]])
    assert not np.allclose(uv[last_vertex], [0.99, 0.01])  # the seam UV on a later corner is not used


def test_torch_matches_numpy_and_has_gradients():
    torch = pytest.importorskip("torch")
    verts, topo = tiny_mesh()
    rng = np.random.default_rng(3)
    m = rng.normal(0, 0.2, size=(6, 6)).astype(np.float32)
    out_np = compose_detail(verts, topo, m)
    tv = torch.tensor(verts, dtype=torch.float64, requires_grad=True)
    tm = torch.tensor(m, dtype=torch.float64, requires_grad=True)
    out_t = compose_detail(tv, topo, tm)
    np.testing.assert_allclose(out_t.vertices_cm.detach().numpy(), out_np.vertices_cm, atol=1e-5)

    def f(v, mm):
        return compose_detail(v, topo, mm).vertices_cm

    assert torch.autograd.gradcheck(f, (tv, tm), eps=1e-6, atol=1e-5)
    batch = torch.stack([tv, tv * 1.1])
    assert compose_detail(batch, topo, tm).vertices_cm.shape == (2, len(verts), 3)


def test_compose_bad_input():
    verts, topo = tiny_mesh()
    with pytest.raises(ShapeError, match="weights must be"):
        compose_detail(verts, topo, np.zeros((4, 4)), np.ones(3))
    with pytest.raises(ShapeError, match=r"map_mm must be \(\.\.\., H, W\)"):
        compose_detail(verts, topo, np.zeros(4))
    with pytest.raises(ShapeError, match="extension must be"):
        sample_map(np.zeros((4, 4)), np.zeros((1, 2)), "MIRROR")
