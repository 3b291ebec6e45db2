"""Operators; `classes` is registered in order and unregistered in reverse."""

from ..bridge.dependencies import SDVAE_OT_install_mediapipe, SDVAE_OT_install_torch
from .add_face import SDVAE_OT_add_face
from .bake import SDVAE_OT_bake_map, SDVAE_OT_bake_sequence, SDVAE_OT_bake_wrinkle_maps
from .fit_image import SDVAE_OT_fit_image
from .fit_scan import SDVAE_OT_fit_scan
from .generate import SDVAE_OT_add_control_rig, SDVAE_OT_generate, SDVAE_OT_import_expression
from .get_face_model import SDVAE_OT_get_face_model
from .test_pattern import SDVAE_OT_test_pattern
from .track_video import SDVAE_OT_track_video

classes = (
    SDVAE_OT_get_face_model,
    SDVAE_OT_add_face,
    SDVAE_OT_test_pattern,
    SDVAE_OT_generate,
    SDVAE_OT_add_control_rig,
    SDVAE_OT_import_expression,
    SDVAE_OT_bake_map,
    SDVAE_OT_bake_sequence,
    SDVAE_OT_bake_wrinkle_maps,
    SDVAE_OT_install_torch,
    SDVAE_OT_install_mediapipe,
    SDVAE_OT_fit_scan,
    SDVAE_OT_fit_image,
    SDVAE_OT_track_video,
)
