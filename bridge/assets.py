"""Face models loaded once per Blender session (the core's cache makes a fresh load take well under a second)."""

from __future__ import annotations

from ..sdvae_addon.facemodel.ict import load_ict
from .properties import preferences

_MODELS: dict = {}


def face_model(context=None):
    """The ICT-FaceKit model at the path in the preferences (or the core's default order)."""
    prefs = preferences(context)
    path = (prefs.ict_facekit_path or None) if prefs is not None else None
    if path not in _MODELS:
        _MODELS[path] = load_ict(path)
    return _MODELS[path]


def clear():
    _MODELS.clear()
