"""ICT-FaceKit: counts, the linear model against the upstream OBJs, torch, the cache, and bad input."""

from __future__ import annotations

import os
import shutil
import tarfile

import numpy as np
import pytest

from sdvae_addon.errors import AssetError, InputFileError, ShapeError
from sdvae_addon.facemodel import ict
from sdvae_addon.facemodel.obj import read_obj_positions


def test_counts(ict_model):
    m = ict_model
    assert m.num_vertices == 26719
    assert m.topology.num_polygons == 26384
    assert m.num_expressions == 53 and m.expression_names[0] == "browDown_L" and "jawOpen" in m.expression_names
    assert m.num_identities == 100
    assert m.landmark_vertices.shape == (68,) and m.landmark_vertices.max() < 9409  # all on the face
    assert set(np.unique(m.topology.polygon_sizes)) == {3, 4}
    assert len(m.topology.uvs) == 28911
    assert len(m.skin_vertices) == 11248 and m.skin_vertices.max() == 11247


@pytest.mark.parametrize("k", [0, 7, 42, 99])
def test_identity_modes_reproduce_upstream_objs(ict_model, ict_folder, k):
    coeff = np.zeros(100, np.float32)
    coeff[k] = 1.0
    want = read_obj_positions(ict_folder / f"identity{k:03d}.obj")
    np.testing.assert_allclose(ict_model.vertices(coeff, None), want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", ["jawOpen", "mouthSmile_L", "browInnerUp_R", "eyeBlink_L"])
def test_expressions_reproduce_upstream_objs(ict_model, ict_folder, name):
    coeff = np.zeros(53, np.float32)
    coeff[ict_model.expression_index(name)] = 1.0
    want = read_obj_positions(ict_folder / f"{name}.obj")
    got = ict_model.vertices(np.zeros(100, np.float32), coeff)
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)
    assert np.abs(got - ict_model.neutral_cm).max() > 0.1  # the expression really moves the mesh (cm)


def test_linear_combination_and_batch(ict_model):
    rng = np.random.default_rng(0)
    ids = rng.normal(size=(3, 100)).astype(np.float32)
    exps = rng.uniform(0, 1, size=(3, 53)).astype(np.float32)
    batch = ict_model.vertices(ids, exps)
    assert batch.shape == (3, 26719, 3)
    by_hand = (
        ict_model.neutral_cm
        + np.einsum("i,ivc->vc", ids[1], ict_model.identity_basis_cm)
        + np.einsum("e,evc->vc", exps[1], ict_model.expression_basis_cm)
    )
    np.testing.assert_allclose(batch[1], by_hand, atol=2e-4)
    few = ict_model.vertices(ids[0, :10])  # the first ten identity modes only
    np.testing.assert_allclose(
        few, ict_model.neutral_cm + np.einsum("i,ivc->vc", ids[0, :10], ict_model.identity_basis_cm[:10]), atol=2e-4
    )


def test_torch_vertices_match_and_differentiate(ict_model):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    ids = rng.normal(size=(2, 100)).astype(np.float32)
    exps = rng.uniform(0, 1, size=(2, 53)).astype(np.float32)
    ti = torch.tensor(ids, requires_grad=True)
    te = torch.tensor(exps, requires_grad=True)
    out = ict_model.vertices(ti, te)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 26719, 3)
    np.testing.assert_allclose(out.detach().numpy(), ict_model.vertices(ids, exps), atol=1e-4)
    # d(sum of vertex 100's x)/d(identity k) = identity_basis[k, 100, 0]
    out[:, 100, 0].sum().backward()
    np.testing.assert_allclose(ti.grad[0].numpy(), ict_model.identity_basis_cm[:, 100, 0], atol=1e-6)
    np.testing.assert_allclose(te.grad[1].numpy(), ict_model.expression_basis_cm[:, 100, 0], atol=1e-6)


def test_bad_coefficients(ict_model):
    with pytest.raises(ShapeError, match="101 entries; this model has 100"):
        ict_model.vertices(np.zeros(101))
    with pytest.raises(ShapeError, match="NaN"):
        ict_model.vertices(None, np.full(53, np.nan))
    with pytest.raises(ShapeError, match="unknown expression name 'smile'"):
        ict_model.expression_index("smile")


def test_second_load_uses_cache(ict_model, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("parsed OBJs although a cache exists")

    monkeypatch.setattr(ict, "_parse_folder", boom)
    monkeypatch.setattr(ict, "_content_key", boom)  # not even re-hashed: found through sizes and times
    m = ict.load_ict()
    np.testing.assert_array_equal(m.expression_basis_cm, ict_model.expression_basis_cm)
    assert m.meta["cache"].endswith(".npz")


def test_location_order(ict_folder, monkeypatch, tmp_path):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv(ict.ENV_VAR, str(ict_folder))
    assert ict.locate_ict().how == "environment"
    assert ict.locate_ict(ict_folder).how == "argument"
    monkeypatch.delenv(ict.ENV_VAR)
    with pytest.raises(AssetError, match="fetch ict-facekit"):
        ict.locate_ict()
    (tmp_path / "cache" / "ict-facekit").mkdir(parents=True)
    os.symlink(ict_folder, tmp_path / "cache" / "ict-facekit" / "FaceXModel")
    assert ict.locate_ict().how == "user cache"
    with pytest.raises(AssetError, match="not found at .*nowhere"):
        ict.locate_ict(tmp_path / "nowhere")
    monkeypatch.setenv(ict.ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(AssetError, match="SDVAE_ICT_FACEKIT"):
        ict.locate_ict()


def _linked_copy(src, dst):
    """A FaceXModel folder of symlinks to `src`, so a test can damage one file without copying 387 MB."""
    dst.mkdir()
    for p in src.iterdir():
        os.symlink(p, dst / p.name)
    return dst


def test_truncated_obj(ict_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    folder = _linked_copy(ict_folder, tmp_path / "FaceXModel")
    data = (ict_folder / "identity003.obj").read_bytes()
    (folder / "identity003.obj").unlink()
    (folder / "identity003.obj").write_bytes(data[: len(data) // 5])
    damaged = r"identity003.obj(: vertex line \d+ has \d numbers| has \d+ vertices, expected 26719)"
    with pytest.raises(InputFileError, match=damaged):
        ict.load_ict(folder)


def test_wrong_vertex_count(ict_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    folder = _linked_copy(ict_folder, tmp_path / "FaceXModel")
    (folder / "generic_neutral_mesh.obj").unlink()
    (folder / "generic_neutral_mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n")
    with pytest.raises(InputFileError, match="has 3 vertices, expected 26719"):
        ict.load_ict(folder)


def test_missing_files_and_folder(ict_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    folder = _linked_copy(ict_folder, tmp_path / "FaceXModel")
    (folder / "jawOpen.obj").unlink()
    with pytest.raises(AssetError, match="missing jawOpen.obj"):
        ict.load_ict(folder)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(AssetError, match="not an ICT-FaceKit FaceXModel folder"):
        ict.load_ict(empty)


def test_corrupt_archive(tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    bad = tmp_path / "FaceXModel.tar.xz"
    bad.write_bytes(b"\xfd7zXZ\x00\x00garbage" * 100)
    with pytest.raises(AssetError, match="corrupt or not an archive"):
        ict.load_ict(bad)
    other = tmp_path / "other.tar.gz"
    (tmp_path / "readme.txt").write_text("hello")
    with tarfile.open(other, "w:gz") as tf:
        tf.add(tmp_path / "readme.txt", arcname="stuff/readme.txt")
    with pytest.raises(AssetError, match="holds no FaceXModel folder"):
        ict.load_ict(other)
    assert not any((tmp_path / "cache" / "ict-facekit").glob("unpacked-*")), "a failed unpack left files behind"


def test_damaged_cache_is_rebuilt(ict_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    folder = _linked_copy(ict_folder, tmp_path / "FaceXModel")
    first = ict.load_ict(folder)
    cache_file = next((tmp_path / "cache" / "ict-facekit").glob("model-*.npz"))
    cache_file.write_bytes(b"not a zip")
    again = ict.load_ict(folder)
    np.testing.assert_array_equal(again.neutral_cm, first.neutral_cm)
    shutil.rmtree(tmp_path / "cache")
