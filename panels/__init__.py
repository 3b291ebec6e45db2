"""Sidebar panels and menu entries: draw() only, no logic."""

from .sidebar import VIEW3D_PT_sdvae_face, menu_func_add_mesh

__all__ = ["classes", "menu_func_add_mesh"]

classes = (VIEW3D_PT_sdvae_face,)
