"""What `fit-scan` writes: the detailed mesh (OBJ with UVs, in the scan's space and unit), the extracted, denoised,
fitted and completed maps (EXR, mm), the validity mask (PNG), parameters and report (JSON). Every file is written
atomically."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..detail import mapio
from ..paths import atomic_path, atomic_write_text

FILES = {
    "mesh": "detailed.obj",
    "extracted_map": "extracted_map.exr",
    "denoised_map": "denoised_map.exr",
    "fitted_map": "fitted_map.exr",
    "completed_map": "completed_map.exr",
    "mask": "mask.png",
    "params": "params.json",
    "report": "report.json",
}


def params_dict(fit) -> dict:
    from ..facemodel.ict import load_ict

    names = load_ict().expression_names
    return {
        "identity": [float(x) for x in fit.identity],
        "expression": {n: float(v) for n, v in zip(names, fit.expression, strict=True)},
        "detail_expression": {n: float(v) for n, v in zip(names, fit.detail_expression, strict=True)},
        "age_years": float(fit.age_years),
        "z_id": [float(x) for x in fit.z_id],
        "similarity": fit.similarity.to_dict(),
        "units": fit.units,
        "mm_per_unit": float(fit.mm_per_unit),
        "landmarks": [None if not np.isfinite(p).all() else [float(x) for x in p] for p in fit.landmarks],
        "convention": "x_scan = scale · rotation @ x_model_cm + translation; maps in mm, row 0 = v 0",
    }


def write_obj(path, vertices: np.ndarray, topology) -> Path:
    """An OBJ of polygons with per-corner UVs (v, vt, f v/vt), atomically."""
    buf = io.StringIO()
    buf.write("# SDVAE fit-scan: the fitted face with details, in the scan's space and unit\n")
    np.savetxt(buf, np.asarray(vertices, np.float64), fmt="v %.6f %.6f %.6f")
    np.savetxt(buf, np.asarray(topology.uvs, np.float64), fmt="vt %.6f %.6f")
    sizes = topology.polygon_sizes
    cv, cu = topology.corner_verts + 1, topology.corner_uvs + 1
    for n in np.unique(sizes):
        starts = topology.poly_offsets[:-1][sizes == n]
        cols = starts[:, None] + np.arange(n)
        pairs = np.stack([cv[cols], cu[cols]], axis=-1).reshape(len(starts), -1)
        np.savetxt(buf, pairs, fmt="f" + " %d/%d" * n)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(buf.getvalue(), encoding="utf-8")
    return Path(path)


def write_outputs(fit, out_dir) -> dict:
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / v for k, v in FILES.items()}
    write_obj(paths["mesh"], fit.mesh_vertices, fit.mesh_topology)
    mapio.write_exr(paths["extracted_map"], fit.extracted_map_mm)
    if fit.denoised_map_mm is None:
        paths.pop("denoised_map")
    else:
        mapio.write_exr(paths["denoised_map"], fit.denoised_map_mm)
    mapio.write_exr(paths["fitted_map"], fit.fitted_map_mm)
    mapio.write_exr(paths["completed_map"], fit.completed_map_mm)
    with atomic_path(paths["mask"]) as tmp:
        Image.fromarray((np.asarray(fit.mask)[::-1] * 255).astype(np.uint8)).save(tmp)  # top row first
    atomic_write_text(paths["params"], json.dumps(params_dict(fit), indent=1) + "\n")
    atomic_write_text(paths["report"], json.dumps(fit.report, indent=1) + "\n")
    return paths
