"""Operators: one per file; `classes` is registered in order and unregistered in reverse."""

from .add_face import SDVAE_OT_add_face
from .get_face_model import SDVAE_OT_get_face_model
from .test_pattern import SDVAE_OT_test_pattern

classes = (SDVAE_OT_get_face_model, SDVAE_OT_add_face, SDVAE_OT_test_pattern)
