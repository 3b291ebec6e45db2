"""Render-farm batch export without bpy: frame ranges and chunks, the .blend header check, the manifest that makes
exports idempotent and resumable, the summary, and the command's arguments (the Blender side is `bridge/farm.py`)."""
