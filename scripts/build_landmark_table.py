"""Rebuild `sdvae_addon/fit/mediapipe_to_ict68.json`: MediaPipe's 478 points -> ICT-FaceKit's 68 landmark vertices.

The table is derived from the face model itself. ICT faces are rendered the way scans are (Workbench, grey,
orthographic, from their own front, framed as `detect_scan_landmarks` frames a face): the neutral and 31 random
identities with mild expressions (a seed of its own, never the tests'). MediaPipe finds its 478 points on each;
each of the 68 landmark vertices, projected into the pictures, is written as a weighted sum of the 8 MediaPipe points
nearest to it (weights summing to 1, least squares over all pictures with a small ridge). On held-out random faces
this halves the jaw line's bias against a barycentric table from the neutral alone (README: figures).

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

FACES = 32  # the neutral + 31 random identities
SEED = 2026
NEIGHBOURS = 8  # MediaPipe points per landmark
RIDGE_PX2 = 100.0  # pulls the weights towards equal shares where the pictures do not decide them
IDENTITY_SD = 1.0  # identity coefficients ~ N(0, 1)
EXPRESSION_SD = 0.15  # expression coefficients ~ max(0, N(0, 0.15)): mild, mixed expressions


def training_faces(model, n: int = FACES, seed: int = SEED):
    """(V, 3) cm vertex arrays: the neutral first, then random identities with mild expressions."""
    rng = np.random.default_rng(seed)
    yield model.neutral_cm.astype(np.float64)
    for _ in range(n - 1):
        ident = rng.normal(0, IDENTITY_SD, model.num_identities).astype(np.float32)
        expr = np.clip(rng.normal(0, EXPRESSION_SD, model.num_expressions), 0, 1).astype(np.float32)
        yield model.vertices(ident, expr).astype(np.float64)


def solve_weights(
    points_px: np.ndarray, targets_px: np.ndarray, neighbours: int = NEIGHBOURS, ridge: float = RIDGE_PX2
):
    """Per landmark, the `neighbours` nearest MediaPipe points and weights w (sum 1) minimising
    sum over pictures |sum_j w_j p_j - x|² + ridge |w|².

    Args:
        points_px: (R, 478, 2) MediaPipe points in R pictures.
        targets_px: (R, 68, 2) the landmark vertices projected into the same pictures.
    Returns:
        ((68, n) int indices, (68, n) float weights).
    """
    mean = points_px.mean(0)
    k_all = targets_px.shape[1]
    idx = np.zeros((k_all, neighbours), dtype=np.int64)
    weights = np.zeros((k_all, neighbours))
    for k in range(k_all):
        near = np.argsort(np.linalg.norm(mean - targets_px[:, k].mean(0), axis=1))[:neighbours]
        a = np.concatenate([points_px[:, near, 0], points_px[:, near, 1]])  # (2R, n)
        b = np.concatenate([targets_px[:, k, 0], targets_px[:, k, 1]])
        n = len(near)
        kkt = np.block([[a.T @ a + ridge * np.eye(n), np.ones((n, 1))], [np.ones((1, n)), np.zeros((1, 1))]])
        weights[k] = np.linalg.solve(kkt, np.concatenate([a.T @ b, [1.0]]))[:n]
        idx[k] = near
    return idx, weights


def build(ict_path=None, model_path=None, size_px: int | None = None, faces: int = FACES) -> dict:
    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit import landmarks as lm
    from sdvae_addon.fit.mediapipe_model import FaceFinder, sha256_of

    size_px = size_px or lm.SIZE_PX
    model = load_ict(ict_path)
    tris = lm.model_render_triangles(model)
    ids = model.landmark_vertices.astype(np.int64)
    neutral_landmarks = model.neutral_cm[ids].astype(np.float64)
    render = lm.blender_renderer()
    points, targets, scores = [], [], []
    with FaceFinder(model_path) as finder:
        for vertices in training_faces(model, faces):
            # ICT's axes are the view's (Y up, +Z out of the face): the identity similarity is its frontal pose.
            view = lm.frontal_view((1.0, np.eye(3), np.zeros(3)), _Reference(vertices[ids]), size_px)
            (picture,) = render(vertices, tris, [view], size_px)
            px = finder.landmarks_px(picture)
            if px is None:
                continue
            scores.append(finder.score(picture))
            xy = view.to_view(vertices[ids])[:, :2]
            scale = 2.0 * view.half_extent / size_px  # cm per pixel
            targets.append(np.stack([(xy[:, 0] + view.half_extent) / scale, (view.half_extent - xy[:, 1]) / scale], 1))
            points.append(px)
        path = finder.model_path
    if len(points) < faces // 2:
        raise SystemExit(f"MediaPipe found a face on only {len(points)} of {faces} renders: the renderer is broken")
    points, targets = np.array(points), np.array(targets)
    idx, weights = solve_weights(points, targets)
    fitted = np.einsum("kj,rkjd->rkd", weights, points[:, idx])
    resid_mm = np.linalg.norm(fitted - targets, axis=2) * scale * 10.0
    return {
        "about": "MediaPipe Face Landmarker's 478 points -> ICT-FaceKit's 68 Multi-PIE landmark vertices; each "
        "landmark = sum(weights[k][j] * point[mediapipe_indices[k][j]]) in the picture. Built by "
        "scripts/build_landmark_table.py from renders of ICT faces.",
        "landmark_vertices": ids.tolist(),
        "mediapipe_indices": idx.astype(int).tolist(),
        "weights": np.round(weights, 6).tolist(),
        "model_landmarks_cm": np.round(neutral_landmarks, 5).tolist(),
        "meta": {
            "face_model": model.name,
            "mediapipe_model_sha256": sha256_of(path),
            "size_px": size_px,
            "half_extent_cm": lm.FACE_HALF_EXTENT_CM,
            "renders": len(points),
            "seed": SEED,
            "detector_score_min": round(float(min(scores)), 4),
            "fit_residual_mm_median": round(float(np.median(resid_mm)), 3),
            "fit_residual_mm_p90": round(float(np.percentile(resid_mm, 90)), 3),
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
    meta = table["meta"]
    print(f"{args.out}: 68 landmarks from {meta['renders']} renders; in the picture the table is "
          f"{meta['fit_residual_mm_median']} mm off (median; p90 {meta['fit_residual_mm_p90']} mm)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
