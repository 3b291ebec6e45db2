"""Fitting the face model and SDVAE to a 3D face scan (paper §4.1): scans, landmarks, similarity, shape, detail."""
