"""The Blender layer: turns the core's arrays into bpy data (face object, detail image) and back. Imports bpy."""
