"""Catmull-Clark subdivision matrices (detail.subdivide): a naive loop version, torch, and Blender's Subsurf."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sdvae_addon.detail.subdivide import SUBSURF_SETTINGS, mesh_edges, subdivide
from sdvae_addon.errors import ShapeError
from sdvae_addon.facemodel.base import FaceTopology


def make_topology(faces: list[list[int]], corner_uv_keys: list) -> FaceTopology:
    """A FaceTopology from polygons and one hashable UV key per corner (equal keys share a uv index)."""
    keys: dict = {}
    for k in corner_uv_keys:
        keys.setdefault(k[0], (len(keys), k[1]))
    cu = [keys[k[0]][0] for k in corner_uv_keys]
    uvs = np.array([uv for _, uv in sorted(keys.values())], np.float32)
    off = np.concatenate([[0], np.cumsum([len(f) for f in faces])]).astype(np.int32)
    return FaceTopology(np.array(sum(faces, []), np.int32), off, uvs, np.array(cu, np.int32))


def cube():
    """A closed cube (valence-3 vertices), one UV island per face (every edge a seam)."""
    verts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    keys = []
    for i in range(len(faces)):
        for j, (a, b) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
            keys.append(((i, j), ((i % 3) / 3 + 0.3 * a, (i // 3) / 2 + 0.45 * b)))
    return verts, make_topology(faces, keys)


def open_mesh():
    """A bumpy 4x3 grid: quads, triangle pairs, a quad starting at another corner, a pentagon, a boundary with
    single-polygon corners, interior vertices of valence 3 to 6, and a UV seam down the middle."""
    nx, ny = 4, 3
    verts = [[x, y, 0.3 * np.sin(x + 2 * y)] for y in range(ny + 1) for x in range(nx + 1)]
    verts += [[1.5, 3.8, 0.2], [0.5, 3.6, 0.1]]
    idx = lambda x, y: y * (nx + 1) + x  # noqa: E731
    faces = []
    for y in range(ny):
        for x in range(nx):
            a, b, c, d = idx(x, y), idx(x + 1, y), idx(x + 1, y + 1), idx(x, y + 1)
            faces += (
                [[a, b, c], [a, c, d]] if (x + y) % 3 == 0 else [[b, c, d, a]] if (x, y) == (2, 1) else [[a, b, c, d]]
            )
    faces.append([idx(0, 3), idx(1, 3), idx(2, 3), 20, 21])
    verts = np.array(verts, np.float64)
    keys = []
    for f in faces:
        right = verts[f, 0].mean() > 2  # the right half is its own UV island, shifted
        keys += [((v, right), (verts[v, 0] / 5 + 0.2 * right, verts[v, 1] / 5)) for v in f]
    return verts, make_topology(faces, keys)


# --------------------------------------------------------------------------------------------------------------
# A naive Catmull-Clark step, one vertex at a time, laid out like Blender's level 1


def naive_step(points, faces, edges, rule):
    """One step on (N, D) points; rule 'smooth' (crease boundaries), 'linear_boundary' (UVs) or 'linear' (weights).

    Level-1 layout: vertex points, edge points (in `edges` order), face points; the child of corner k of a polygon
    is (v_k, e_k, face, e_{k-1}), rotated by k for quads so that each child starts at its ptex-grid origin.
    """
    points = [np.asarray(p, np.float64) for p in points]
    edge_id = {frozenset(e): i for i, e in enumerate(edges)}
    edge_faces = {i: [] for i in range(len(edges))}
    for fi, f in enumerate(faces):
        for k in range(len(f)):
            edge_faces[edge_id[frozenset((f[k], f[(k + 1) % len(f)]))]].append(fi)
    fp = [sum(points[v] for v in f) / len(f) for f in faces]
    ep = []
    for i, (a, b) in enumerate(edges):
        fs = edge_faces[i]
        smooth = len(fs) == 2 and rule != "linear"
        ep.append((points[a] + points[b] + fp[fs[0]] + fp[fs[1]]) / 4 if smooth else (points[a] + points[b]) / 2)
    vp = []
    for v, p in enumerate(points):
        vedges = [i for i, e in enumerate(edges) if v in e]
        vfaces = [fi for fi, f in enumerate(faces) if v in f]
        boundary = [i for i in vedges if len(edge_faces[i]) == 1]
        other = lambda i, v=v: edges[i][0] if edges[i][1] == v else edges[i][1]  # noqa: E731
        n = len(vedges)
        if rule == "linear" or not vfaces:
            vp.append(p)
        elif not boundary:
            f_avg = sum(fp[fi] for fi in vfaces) / n
            r_avg = sum((p + points[other(i)]) / 2 for i in vedges) / n
            vp.append((f_avg + 2 * r_avg + (n - 3) * p) / n)
        elif rule == "smooth" and len(boundary) == 2:
            vp.append((points[other(boundary[0])] + 6 * p + points[other(boundary[1])]) / 8)
        else:
            vp.append(p)
    V, E = len(points), len(edges)
    new_faces = []
    for fi, f in enumerate(faces):
        n = len(f)
        for k in range(n):
            child = [f[k], V + edge_id[frozenset((f[k], f[(k + 1) % n]))], V + E + fi]
            child.append(V + edge_id[frozenset((f[k - 1], f[k]))])
            new_faces.append(list(np.roll(child, k if n == 4 else 0)))
    return np.array(vp + ep + fp), new_faces


def any_edges(faces):
    return sorted({tuple(sorted((f[k], f[(k + 1) % len(f)]))) for f in faces for k in range(len(f))})


def naive_limit(points, faces, edges, corner_steps):
    """Limit positions of a quad mesh; a single-polygon boundary corner moves `corner_steps` more crease steps."""
    out = []
    for v, p in enumerate(points):
        vedges = [e for e in edges if v in e]
        vfaces = [f for f in faces if v in f]
        nbr = [e[0] if e[1] == v else e[1] for e in vedges]
        bnd = [u for u in nbr if sum(v in f and u in f for f in faces) == 1]
        if not bnd:
            n = len(vedges)
            diag = [f[(f.index(v) + 2) % 4] for f in vfaces]
            out.append((n * n * p + 4 * points[nbr].sum(0) + points[diag].sum(0)) / (n * (n + 5)))
        elif len(vfaces) == 1:
            c, a, b = p, points[bnd[0]], points[bnd[1]]
            for _ in range(corner_steps):
                c, a, b = (a + 6 * c + b) / 8, (c + a) / 2, (c + b) / 2
            out.append(c)
        else:
            out.append((points[bnd[0]] + 4 * p + points[bnd[1]]) / 6)
    return np.array(out)


def corner_uvs(topo: FaceTopology) -> np.ndarray:
    return topo.uvs[topo.corner_uvs]


@pytest.mark.parametrize("mesh", [cube, open_mesh])
def test_level1_matches_naive_loop_in_blender_layout(mesh):
    verts, topo = mesh()
    faces = topo.polygons()
    edges = [tuple(e) for e in mesh_edges(topo)]
    weights = np.random.default_rng(0).random(len(verts))
    s = subdivide(topo, len(verts), 1, limit_surface=False)
    pos, new_faces = naive_step(verts, faces, edges, "smooth")
    np.testing.assert_allclose(s.apply(verts), pos, atol=1e-6)
    assert s.topology.corner_verts.tolist() == sum(new_faces, [])
    np.testing.assert_allclose(s.apply_weights(weights), naive_step(weights[:, None], faces, edges, "linear")[0][:, 0],
                               atol=1e-6)  # fmt: skip
    # Face-varying UVs: the same step on the UV islands' own mesh, boundaries (seams) linear.
    uv_faces = np.split(topo.corner_uvs, topo.poly_offsets[1:-1])
    uv_edges = any_edges([f.tolist() for f in uv_faces])
    uv_pos, uv_new = naive_step(topo.uvs, [f.tolist() for f in uv_faces], uv_edges, "linear_boundary")
    np.testing.assert_allclose(corner_uvs(s.topology), uv_pos[np.concatenate(uv_new)], atol=1e-6)
    # The limit surface (Blender's default) on the level-1 mesh, quality 3 = two more steps at lone corners.
    lim = subdivide(topo, len(verts), 1).apply(verts)
    np.testing.assert_allclose(lim, naive_limit(pos, new_faces, any_edges(new_faces), 2), atol=1e-6)
    assert np.abs(lim - pos).max() > 0.01  # the limit really moves the points


@pytest.mark.parametrize("mesh", [cube, open_mesh])
def test_level2_matches_two_naive_steps(mesh):
    verts, topo = mesh()
    faces = [f.tolist() for f in topo.polygons()]
    s = subdivide(topo, len(verts), 2, limit_surface=False)
    p1, f1 = naive_step(verts, faces, any_edges(faces), "smooth")
    p2, f2 = naive_step(p1, f1, any_edges(f1), "smooth")
    ours = s.apply(verts)
    assert ours.shape == p2.shape
    dist, match = cKDTree(p2).query(ours)  # Blender's level 2 is laid out from the coarse mesh, not from level 1
    assert dist.max() < 1e-6 and len(np.unique(match)) == len(p2)
    canon = lambda f: tuple(np.roll(f, -int(np.argmin(f))))  # noqa: E731
    assert {canon(match[f]) for f in s.topology.polygons()} == {canon(f) for f in f2}
    w = np.random.default_rng(1).random(len(verts))[:, None]
    w2 = naive_step(naive_step(w, faces, any_edges(faces), "linear")[0], f1, any_edges(f1), "linear")[0]
    np.testing.assert_allclose(s.apply_weights(w[:, 0]), w2[match, 0], atol=1e-6)


def test_seam_welding_and_islands():
    verts, topo = open_mesh()
    s = subdivide(topo, len(verts), 1)
    # A duplicate uv entry with the same coordinates at the same vertex is welded, as Blender does.
    dup = np.flatnonzero(topo.corner_verts == topo.corner_verts[5])[1]
    uvs = np.vstack([topo.uvs, topo.uvs[topo.corner_uvs[dup]]])
    cu = topo.corner_uvs.copy()
    cu[dup] = len(topo.uvs)
    s_dup = subdivide(FaceTopology(topo.corner_verts, topo.poly_offsets, uvs, cu), len(verts), 1)
    np.testing.assert_allclose(corner_uvs(s_dup.topology), corner_uvs(s.topology), atol=1e-7)
    # A seam vertex keeps each island's UV; inside an island UVs are smoothed (uv_smooth='NONE' keeps them linear).
    seam = 7  # the vertex at (2, 1): on the left island and on the shifted right one
    coarse = {tuple(uv) for uv in corner_uvs(topo)[topo.corner_verts == seam]}
    assert len(coarse) == 2
    assert {tuple(uv) for uv in corner_uvs(s.topology)[s.topology.corner_verts == seam]} == coarse
    lin = subdivide(topo, len(verts), 1, uv_smooth="NONE")
    assert np.abs(corner_uvs(lin.topology) - corner_uvs(s.topology)).max() > 1e-3


def test_torch_matches_numpy_and_is_differentiable():
    torch = pytest.importorskip("torch")
    verts, topo = open_mesh()
    s = subdivide(topo, len(verts), 2)
    batch = np.stack([verts, verts * 2 + 1]).astype(np.float32)  # (2, V, 3)
    out = s.apply(torch.from_numpy(batch))
    assert out.shape == (2, s.num_vertices, 3)
    torch.testing.assert_close(out, torch.from_numpy(s.apply(batch)), atol=1e-5, rtol=1e-5)
    w = np.random.default_rng(2).random(len(verts)).astype(np.float32)
    torch.testing.assert_close(s.apply_weights(torch.from_numpy(w)), torch.from_numpy(s.apply_weights(w)))
    x = torch.from_numpy(verts).requires_grad_(True)
    g = torch.randn(s.num_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (s.apply(x) * g).sum().backward()
    torch.testing.assert_close(x.grad, torch.from_numpy(s.vertex_matrix.T.astype(np.float64) @ g.numpy()))
    small = subdivide(cube()[1], 8, 1)
    assert torch.autograd.gradcheck(small.apply, (torch.from_numpy(cube()[0]).requires_grad_(True),))


def test_level0_and_errors():
    verts, topo = cube()
    s0 = subdivide(topo, 8, 0)
    np.testing.assert_array_equal(s0.apply(verts), verts)
    assert s0.topology is topo
    with pytest.raises(ShapeError, match="levels must be an integer"):
        subdivide(topo, 8, 7)
    with pytest.raises(ShapeError, match="outside 0..6"):
        subdivide(topo, 7, 1)
    with pytest.raises(ShapeError, match="edges do not match"):
        subdivide(topo, 8, 1, edges=mesh_edges(topo)[1:])
    with pytest.raises(ShapeError, match="uv_smooth must be one of"):
        subdivide(topo, 8, 1, uv_smooth="SMOOTH_ALL")
    with pytest.raises(ShapeError, match=r"expected shape \(\.\.\., 8, C\)"):
        subdivide(topo, 8, 1).apply(verts[:7])


# --------------------------------------------------------------------------------------------------------------
# Blender's Subsurf modifier


@pytest.fixture(scope="module")
def bpy(tmp_path_factory):
    """bpy with factory settings and an empty scene; add-ons enabled before are enabled again afterwards."""
    if "bpy" not in sys.modules:
        os.environ["BLENDER_USER_RESOURCES"] = str(tmp_path_factory.mktemp("blender-user"))
    bpy = pytest.importorskip("bpy")
    enabled = [a.module for a in bpy.context.preferences.addons]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy
    import addon_utils

    for name in enabled:
        if name not in bpy.context.preferences.addons:
            addon_utils.enable(name, default_set=True)


def blender_subsurf(bpy, verts, topo, weights, levels, settings, edges=None):
    """Evaluate Subsurf on a mesh built with `edges` (None: Blender computes them); returns arrays and edges."""
    me = bpy.data.meshes.new("subdivide_test")
    me.from_pydata(verts.tolist(), [] if edges is None else edges.tolist(), [f.tolist() for f in topo.polygons()])
    me.uv_layers.new(name="UVMap").data.foreach_set("uv", corner_uvs(topo).astype(np.float32).ravel())
    ob = bpy.data.objects.new("subdivide_test", me)
    bpy.context.scene.collection.objects.link(ob)
    group = ob.vertex_groups.new(name="w")
    for i, w in enumerate(weights):
        group.add([i], float(w), "REPLACE")
    mod = ob.modifiers.new("Subsurf", "SUBSURF")
    mod.levels = mod.render_levels = levels
    for k, v in settings.items():
        setattr(mod, k, v)
    oe = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
    m = oe.to_mesh()
    get = lambda seq, attr, n, dt: (lambda a: (seq.foreach_get(attr, a), a)[1])(np.empty(n, dt))  # noqa: E731
    out = {
        "co": get(m.vertices, "co", 3 * len(m.vertices), np.float32).reshape(-1, 3),
        "loop_start": get(m.polygons, "loop_start", len(m.polygons), np.int32),
        "loop_total": get(m.polygons, "loop_total", len(m.polygons), np.int32),
        "corner_verts": get(m.loops, "vertex_index", len(m.loops), np.int32),
        "uv": get(m.uv_layers["UVMap"].data, "uv", 2 * len(m.loops), np.float32).reshape(-1, 2),
        "weight": np.array([v.groups[0].weight if len(v.groups) else 0.0 for v in m.vertices], np.float32),
        "edges": get(me.edges, "vertices", 2 * len(me.edges), np.int32).reshape(-1, 2),
    }
    oe.to_mesh_clear()
    bpy.data.objects.remove(ob)
    bpy.data.meshes.remove(me)
    return out


LINEAR_SETTINGS = dict(SUBSURF_SETTINGS, use_limit_surface=False, uv_smooth="NONE")


@pytest.mark.parametrize("levels", [1, 2])
@pytest.mark.parametrize("mesh", [cube, open_mesh])
@pytest.mark.parametrize("settings", [SUBSURF_SETTINGS, LINEAR_SETTINGS], ids=["defaults", "refined-linear-uv"])
def test_matches_blender_subsurf(bpy, mesh, levels, settings):
    verts, topo = mesh()
    weights = np.random.default_rng(3).random(len(verts))
    b = blender_subsurf(bpy, verts, topo, weights, levels, settings, edges=mesh_edges(topo))
    s = subdivide(topo, len(verts), levels, limit_surface=settings["use_limit_surface"], quality=settings["quality"],
                  uv_smooth=settings["uv_smooth"], boundary_smooth=settings["boundary_smooth"])  # fmt: skip
    scale = np.abs(verts).max()
    assert b["co"].shape == (s.num_vertices, 3)
    assert np.abs(s.apply(verts) - b["co"]).max() < 2e-6 * scale  # measured 1e-7 .. 2e-7 (4e-7 on ICT-FaceKit)
    assert (b["loop_total"] == 4).all() and (b["loop_start"] == np.arange(0, len(b["corner_verts"]), 4)).all()
    np.testing.assert_array_equal(b["corner_verts"], s.topology.corner_verts)  # vertex and polygon order
    assert np.abs(corner_uvs(s.topology) - b["uv"]).max() < 2e-6  # measured <= 2.4e-7 (2.4e-6 on ICT-FaceKit)
    assert np.abs(s.apply_weights(weights) - b["weight"]).max() < 1e-6  # linear: measured 6e-8
    other = subdivide(topo, len(verts), levels, limit_surface=not settings["use_limit_surface"])
    assert np.abs(other.apply(verts) - b["co"]).max() > 1e-3 * scale  # the setting matters


def test_blender_edge_order_and_given_edges(bpy):
    verts, topo = open_mesh()
    weights = np.zeros(len(verts))
    b = blender_subsurf(bpy, verts, topo, weights, 1, SUBSURF_SETTINGS)  # Blender computes the edges
    np.testing.assert_array_equal(b["edges"], mesh_edges(topo))  # < 1000 polygons: one table, first occurrences
    # Any edge order and orientation works when the Blender mesh and the core use the same edges.
    edges = mesh_edges(topo)[np.random.default_rng(4).permutation(len(b["edges"]))]
    edges[::3] = edges[::3, ::-1]
    b = blender_subsurf(bpy, verts, topo, weights, 2, SUBSURF_SETTINGS, edges=edges)
    np.testing.assert_array_equal(b["edges"], edges)
    s = subdivide(topo, len(verts), 2, edges=b["edges"])
    np.testing.assert_array_equal(b["corner_verts"], s.topology.corner_verts)
    assert np.abs(s.apply(verts) - b["co"]).max() < 2e-6 * np.abs(verts).max()
    assert not np.array_equal(s.topology.corner_verts, subdivide(topo, len(verts), 2).topology.corner_verts)
