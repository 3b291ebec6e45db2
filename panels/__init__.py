"""Sidebar panels and menu entries: draw() only, no logic."""

from .sidebar import (
    VIEW3D_PT_sdvae_age_expression,
    VIEW3D_PT_sdvae_animation,
    VIEW3D_PT_sdvae_bake,
    VIEW3D_PT_sdvae_face,
    VIEW3D_PT_sdvae_identity,
    menu_func_add_mesh,
)

__all__ = ["classes", "menu_func_add_mesh"]

classes = (
    VIEW3D_PT_sdvae_face,
    VIEW3D_PT_sdvae_identity,
    VIEW3D_PT_sdvae_age_expression,
    VIEW3D_PT_sdvae_animation,
    VIEW3D_PT_sdvae_bake,
)
