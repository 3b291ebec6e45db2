"""Typed, user-facing errors: every layer (CLI, Blender operators) catches `SdvaeError` and shows its message."""

from __future__ import annotations


class SdvaeError(Exception):
    """Base class of every error this project raises on purpose; the message says what to do."""


class AssetError(SdvaeError):
    """A required asset (face model, checkpoint) is missing, incomplete or corrupt."""


class InputFileError(SdvaeError):
    """A user-supplied file cannot be read or does not hold what it should."""


class ShapeError(SdvaeError):
    """An array has the wrong shape, dtype or values (NaN, out of range)."""


class CheckpointError(SdvaeError):
    """A model checkpoint is missing, corrupt, truncated or does not match its configuration."""


class MissingDependencyError(SdvaeError):
    """An optional Python package is needed for this feature and is not installed."""


class DownloadError(SdvaeError):
    """A download failed (offline, wrong checksum); the message says how to provide the file locally."""


class FitError(SdvaeError):
    """Fitting the face model to a scan cannot proceed (no face found, too few landmarks, a fit that diverged)."""


class UnitsError(FitError):
    """A scan's length unit cannot be guessed from its size, or disagrees with the unit given."""


class FitCancelled(FitError):
    """The user cancelled a fit; nothing was written."""


class ExportError(SdvaeError):
    """A batch export cannot start (frame range, output folder) or one of its frames failed."""


class LandmarkError(FitError):
    """Automatic landmarks failed (no face found on the scan, or nothing to render); the message says what to give."""
