"""The last pass of `track` over the frames: each frame's 2nd-order SH light (constant albedo, the face's visible
skin vertices, linear colour) and overlay.mp4, the tracked face shaded by that light over the frame."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError, ShapeError
from ..paths import atomic_path
from .image_fit import project
from .image_light import sample_bilinear, shade, solve_sh, srgb_to_linear, vertex_normals, visible_vertices
from .video_fit import POSE_DIMS, single_thread

MIN_LIGHT_VERTICES = 50  # fewer visible skin vertices give no light for the frame


def frame_light(verts_cam: np.ndarray, normals: np.ndarray, rgb: np.ndarray, camera, candidates) -> np.ndarray | None:
    """(9, 3) SH coefficients (albedo 1, linear RGB) of one frame from its posed face (V, 3) cm and normals, or None
    when too little skin is visible."""
    vis = visible_vertices(verts_cam, normals, camera, candidates)
    if vis.sum() < MIN_LIGHT_VERTICES:
        return None
    colours = srgb_to_linear(sample_bilinear(rgb, project(verts_cam[vis], camera)) / 255.0)
    return solve_sh(normals[vis], colours)


def bridge_light(found: np.ndarray, sh: list) -> np.ndarray | None:
    """(N, 9, 3): the frames' SH, interpolated linearly over frames without one, held at the ends."""
    have = np.array([s is not None for s in sh]) & np.asarray(found, bool)
    if not have.any():
        return None
    known = np.flatnonzero(have)
    vals = np.array([sh[i] for i in known]).reshape(len(known), -1)
    idx = np.arange(len(sh))
    out = np.stack([np.interp(idx, known, vals[:, d]) for d in range(vals.shape[1])], 1)
    return out.reshape(len(sh), 9, 3)


def frames_pass(info, first, last, model, identity, result, camera, records, overlay_path: Path | None,
                light: bool) -> tuple[np.ndarray | None, list[float]]:  # fmt: skip
    """One pass over the frames: with `light`, each frame's SH light (bridged over frames without a face) and the
    seconds each took; with `overlay_path`, overlay.mp4 (atomically). Returns ((N, 9, 3) SH or None, seconds)."""
    import contextlib

    import cv2
    from scipy.spatial.transform import Rotation

    from .photo import face_vertices
    from .video import iter_frames

    a, b = model.parts["face"]
    tri = model.topology.triangles()
    tri = tri[(tri >= a).all(1) & (tri <= b).all(1)] - a  # the face part's own vertex numbers
    candidates = face_vertices(model) - a
    landmarks = np.asarray(model.landmark_vertices) - a
    if not ((landmarks >= 0) & (landmarks <= b - a)).all():
        raise ShapeError(f"the face model's landmark vertices lie outside its face part {a}-{b}")
    ident = np.asarray(identity["identity"], np.float32)
    found = np.asarray(result["found"], bool)
    faced = np.flatnonzero(found)
    inside = np.zeros(len(found), bool)  # frames between the first and the last face: interpolated
    inside[faced[0] : faced[-1] + 1] = True
    sh: list = [None] * len(found)
    seconds: list[float] = []
    with contextlib.ExitStack() as stack:
        stack.enter_context(single_thread())  # small solves: BLAS threads only add hand-offs
        writer = None
        if overlay_path is not None:
            tmp = stack.enter_context(atomic_path(overlay_path))
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), info.fps, (info.width, info.height))
            if not writer.isOpened():
                raise MissingDependencyError("OpenCV cannot write MP4 (mp4v) here: run with --no-overlay")
            stack.callback(writer.release)
        for i, (frame, rgb) in enumerate(iter_frames(info.path, first, last)):
            if not (inside[i] or found[i]):
                if writer is not None:
                    _write_blank(writer, rgb, frame)
                continue
            p = result["params"][i]
            v = np.asarray(model.vertices(ident, p[POSE_DIMS:].astype(np.float32)), np.float64)
            cam = v[a : b + 1] @ Rotation.from_rotvec(p[:3]).as_matrix().T + p[3:6]
            if light and found[i]:
                t0 = time.perf_counter()
                sh[i] = frame_light(cam, vertex_normals(cam, tri), rgb, camera, candidates)
                seconds.append(time.perf_counter() - t0)
            if writer is not None:
                writer.write(_draw(rgb, cam, tri, camera, sh[i], records[i], landmarks, frame))
    return (bridge_light(found, sh) if light else None), seconds


def _write_blank(writer, rgb, frame) -> None:
    """A frame before the first face or after the last: the held pose is not drawn."""
    import cv2

    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    cv2.putText(img, f"frame {frame}: no face", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 200, 255), 1)
    writer.write(img)


def _draw(rgb, cam, tri, camera, sh, rec, landmark_vertices, frame) -> np.ndarray:
    """(H, W, 3) BGR: the posed face (back faces culled, far to near) shaded by the frame's SH light (grey albedo;
    headlight Lambert without one) blended over the frame, detected landmarks green, fitted red."""
    import cv2

    px = project(cam, camera)
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    layer = img.copy()
    t = cam[tri]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    centre = t.mean(1)
    facing = (n * -centre).sum(1) > 0  # towards the camera at the origin
    n, centre, keep = n[facing], centre[facing], tri[facing]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if sh is not None:
        lum = shade(n, sh).clip(0, None)
        lum = lum / max(np.quantile(lum.mean(1), 0.98), 1e-6)
        colour = (np.clip(lum, 0, 1) ** (1 / 2.2) * 230)[:, ::-1]  # RGB -> BGR
    else:
        lam = np.clip((n * -centre).sum(1) / (np.linalg.norm(centre, axis=1) + 1e-12), 0, 1)
        colour = np.repeat((60 + 170 * lam)[:, None], 3, 1)
    order = np.argsort(centre[:, 2])  # farthest first
    pts = np.round(px[keep] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    for j in order:
        cv2.fillConvexPoly(layer, pts[j], tuple(int(c) for c in colour[j]), lineType=cv2.LINE_8, shift=2)
    img = cv2.addWeighted(img, 0.45, layer, 0.55, 0)
    if rec["found"]:
        for x, y in np.array(rec["landmarks_px"]):
            cv2.circle(img, (int(x), int(y)), 1, (0, 255, 0), -1)
        for x, y in px[np.asarray(landmark_vertices)]:
            cv2.circle(img, (int(x), int(y)), 1, (0, 0, 255), -1)
    else:
        cv2.putText(img, "no face: interpolated", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 200, 255), 1)
    cv2.putText(img, f"frame {frame}", (8, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return img
