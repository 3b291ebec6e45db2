"""Shared fixtures. Blender is the bpy module: its user resources go to a temporary folder set before bpy loads."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
ICT_ARCHIVE = SHARED / "assets" / "ict-facekit" / "FaceXModel.tar.xz"
MEDIAPIPE_MODEL = SHARED / "assets" / "mediapipe" / "face_landmarker.task"
LEE_PERRY_SMITH = SHARED / "assets" / "scans" / "LeePerrySmith" / "LeePerrySmith.glb"

# Before anything imports bpy: a throw-away Blender user folder (removed at exit), so tests never touch a real
# installation and leave no ~175 MB folder behind.
sys.path.insert(0, str(ROOT))
from sdvae_addon.paths import scratch_blender_user  # noqa: E402

scratch_blender_user("sdvae-test-blender-")
if "SDVAE_ICT_FACEKIT" not in os.environ and ICT_ARCHIVE.exists():
    os.environ["SDVAE_ICT_FACEKIT"] = str(ICT_ARCHIVE)
if "SDVAE_MEDIAPIPE_MODEL" not in os.environ and MEDIAPIPE_MODEL.exists():
    os.environ["SDVAE_MEDIAPIPE_MODEL"] = str(MEDIAPIPE_MODEL)


def need_ict():
    if not os.environ.get("SDVAE_ICT_FACEKIT"):
        pytest.skip("ICT-FaceKit archive not available (expected ../shared/assets/ict-facekit/FaceXModel.tar.xz)")


def need_mediapipe():
    """Automatic landmarks need mediapipe, its model bundle and bpy (the renderer)."""
    pytest.importorskip("mediapipe")
    pytest.importorskip("bpy")
    if not os.environ.get("SDVAE_MEDIAPIPE_MODEL"):
        pytest.skip("MediaPipe face_landmarker.task not available (expected ../shared/assets/mediapipe/)")


@pytest.fixture(scope="session")
def ict_model():
    """The ICT-FaceKit model from ../shared (unpacked once per machine into the user cache)."""
    need_ict()
    from sdvae_addon.facemodel.ict import load_ict

    return load_ict()


@pytest.fixture(scope="session")
def ict_folder(ict_model):
    """The unpacked FaceXModel folder behind `ict_model` (read-only: never modify it)."""
    from sdvae_addon.facemodel.ict import _folder_of, locate_ict

    return _folder_of(locate_ict().path)


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    """The extension zip users install: `make build`'s (SDVAE_EXTENSION_ZIP), else built now the same way."""
    env = os.environ.get("SDVAE_EXTENSION_ZIP")
    if env:
        return Path(env).resolve()
    sys.path.insert(0, str(ROOT / "tools"))
    import build_extension

    return build_extension.build(tmp_path_factory.mktemp("dist"))


@pytest.fixture(scope="session")
def addon(extension_zip):
    """bpy with the extension installed from its zip and enabled; yields the extension's package module."""
    need_ict()
    import importlib

    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True
    )
    assert result == {"FINISHED"}, result
    pkg = importlib.import_module("bl_ext.user_default.sdvae")
    yield pkg


@pytest.fixture
def clean_scene(addon):
    """An empty scene with the extension still enabled."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.images, bpy.data.textures, bpy.data.materials):
        for block in list(coll):
            coll.remove(block)
    return bpy.context.scene
