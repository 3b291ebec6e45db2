"""The FaceScape bilinear loader on a tiny synthetic `.npz` in the v1.6 schema (no FaceScape data is needed)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdvae_addon.errors import InputFileError, ShapeError
from sdvae_addon.facemodel.facescape import BilinearFaceModel, load_facescape_bilinear

ROWS, COLS = 5, 6
V = ROWS * COLS  # 30 vertices on a grid
N_ID = 4
N_EXP = 52
MM_TO_CM = 0.1


def _grid_faces():
    """1-based (F, 4) vertex indices: grid cells as quads, every third cell as two triangles padded with 0."""
    rows = []
    for r in range(ROWS - 1):
        for c in range(COLS - 1):
            a, b, d = r * COLS + c, r * COLS + c + 1, (r + 1) * COLS + c
            q = (a, b, d + 1, d)
            if (r + c) % 3 == 0:
                rows += [(q[0], q[1], q[2], -1), (q[0], q[2], q[3], -1)]
            else:
                rows.append(q)
    return np.array(rows, dtype=np.int64) + 1  # padding -1 becomes 0


def make_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    neutral = rng.normal(0.0, 20.0, size=(3 * V, 1, N_ID))  # mm
    core = neutral + rng.normal(0.0, 3.0, size=(3 * V, N_EXP, N_ID))
    core[:, :1] = neutral  # raw (absolute) form: every expression is a full shape, expression 0 the neutral
    fv = _grid_faces()
    # Texcoords in a shuffled order, so corner_uvs differ from corner_verts; ft points at each vertex's UV.
    grid_uv = np.stack(np.meshgrid(np.arange(COLS) / (COLS - 1), np.arange(ROWS) / (ROWS - 1)), -1).reshape(V, 2)
    perm = rng.permutation(V)
    inv = np.argsort(perm)
    ft = np.where(fv > 0, inv[np.maximum(fv - 1, 0)] + 1, 0)
    landmarks = rng.integers(1, V, size=68)
    landmarks[5] = 0  # a 0 marks the list as 0-based
    return {
        "shape_bm_core": core.astype(np.float32),
        "fv_indices": fv,
        "ft_indices": ft,
        "texcoords": grid_uv[perm].astype(np.float64),
        "lm_list_v16": landmarks,
        "id_mean": rng.uniform(0.2, 0.6, size=N_ID),
        "id_var": rng.uniform(0.5, 2.0, size=N_ID),
        "exp_gmm_weights": np.array([0.3, 0.7]),
        "exp_gmm_means": rng.normal(size=(2, N_EXP - 1)),
    }


def write(path, **changes):
    """Write the synthetic model, with keys replaced by `changes` (None removes a key)."""
    arrays = make_arrays()
    for k, a in changes.items():
        if a is None:
            del arrays[k]
        else:
            arrays[k] = a
    np.savez(path, **arrays)
    return path


@pytest.fixture(scope="module")
def raw() -> dict[str, np.ndarray]:
    return make_arrays()


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> BilinearFaceModel:
    return load_facescape_bilinear(write(tmp_path_factory.mktemp("fs") / "fs.npz"))


def hand_vertices_cm(raw, identity, expression):
    """Naive loop in float64 over the raw (absolute) core, FaceScape's formula with w = id_mean + identity."""
    core = raw["shape_bm_core"].astype(np.float64)
    w = raw["id_mean"] + np.pad(identity, (0, N_ID - len(identity)))
    e = np.pad(expression, (0, N_EXP - 1 - len(expression)))
    out = np.zeros(3 * V)
    for i in range(N_ID):
        shape = core[:, 0, i].copy()
        for k in range(1, N_EXP):
            shape += e[k - 1] * (core[:, k, i] - core[:, 0, i])
        out += w[i] * shape
    return (out * MM_TO_CM).reshape(V, 3)


def toolkit_vertices_cm(raw, identity, expression):
    """FaceScape toolkit's own evaluation: residual core .dot(id_vec) .dot([1, exp...])."""
    core = raw["shape_bm_core"].astype(np.float64)
    res = core.copy()
    res[:, 1:] -= core[:, :1]
    exp_vec = np.r_[1.0, expression]
    return res.dot(raw["id_mean"] + identity).dot(exp_vec).reshape(V, 3) * MM_TO_CM


def close(a, b, tol=1e-5):
    np.testing.assert_allclose(np.asarray(a, dtype=np.float64), b, rtol=tol, atol=tol)


# ---------------------------------------------------------------------------------------------------- loading


def test_loads_sizes_names_and_meta(model, raw):
    assert model.num_vertices == V
    assert model.num_identities == N_ID
    assert model.num_expressions == 51
    assert model.expression_names[0] == "exp01" and model.expression_names[-1] == "exp51"
    assert model.parts == {"face": (0, V - 1)}
    np.testing.assert_array_equal(model.skin_vertices, np.arange(V))
    np.testing.assert_array_equal(model.landmark_vertices, raw["lm_list_v16"])  # 0-based file: unchanged
    assert model.meta["landmark_base"] == 0
    np.testing.assert_array_equal(model.meta["exp_gmm_means"], raw["exp_gmm_means"])
    close(model.identity_mean, raw["id_mean"])
    close(model.identity_variance, raw["id_var"])
    assert model.neutral_cm.dtype == np.float32 and model.neutral_cm.shape == (V, 3)


def test_topology_mixes_quads_and_triangles(model, raw):
    topo = model.topology
    fv = raw["fv_indices"]
    n_tri_rows = int((fv[:, 3] == 0).sum())
    assert topo.num_polygons == len(fv)
    np.testing.assert_array_equal(np.bincount(topo.polygon_sizes), [0, 0, 0, n_tri_rows, len(fv) - n_tri_rows])
    for f, poly in enumerate(topo.polygons()):
        np.testing.assert_array_equal(poly, fv[f][fv[f] > 0] - 1)
    assert len(topo.triangles()) == 2 * (len(fv) - n_tri_rows) + n_tri_rows
    # Every corner's UV is its vertex's grid position, though texcoords are stored shuffled.
    grid_uv = np.stack(np.meshgrid(np.arange(COLS) / (COLS - 1), np.arange(ROWS) / (ROWS - 1)), -1).reshape(V, 2)
    close(topo.uvs[topo.corner_uvs], grid_uv[topo.corner_verts])
    close(topo.vertex_uvs(V), grid_uv)
    assert not np.array_equal(topo.corner_uvs, topo.corner_verts)


def test_triangle_file_and_repeated_corner_padding(tmp_path, raw):
    fv = raw["fv_indices"]
    tri = fv[:, 3] == 0
    padded = fv.copy()
    padded[tri, 3] = padded[tri, 2]  # a triangle written as a quad with its last corner repeated
    m = load_facescape_bilinear(write(tmp_path / "rep.npz", fv_indices=padded))
    assert m.topology.num_polygons == len(fv)
    np.testing.assert_array_equal(m.topology.polygon_sizes, np.where(tri, 3, 4))

    tris = np.array([[1, 2, 8], [1, 8, 7], [2, 3, 9]])
    m = load_facescape_bilinear(write(tmp_path / "tri.npz", fv_indices=tris, ft_indices=tris))
    np.testing.assert_array_equal(m.topology.corner_verts, tris.ravel() - 1)
    np.testing.assert_array_equal(m.topology.poly_offsets, [0, 3, 6, 9])


def test_landmark_base_rule(tmp_path, raw):
    one_based = raw["lm_list_v16"] + 1  # contains V, impossible for a 0-based list
    m = load_facescape_bilinear(write(tmp_path / "lm1.npz", lm_list_v16=one_based))
    assert m.meta["landmark_base"] == 1
    np.testing.assert_array_equal(m.landmark_vertices, one_based - 1)

    ambiguous = np.arange(3, 3 + 68) % (V - 2) + 1  # neither 0 nor V: 0-based, as FaceScape's toolkit reads it
    m = load_facescape_bilinear(write(tmp_path / "lm2.npz", lm_list_v16=ambiguous))
    assert m.meta["landmark_base"] == 0
    np.testing.assert_array_equal(m.landmark_vertices, ambiguous)
    m = load_facescape_bilinear(tmp_path / "lm2.npz", landmark_base=1)
    np.testing.assert_array_equal(m.landmark_vertices, ambiguous - 1)


def test_length_unit(tmp_path, raw):
    m = load_facescape_bilinear(write(tmp_path / "u.npz"), length_unit_cm=1.0)
    close(m.neutral_cm, hand_vertices_cm(raw, np.zeros(N_ID), np.zeros(51)) / MM_TO_CM, tol=1e-4)


# ---------------------------------------------------------------------------------------------------- the maths


def test_zero_coefficients_give_the_mean_neutral(model, raw):
    mean_neutral_cm = (raw["shape_bm_core"][:, 0, :].astype(np.float64) @ raw["id_mean"]).reshape(V, 3) * MM_TO_CM
    close(model.neutral_cm, mean_neutral_cm)
    close(model.vertices(np.zeros(N_ID), np.zeros(51)), mean_neutral_cm)
    close(model.vertices(), mean_neutral_cm)
    assert model.vertices() is not model.neutral_cm


@pytest.mark.parametrize("k", [1, 17, 51])
def test_one_hot_expression_is_the_raw_expression_shape(model, raw, k):
    identity = np.array([0.3, -0.2, 0.1, 0.5])
    w = raw["id_mean"] + identity
    e = np.zeros(51)
    e[k - 1] = 1.0
    expected = (raw["shape_bm_core"][:, k, :].astype(np.float64) @ w).reshape(V, 3) * MM_TO_CM  # not residual
    close(model.vertices(identity, e), expected)


def test_general_coefficients_match_naive_loop_and_toolkit(model, raw):
    rng = np.random.default_rng(1)
    identity, expression = rng.normal(size=N_ID), rng.uniform(0, 1, size=51)
    expected = hand_vertices_cm(raw, identity, expression)
    close(toolkit_vertices_cm(raw, identity, expression), expected, tol=1e-9)
    close(model.vertices(identity, expression), expected)
    # Fewer coefficients use the first dimensions; the rest are zero (identity: the mean weight).
    close(model.vertices(identity[:2], expression[:10]), hand_vertices_cm(raw, identity[:2], expression[:10]))
    close(model.vertices(identity[:1], None), hand_vertices_cm(raw, identity[:1], np.zeros(0)))
    close(model.vertices(None, expression[:3]), hand_vertices_cm(raw, np.zeros(0), expression[:3]))


def test_bases_for_fitting(model, raw):
    rng = np.random.default_rng(2)
    d = rng.normal(size=N_ID)
    for i in range(N_ID):
        e_i = np.eye(N_ID)[i]
        close(model.identity_basis_cm[i], model.vertices(e_i) - model.vertices(), tol=2e-5)
    basis = model.expression_basis_cm_at(d)  # (51, V, 3)
    assert basis.shape == (51, V, 3)
    e = rng.uniform(0, 1, size=51)
    close(model.vertices(d) + np.tensordot(e, basis, axes=1), hand_vertices_cm(raw, d, e), tol=2e-5)
    close(model.expression_basis_cm_at(None), model.expression_basis_mean_cm)
    batched = model.expression_basis_cm_at(np.stack([d, -d]))
    close(batched[1], model.expression_basis_cm_at(-d))


def _batched_inputs(seed=3):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(3, N_ID)).astype(np.float32), rng.uniform(0, 1, size=(3, 51)).astype(np.float32)


def test_batched_numpy_matches_per_sample_and_broadcasts(model, raw):
    ids, exps = _batched_inputs()
    out = model.vertices(ids, exps)
    assert out.shape == (3, V, 3) and out.dtype == np.float32
    for b in range(3):
        close(out[b], hand_vertices_cm(raw, ids[b].astype(np.float64), exps[b].astype(np.float64)))
    # One identity for many frames, many identities for one expression, and a 2-D broadcast.
    close(model.vertices(ids[0], exps), np.stack([model.vertices(ids[0], e) for e in exps]))
    close(model.vertices(ids, exps[0]), np.stack([model.vertices(i, exps[0]) for i in ids]))
    grid = model.vertices(ids[:2, None, :], exps[None, :, :])
    assert grid.shape == (2, 3, V, 3)
    close(grid[1, 2], model.vertices(ids[1], exps[2]))


@pytest.mark.parametrize(
    ("id_shape", "exp_shape"),
    [((3, N_ID), (3, 51)), ((N_ID,), (3, 51)), ((3, 2), (20,)), ((2, 1, N_ID), (3, 51)), ((1, N_ID), (3, 7))],
)
def test_torch_matches_numpy(model, id_shape, exp_shape):
    rng = np.random.default_rng(4)
    ids = rng.normal(size=id_shape).astype(np.float32)
    exps = rng.uniform(0, 1, size=exp_shape).astype(np.float32)
    expected = model.vertices(ids, exps)
    out = model.vertices(torch.from_numpy(ids), torch.from_numpy(exps))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    torch.testing.assert_close(out, torch.from_numpy(expected), rtol=1e-5, atol=1e-5)
    # Mixed arguments: the numpy one follows the tensor's dtype.
    mixed = model.vertices(ids, torch.from_numpy(exps))
    torch.testing.assert_close(mixed, torch.from_numpy(expected), rtol=1e-5, atol=1e-5)
    basis = model.expression_basis_cm_at(torch.from_numpy(ids))
    torch.testing.assert_close(basis, torch.from_numpy(model.expression_basis_cm_at(ids)), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("id_shape", "exp_shape"), [((2, N_ID), (2, 51)), ((N_ID,), (2, 51)), ((2, 3), (20,))])
def test_gradcheck_float64(model, id_shape, exp_shape):
    gen = torch.Generator().manual_seed(5)
    ids = torch.randn(id_shape, dtype=torch.float64, generator=gen, requires_grad=True)
    exps = torch.rand(exp_shape, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(model.vertices, (ids, exps))
    assert torch.autograd.gradcheck(model.expression_basis_cm_at, (ids,))
    out = model.vertices(ids, exps)
    assert out.dtype == torch.float64
    # The analytic derivative along expression k is the expression basis at that identity.
    (grad,) = torch.autograd.grad(out[..., 0, 0].sum(), exps)
    basis = model.expression_basis_cm_at(ids.detach())[..., : exps.shape[-1], 0, 0]  # (..., k)
    expected = basis.expand(torch.broadcast_shapes(basis.shape, exps.shape))
    if exps.ndim == 1:
        expected = expected.reshape(-1, exps.shape[-1]).sum(0)  # one expression shared by the batch
    torch.testing.assert_close(grad, expected)


# ---------------------------------------------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    with pytest.raises(InputFileError, match=r"not found at .*nope\.npz.*licence"):
        load_facescape_bilinear(tmp_path / "nope.npz")
    with pytest.raises(InputFileError, match="is a folder"):
        load_facescape_bilinear(tmp_path)


def test_not_an_npz(tmp_path):
    (tmp_path / "text.npz").write_text("shape_bm_core = 1\n")
    with pytest.raises(InputFileError, match=r"not an \.npz archive"):
        load_facescape_bilinear(tmp_path / "text.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(InputFileError, match=r"not an \.npz archive"):
        load_facescape_bilinear(tmp_path / "single.npy")


def test_truncated_and_corrupt_zip(tmp_path):
    data = write(tmp_path / "ok.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFileError, match=r"not an \.npz archive.*download it again"):
        load_facescape_bilinear(tmp_path / "cut.npz")
    damaged = bytearray(data)
    damaged[400] ^= 0xFF  # inside shape_bm_core's data, the first member: its CRC no longer matches
    (tmp_path / "crc.npz").write_bytes(bytes(damaged))
    with pytest.raises(InputFileError, match=r"corrupt: key 'shape_bm_core'.*CRC"):
        load_facescape_bilinear(tmp_path / "crc.npz")


def test_missing_keys_are_named(tmp_path):
    with pytest.raises(InputFileError, match=r"lacks the FaceScape bilinear model keys texcoords, id_var \(it has"):
        load_facescape_bilinear(write(tmp_path / "m.npz", texcoords=None, id_var=None))


def test_pickled_key(tmp_path):
    obj = np.empty(1, dtype=object)
    obj[0] = {"a": 1}
    np.savez(tmp_path / "p.npz", **{**make_arrays(), "lm_list_v16": obj})
    with pytest.raises(InputFileError, match="'lm_list_v16' holds pickled Python objects"):
        load_facescape_bilinear(tmp_path / "p.npz")
    # An optional key that needs pickle is skipped, not fatal.
    np.savez(tmp_path / "g.npz", **{**make_arrays(), "exp_gmm_covariances": obj})
    m = load_facescape_bilinear(tmp_path / "g.npz")
    assert m.meta["skipped_keys"] == ["exp_gmm_covariances"]


def _core(shape=None, nan=False):
    core = make_arrays()["shape_bm_core"]
    if shape is not None:
        core = np.zeros(shape, dtype=np.float32)
    if nan:
        core = core.copy()
        core[7, 3, 2] = np.nan
    return core


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        ({"shape_bm_core": _core((91, N_EXP, N_ID))}, r"first dimension is 91, not divisible by 3"),
        ({"shape_bm_core": _core((90, N_EXP))}, r"shape \(90, 52\); expected \(3V, 52, n_id\)"),
        ({"shape_bm_core": _core((90, N_ID, N_EXP))}, r"must have its last two axes swapped"),
        ({"shape_bm_core": _core(nan=True)}, r"NaN or infinite values in 1 of 4 identity dimensions \(2\)"),
        ({"id_mean": np.zeros(N_ID + 1)}, r"id_mean has shape \(5,\).*expected \(4,\)"),
        ({"id_var": -np.ones(N_ID)}, r"id_var has negative entries"),
        (
            {"fv_indices": np.array([[1, 2, V + 1]]), "ft_indices": np.array([[1, 2, 3]])},
            r"fv_indices has 1 indices "
            r"out of range \(min 1, max 31\); expected 1-based vertex indices in 1\.\.30",
        ),
        ({"fv_indices": np.array([[0, 1, 2]]), "ft_indices": np.array([[1, 2, 3]])}, r"a 0 suggests 0-based"),
        (
            {"fv_indices": np.array([[1, 2, 3, 4, 5]]), "ft_indices": np.array([[1, 2, 3, 4, 5]])},
            r"fv_indices has shape \(1, 5\); expected \(F, 3\) triangles or \(F, 4\) quads",
        ),
        ({"ft_indices": np.array([[1, 2, 3]])}, r"ft_indices has shape \(1, 3\); expected the shape of fv_indices"),
        ({"ft_indices": _grid_faces() + V}, r"ft_indices has \d+ indices out of range.*texcoord indices in 1\.\.30"),
        ({"texcoords": np.zeros((V, 3))}, r"texcoords has shape \(30, 3\).*expected \(T, 2\)"),
        ({"fv_indices": _grid_faces() + 0.5}, r"fv_indices has dtype float64; expected integer indices"),
        ({"lm_list_v16": np.arange(60)}, r"lm_list_v16 has 60 entries; expected 68"),
        (
            {"lm_list_v16": np.r_[np.arange(67) % V, V + 5]},
            r"lm_list_v16 holds indices 0\.\.35, outside the "
            r"0-based vertex range 0\.\.29",
        ),
        ({"lm_list_v16": np.r_[np.arange(67) % V, V]}, r"lm_list_v16 holds both 0 and V=30"),
    ],
)
def test_bad_file_contents(tmp_path, changes, pattern):
    with pytest.raises(InputFileError, match=pattern):
        load_facescape_bilinear(write(tmp_path / "bad.npz", **changes))


def test_bad_arguments(tmp_path):
    path = write(tmp_path / "ok.npz")
    with pytest.raises(ShapeError, match=r"length_unit_cm must be a positive number.*got -1"):
        load_facescape_bilinear(path, length_unit_cm=-1)
    with pytest.raises(ShapeError, match=r"landmark_base must be 0, 1 or None \(detect from the file\), got 2"):
        load_facescape_bilinear(path, landmark_base=2)


def test_bad_coefficients(model):
    with pytest.raises(ShapeError, match="identity coefficients have 5 entries; this model has 4"):
        model.vertices(np.zeros(5))
    with pytest.raises(ShapeError, match="expression coefficients have 52 entries; this model has 51"):
        model.vertices(None, torch.zeros(52))
    with pytest.raises(ShapeError, match="NaN or infinity"):
        model.vertices(np.array([np.nan]), np.zeros(3))
    with pytest.raises(ShapeError, match=r"shape \(2, 4\) and expression coefficients of shape \(3, 51\).*broadcast"):
        model.vertices(np.zeros((2, N_ID)), np.zeros((3, 51)))
    with pytest.raises(ShapeError, match="must be a vector"):
        model.expression_basis_cm_at(np.float32(0))
    with pytest.raises(ShapeError, match="unknown expression name 'smile'"):
        model.expression_index("smile")
    assert model.expression_index("exp03") == 2
