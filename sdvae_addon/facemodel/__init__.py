"""Large-scale face models (ICT-FaceKit, FaceScape bilinear): topology, UVs, landmarks and vertices()."""
