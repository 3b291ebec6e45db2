"""Facial detail: displacement maps in mm, their file formats, and their composition onto the face (eq. 3)."""
