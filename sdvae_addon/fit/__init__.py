"""Fitting the face model and SDVAE to data: scan landmarks (MediaPipe on renders), scan fitting."""
