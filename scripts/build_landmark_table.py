"""Rebuild `sdvae_addon/fit/mediapipe_to_ict68.json`: MediaPipe's 478 points -> ICT-FaceKit's 68 landmark vertices.

The table is derived from the face model itself: the ICT neutral face is rendered the way scans are (Workbench,
grey, orthographic, from its own front, framed as `detect_scan_landmarks` frames a face), MediaPipe finds its 478
points, and each of the 68 landmark vertices, projected into that picture, is written as a barycentric combination
of the three MediaPipe points of the Delaunay triangle (of the 478 points in the picture) that holds it.

    .venv/bin/python scripts/build_landmark_table.py [--out PATH] [--ict-facekit PATH] [--mediapipe-model PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sdvae_addon.paths import atomic_path, scratch_blender_user  # noqa: E402

scratch_blender_user("sdvae-landmark-table-")


def build(ict_path=None, model_path=None, size_px: int | None = None) -> dict:
    from scipy.spatial import Delaunay

    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit import landmarks as lm
    from sdvae_addon.fit.mediapipe_model import FaceFinder, sha256_of

    size_px = size_px or lm.SIZE_PX
    model = load_ict(ict_path)
    vertices = model.neutral_cm.astype(np.float64)
    faces = lm.model_render_triangles(model)
    ids = model.landmark_vertices.astype(np.int64)
    # ICT's axes are the view's (Y up, +Z out of the face): the identity similarity is the model's frontal pose.
    view = lm.frontal_view((1.0, np.eye(3), np.zeros(3)), _Reference(vertices[ids]), size_px)
    (picture,) = lm.blender_renderer()(vertices, faces, [view], size_px)
    with FaceFinder(model_path) as finder:
        score = finder.score(picture)
        mp_px = finder.landmarks_px(picture)
        path = finder.model_path
    if mp_px is None:
        raise SystemExit("MediaPipe found no face on the rendered ICT neutral: the renderer or the model is broken")
    xy = view.to_view(vertices[ids])[:, :2]
    scale = 2.0 * view.half_extent / size_px  # cm per pixel
    target_px = np.stack([(xy[:, 0] + view.half_extent) / scale, (view.half_extent - xy[:, 1]) / scale], axis=1)
    tri = Delaunay(mp_px)
    simplex = tri.find_simplex(target_px)
    centroids = mp_px[tri.simplices].mean(1)
    outside = simplex < 0
    for k in np.flatnonzero(outside):  # beyond MediaPipe's face oval: the nearest triangle, extrapolated
        simplex[k] = int(np.argmin(np.linalg.norm(centroids - target_px[k], axis=1)))
    idx = tri.simplices[simplex]  # (68, 3)
    weights = np.empty((68, 3))
    for k in range(68):
        a = np.vstack([mp_px[idx[k]].T, np.ones(3)])
        weights[k] = np.linalg.solve(a, np.array([*target_px[k], 1.0]))
    nearest = np.linalg.norm(mp_px[None] - target_px[:, None], axis=2).min(1) * scale * 10.0
    return {
        "about": "MediaPipe Face Landmarker's 478 points -> ICT-FaceKit's 68 Multi-PIE landmark vertices; each "
        "landmark = sum(weights[k][j] * point[mediapipe_indices[k][j]]) in the picture. Built by "
        "scripts/build_landmark_table.py from a render of the ICT neutral face.",
        "landmark_vertices": ids.tolist(),
        "mediapipe_indices": idx.astype(int).tolist(),
        "weights": np.round(weights, 6).tolist(),
        "model_landmarks_cm": np.round(vertices[ids], 5).tolist(),
        "meta": {
            "face_model": model.name,
            "mediapipe_model_sha256": sha256_of(path),
            "size_px": size_px,
            "half_extent_cm": view.half_extent,
            "detector_score": round(float(score), 4),
            "outside_mediapipe_mesh": [int(k) for k in np.flatnonzero(outside)],
            "nearest_point_mm_median": round(float(np.median(nearest)), 3),
            "nearest_point_mm_max": round(float(nearest.max()), 3),
        },
    }


class _Reference:
    """What `frontal_view` reads of a table: the landmark layout it frames."""

    def __init__(self, model_landmarks_cm):
        self.model_landmarks_cm = model_landmarks_cm


def to_json(table: dict) -> str:
    """Indented JSON with one row of a table per line (short, diffable)."""
    lines = ["{"]
    items = list(table.items())
    for i, (key, value) in enumerate(items):
        end = "," if i < len(items) - 1 else ""
        if isinstance(value, list) and value and isinstance(value[0], list):
            rows = ",\n".join("  " + json.dumps(row) for row in value)
            lines.append(f" {json.dumps(key)}: [\n{rows}\n ]{end}")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}{end}")
    return "\n".join(lines) + "\n}\n"


def main(argv=None) -> int:
    from sdvae_addon.fit.landmarks import TABLE_PATH

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(TABLE_PATH), help="where to write the table (default: the committed one)")
    ap.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    ap.add_argument("--mediapipe-model", metavar="PATH", help="face_landmarker.task (default: the search order)")
    args = ap.parse_args(argv)
    table = build(args.ict_facekit, args.mediapipe_model)
    with atomic_path(args.out) as tmp:
        tmp.write_text(to_json(table))
    print(f"{args.out}: 68 landmarks, {len(table['meta']['outside_mediapipe_mesh'])} outside MediaPipe's mesh, "
          f"nearest MediaPipe point median {table['meta']['nearest_point_mm_median']} mm")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
