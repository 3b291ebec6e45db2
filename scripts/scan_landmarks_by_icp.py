"""Landmarks for an upright, +Z-facing scan without a landmark detector: place the face model's nose tip on the
scan's most forward point at a given scale, fit pose, scale and shape by ICP alone (no landmark term), and write
the fitted model's 68 landmark vertices in the scan's space. Used once to make the LeePerrySmith test fixture:

    .venv/bin/python scripts/scan_landmarks_by_icp.py ../shared/assets/scans/LeePerrySmith/LeePerrySmith.glb \
        --cm-per-unit 4.7 --out tests/data/LeePerrySmith.landmarks.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sdvae_addon.facemodel.ict import load_ict  # noqa: E402
from sdvae_addon.fit import scan as fs  # noqa: E402
from sdvae_addon.fit.align import Similarity  # noqa: E402
from sdvae_addon.fit.landmark_io import write_landmarks  # noqa: E402
from sdvae_addon.fit.shape import FitRegion, ShapeConfig, fit_shape, limit_vertices  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scan")
    ap.add_argument("--cm-per-unit", type=float, required=True, help="rough scale of the scan")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    model = load_ict()
    scan = fs.load_scan(args.scan)
    s = 1.0 / args.cm_per_unit
    nose_model = model.neutral_cm[model.landmark_vertices[30]].astype(np.float64)
    nose_scan = scan.vertices[np.argmax(scan.vertices[:, 2])]
    init = Similarity(s, np.eye(3), nose_scan - s * nose_model)
    cfg = fs.FitConfig()
    target, _ = fs._target(scan, init, model, FitRegion.of(model), cfg)
    no_lm = np.zeros(68, bool)
    sc = dataclasses.replace(ShapeConfig(), free_scale=True, outer_iterations=20, landmark_weight=0.0,
                             landmark_weight_late=0.0, max_distance_cm=3.0)  # fmt: skip
    fit = fit_shape(model, target, np.zeros((68, 3)), no_lm, init, sc)
    lm = fit.similarity.apply(limit_vertices(model, fit.identity, fit.expression)[FitRegion.of(model).landmarks])
    print(f"ICP median {fit.stats['icp_median_mm'][-1]:.2f} model-mm, scale {fit.similarity.scale:.4f} units/cm")
    write_landmarks(args.out, lm)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
