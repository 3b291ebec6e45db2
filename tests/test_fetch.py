"""`fetch ict-facekit`: verified install from a local archive, refusal of damaged archives, offline message."""

from __future__ import annotations

import io
import tarfile

import pytest
from conftest import ICT_ARCHIVE

from sdvae_addon.errors import AssetError, DownloadError
from sdvae_addon.facemodel import fetch, ict
from sdvae_addon.facemodel.ict_checksums import ICT_FACEKIT_SHA256


def test_checksums_embedded_match_shared_list():
    lines = (ICT_ARCHIVE.parent / "SHA256SUMS").read_text().split("\n") if ICT_ARCHIVE.exists() else []
    if not lines:
        pytest.skip("../shared SHA256SUMS not available")
    listed = {ln.split()[1].removeprefix("FaceXModel/"): ln.split()[0] for ln in lines if ln.strip()}
    assert listed == ICT_FACEKIT_SHA256 and len(listed) == 160


def test_fetch_from_local_archive_installs_verified_copy(tmp_path, monkeypatch):
    if not ICT_ARCHIVE.exists():
        pytest.skip("ICT-FaceKit archive not available")
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv(ict.ENV_VAR, raising=False)
    path = fetch.fetch_ict_facekit(from_file=ICT_ARCHIVE)
    assert path == tmp_path / "cache" / "ict-facekit" / "FaceXModel"
    assert fetch.verify_facexmodel(path) == []
    assert ict.locate_ict().how == "user cache"
    # A second fetch finds the verified copy and changes nothing.
    mtime = (path / "jawOpen.obj").stat().st_mtime_ns
    assert fetch.fetch_ict_facekit(from_file=ICT_ARCHIVE) == path
    assert (path / "jawOpen.obj").stat().st_mtime_ns == mtime


def _tar_with(tmp_path, files: dict[str, bytes]):
    p = tmp_path / "ICT-FaceKit-test.tar.gz"
    with tarfile.open(p, "w:gz") as tf:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return p


def test_fetch_rejects_archive_that_fails_verification(tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    archive = _tar_with(
        tmp_path,
        {
            "ICT-FaceKit-x/FaceXModel/generic_neutral_mesh.obj": b"v 0 0 0\n",
            "ICT-FaceKit-x/FaceXModel/vertex_indices.json": b"{}",
        },
    )
    with pytest.raises(AssetError, match=r"160 of 160 files fail verification"):
        fetch.fetch_ict_facekit(from_file=archive)
    assert not (tmp_path / "cache" / "ict-facekit" / "FaceXModel").exists()


def test_fetch_offline_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(DownloadError, match="--from-file"):
        fetch.fetch_ict_facekit(url="http://127.0.0.1:9/ict.tar.gz")
    assert not any((tmp_path / "cache" / "ict-facekit").glob(".fetch-*"))


def test_fetch_missing_local_file(tmp_path, monkeypatch):
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(AssetError, match="file not found"):
        fetch.fetch_ict_facekit(from_file=tmp_path / "nope.tar.gz")
