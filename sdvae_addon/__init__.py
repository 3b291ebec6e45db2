"""SDVAE facial detail core: face models, detail maps and their composition. Never imports bpy.

The version lives in `blender_manifest.toml` only; `version()` reads it.
"""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path

MANIFEST = Path(__file__).resolve().parent.parent / "blender_manifest.toml"


@functools.cache
def version() -> str:
    try:
        return str(tomllib.loads(MANIFEST.read_text())["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"
