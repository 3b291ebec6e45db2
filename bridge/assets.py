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


def face_model_status(context=None) -> str:
    """'' when the face model can be found, else the reason (cheap: file-system checks only, for panels)."""
    from ..sdvae_addon.errors import SdvaeError
    from ..sdvae_addon.facemodel.ict import locate_ict

    prefs = preferences(context)
    try:
        locate_ict((prefs.ict_facekit_path or None) if prefs is not None else None)
    except SdvaeError as e:
        return str(e)
    return ""


def clear():
    _MODELS.clear()
