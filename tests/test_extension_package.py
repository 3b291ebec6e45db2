"""The extension zip: the manifest validates, tests and dev files stay out, the version lives in the manifest only."""

from __future__ import annotations

import re
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_manifest_validates_with_blender_cli():
    import importlib

    import bpy  # noqa: F401  (puts Blender's bundled add-ons, bl_pkg among them, on sys.path)

    cli = importlib.import_module("bl_pkg.bl_extension_cli")

    assert cli.cli_extension_handler(["validate", str(ROOT)]) in (0, None)


def test_zip_contents(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    for required in (
        "sdvae_addon/facemodel/ict.py",
        "sdvae_addon/detail/compose.py",
        "operators/add_face.py",
        "panels/sidebar.py",
        "bridge/face_object.py",
        "bridge/scan_render.py",  # automatic scan landmarks render inside Blender ...
        "sdvae_addon/fit/mediapipe_to_ict68.json",  # ... and need the committed table
        "operators/fit_scan.py",
        "operators/fit_image.py",  # Fit to Photo and Track Video, and their core
        "operators/track_video.py",
        "bridge/photo_fit.py",
        "sdvae_addon/fit/video.py",
    ):
        assert required in names, required
    for name in names:
        assert not name.startswith(("tests/", "tools/", "scripts/", ".ci/", "docs/", ".venv/", "dist/")), name
        assert "__pycache__" not in name and not name.endswith((".zip", ".blend")), name
    manifest = tomllib.loads(zipfile.ZipFile(extension_zip).read("blender_manifest.toml").decode())
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"] and "files" in manifest["permissions"]


def test_version_lives_in_manifest_only():
    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    from sdvae_addon import version as core_version

    assert core_version() == version
    pattern = re.compile(r"""(?m)^\s*(__version__\s*=|bl_info\s*=|version\s*=\s*["']\d+\.\d+)""")
    for p in ROOT.rglob("*.py"):
        if ".venv" in p.parts or ".venv45" in p.parts or "tests" in p.parts:
            continue
        assert not pattern.search(p.read_text()), f"{p} defines a version; it belongs in blender_manifest.toml"
