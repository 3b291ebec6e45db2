"""Fitting the face model and SDVAE to a 3D face scan (paper §4.1: scans, landmarks, similarity, shape, detail), a
photo and a video (§4.2: `image*`, `photo`, `video*`)."""
