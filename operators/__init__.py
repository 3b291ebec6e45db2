"""Operators: one per file; `classes` is registered in order and unregistered in reverse."""

from .add_face import SDVAE_OT_add_face
from .test_pattern import SDVAE_OT_test_pattern

classes = (SDVAE_OT_add_face, SDVAE_OT_test_pattern)
