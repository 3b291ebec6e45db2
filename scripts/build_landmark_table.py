"""Rebuild `sdvae_addon/fit/mediapipe_to_ict68.json` (scans) or, with `--photo`, `mediapipe_to_ict68_photo.json`
(photos and video): MediaPipe's 478 points -> ICT-FaceKit's 68 landmark vertices.

The table is derived from the face model itself. ICT faces are rendered the way scans are (Workbench, grey,
orthographic, from their own front, framed as `detect_scan_landmarks` frames a face): the neutral and 31 random
identities with mild expressions (a seed of its own, never the tests'). MediaPipe finds its 478 points on each;
each of the 68 landmark vertices, projected into the pictures, is written as a weighted sum of the 8 MediaPipe points
nearest to it (weights summing to 1, least squares over all pictures with a small ridge). On held-out random faces
this halves the jaw line's bias against a barycentric table from the neutral alone (README: figures).

The photo table (`--photo`) is solved the same way on what a photo shows instead: Blender Cycles renders
(`evaluate_image.cycles_scene`: skin albedo with eyebrows and lips, eyeballs with an iris, a random soft sun) of
random identities and mild expressions in random poses (yaw ±25°, pitch ±12°, roll ±6°), distances and focal
lengths, through a perspective camera; seeds of their own, never `eval-fit image`'s (about 10 s a render).

    .venv/bin/python scripts/build_landmark_table.py [--photo] [--faces N] [--out PATH] [--ict-facekit PATH]
        [--mediapipe-model PATH]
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
PHOTO_FACES = 48
PHOTO_SEED = 7319  # eval-fit image draws its cases from seeds [0..] x case
PHOTO_SIZE_PX = 512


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


def _solve(points: list, targets: list, faces: int):
    """`solve_weights` over the renders MediaPipe found a face on, and each landmark's distance in px there."""
    if len(points) < faces // 2:
        raise SystemExit(f"MediaPipe found a face on only {len(points)} of {faces} renders: the renderer is broken")
    points, targets = np.array(points), np.array(targets)
    idx, weights = solve_weights(points, targets)
    fitted = np.einsum("kj,rkjd->rkd", weights, points[:, idx])
    return idx, weights, np.linalg.norm(fitted - targets, axis=2)


def _rows(ids, idx, weights, landmarks_cm) -> dict:
    return {
        "landmark_vertices": ids.tolist(),
        "mediapipe_indices": idx.astype(int).tolist(),
        "weights": np.round(weights, 6).tolist(),
        "model_landmarks_cm": np.round(landmarks_cm, 5).tolist(),
    }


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
    idx, weights, distance_px = _solve(points, targets, faces)
    resid_mm = distance_px * scale * 10.0
    return {
        "about": "MediaPipe Face Landmarker's 478 points -> ICT-FaceKit's 68 Multi-PIE landmark vertices; each "
        "landmark = sum(weights[k][j] * point[mediapipe_indices[k][j]]) in the picture. Built by "
        "scripts/build_landmark_table.py from renders of ICT faces.",
        **_rows(ids, idx, weights, neutral_landmarks),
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


def photo_renders(model, model_path=None, faces: int = PHOTO_FACES, cache: Path | None = None, progress=print):
    """The photo table's renders and MediaPipe on them: a list of (points (478, 2) px, projections of the face
    part's vertices (F, 2) px, detector score), None where MediaPipe found no face. `cache`: a folder that keeps
    each render's result (face{r}.npz) so that a rebuild does not render again."""
    import tempfile

    from scipy.spatial.transform import Rotation

    from sdvae_addon.fit.evaluate_image import cycles_scene, render
    from sdvae_addon.fit.image_fit import Camera, project
    from sdvae_addon.fit.mediapipe_model import FaceFinder

    a, b = model.parts["face"]
    size = PHOTO_SIZE_PX
    zero_map = np.zeros((256, 256), np.float32)
    out = []
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    with FaceFinder(model_path) as finder, tempfile.TemporaryDirectory(prefix="sdvae-photo-table-") as tmp:
        for r in range(faces):
            stored = None if cache is None else cache / f"face{r}.npz"
            if stored is not None and stored.is_file():
                d = np.load(stored)
                out.append(None if d["points"].size == 0 else (d["points"], d["projected"], float(d["score"])))
                continue
            rng = np.random.default_rng([PHOTO_SEED, r])
            ident = rng.normal(0, 0.8, model.num_identities).astype(np.float32)
            expr = np.clip(rng.normal(0, EXPRESSION_SD, model.num_expressions), 0, 1).astype(np.float32)
            euler = [rng.uniform(-25, 25), rng.uniform(-12, 12), rng.uniform(-6, 6)]
            rot = Rotation.from_euler("yxz", euler, degrees=True).as_matrix()
            t = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(40, 60)])
            focal_mm = float(rng.uniform(35, 85))
            cam = Camera.for_picture(size, size, focal_mm)
            t[2] *= focal_mm / 50.0  # the face keeps about its size in the picture
            v_cam = np.asarray(model.vertices(ident, expr), np.float64) @ rot.T + t
            scene = cycles_scene(model, v_cam, cam, zero_map, rng, seed=r)
            picture = render(scene, Path(tmp) / f"face{r}.png")
            px = finder.landmarks_px(picture)
            progress(f"render {r + 1}/{faces}: " + ("no face" if px is None else "ok"))
            item = None if px is None else (px, project(v_cam[a : b + 1], cam), finder.score(picture))
            if stored is not None:
                np.savez(stored, points=np.zeros(0) if item is None else item[0],
                         projected=np.zeros(0) if item is None else item[1],
                         score=0.0 if item is None else item[2])  # fmt: skip
            out.append(item)
    return out


def build_photo(ict_path=None, model_path=None, faces: int = PHOTO_FACES, progress=print,
                cache: Path | None = None) -> dict:  # fmt: skip
    from sdvae_addon.facemodel.ict import load_ict
    from sdvae_addon.fit.mediapipe_model import locate_face_landmarker, sha256_of

    model = load_ict(ict_path)
    ids = model.landmark_vertices.astype(np.int64)
    a = model.parts["face"][0]
    size = PHOTO_SIZE_PX
    found = [x for x in photo_renders(model, model_path, faces, cache, progress) if x is not None]
    points = [p for p, _, _ in found]
    targets = [proj[ids - a] for _, proj, _ in found]
    scores = [s for _, _, s in found]
    widths = [float(np.ptp(t[:, 0])) for t in targets]
    path = locate_face_landmarker(model_path)
    idx, weights, distance_px = _solve(points, targets, faces)
    resid = distance_px / np.array(widths)[:, None]  # in face widths
    return {
        "about": "MediaPipe Face Landmarker's 478 points -> ICT-FaceKit's 68 Multi-PIE landmark vertices, for "
        "photos; each landmark = sum(weights[k][j] * point[mediapipe_indices[k][j]]) in the picture. Built by "
        "scripts/build_landmark_table.py --photo from Cycles renders of ICT faces with eyes and eyebrows.",
        **_rows(ids, idx, weights, model.neutral_cm[ids].astype(np.float64)),
        "meta": {
            "face_model": model.name,
            "mediapipe_model_sha256": sha256_of(path),
            "size_px": size,
            "renders": len(points),
            "seed": PHOTO_SEED,
            "detector_score_min": round(float(min(scores)), 4),
            "fit_residual_face_widths_median": round(float(np.median(resid)), 4),
            "fit_residual_face_widths_p90": round(float(np.percentile(resid, 90)), 4),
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
    from sdvae_addon.fit.landmarks import PHOTO_TABLE_PATH, TABLE_PATH

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photo", action="store_true", help="the photo table, from Cycles renders (about 8 minutes)")
    ap.add_argument("--faces", type=int, help=f"renders (default {FACES}; {PHOTO_FACES} with --photo)")
    ap.add_argument("--out", help="where to write the table (default: the committed one)")
    ap.add_argument("--cache", metavar="DIR", help="--photo: keep each render's points here, and reuse them")
    ap.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    ap.add_argument("--mediapipe-model", metavar="PATH", help="face_landmarker.task (default: the search order)")
    args = ap.parse_args(argv)
    out = args.out or str(PHOTO_TABLE_PATH if args.photo else TABLE_PATH)
    if args.photo:
        table = build_photo(args.ict_facekit, args.mediapipe_model, args.faces or PHOTO_FACES,
                            cache=Path(args.cache) if args.cache else None)  # fmt: skip
    else:
        table = build(args.ict_facekit, args.mediapipe_model, faces=args.faces or FACES)
    with atomic_path(out) as tmp:
        tmp.write_text(to_json(table))
    meta = table["meta"]
    if args.photo:
        print(f"{out}: 68 landmarks from {meta['renders']} renders; in the picture the table is "
              f"{meta['fit_residual_face_widths_median']:.2%} of the face's width off (median; p90 "
              f"{meta['fit_residual_face_widths_p90']:.2%})")  # fmt: skip
    else:
        print(f"{out}: 68 landmarks from {meta['renders']} renders; in the picture the table is "
              f"{meta['fit_residual_mm_median']} mm off (median; p90 {meta['fit_residual_mm_p90']} mm)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
