"""Where the scan fit's extraction error comes from, on `eval-fit scan`'s own synthetic scans (README, "Where the
extraction error came from").

For each case: the extracted map's RMSE against the true map over the measured, visible texels, with
  - the true large-scale surface and pose, without the scan's noise and with it, at 1, 2 and 3 rays a texel side;
  - the fitted surface of the ICP fit alone (`FitConfig.refine.iterations = 0`, one ray a texel), and
  - the fitted surface with the dense refinement on the rays (the default, one ray a texel and the default 2 × 2);
and the seconds one extraction takes at each ray count.

    python scripts/scan_extraction_budget.py [--cases 0 1 2 3] [--json]

About 2 minutes a case on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdvae_addon.api import DetailModel  # noqa: E402
from sdvae_addon.corpus.generator import DetailGenerator  # noqa: E402
from sdvae_addon.facemodel.ict import load_ict  # noqa: E402
from sdvae_addon.fit.evaluate import HOLES  # noqa: E402
from sdvae_addon.fit.extract import ScanGeometry, extract_detail, texel_sampler  # noqa: E402
from sdvae_addon.fit.scan import FitConfig, fit_scan  # noqa: E402
from sdvae_addon.fit.synthetic import UNITS_PER_CM, make_synthetic_scan  # noqa: E402


def _rmse(ex, truth, visible) -> float:
    m = ex.mask & visible
    return float(np.sqrt(np.mean((ex.map_mm - truth)[m] ** 2)))


def budget(case: int, model, gen, dm) -> dict:
    """The figures of one `eval-fit scan` case (its default seed 0)."""
    rng = np.random.default_rng([0, case])
    hole = HOLES[case % len(HOLES)]
    decimate = float(rng.uniform(0.5, 0.9)) if case % 2 else None
    face = gen.anatomy.face_mask
    out = {"case": case, "hole": hole}
    for noise_key, noise in (("true_surface_no_noise", 0.0), ("true_surface", None)):
        syn = make_synthetic_scan(model, gen, seed=case, levels=2, hole=hole, decimate_mm=decimate, noise_mm=noise)
        visible = (face > 0.5) & ~syn.missing
        geom = ScanGeometry.build(syn.scan.vertices, syn.scan.faces)
        mpu = 10.0 / UNITS_PER_CM[syn.units]
        for ss in (1, 2, 3):
            sampler = texel_sampler(model, 256 * ss, 1)
            start = time.perf_counter()
            ex = extract_detail(sampler, syn.base_cm, syn.similarity, mpu, geom, face)
            out[f"{noise_key}_{ss}x{ss}_mm"] = _rmse(ex, syn.map_mm, visible)
            out[f"{noise_key}_{ss}x{ss}_s"] = time.perf_counter() - start  # one extraction (sampler built before)
    out["zero_mm"] = float(np.sqrt(np.mean(syn.map_mm[visible & ex.mask] ** 2)))
    for key, cfg in (("icp_fit_1x1", FitConfig(refine=dataclasses.replace(FitConfig().refine, iterations=0))),
                     ("refined_fit_2x2", FitConfig())):  # fmt: skip
        if key == "icp_fit_1x1":
            cfg = dataclasses.replace(cfg, extract=dataclasses.replace(cfg.extract, supersample=1))
        fit = fit_scan(syn.scan, landmarks=syn.landmarks, face_model=model, detail_model=dm, config=cfg)
        m = fit.mask & visible
        out[f"{key}_mm"] = float(np.sqrt(np.mean((fit.extracted_map_mm - syn.map_mm)[m] ** 2)))
        if key == "refined_fit_2x2":  # the same refined surface, one ray a texel
            verts = np.asarray(model.vertices(fit.identity.astype(np.float32), fit.expression.astype(np.float32)))
            ex = extract_detail(texel_sampler(model, 256, 1), verts, fit.similarity, fit.mm_per_unit, geom, face)
            out["refined_fit_1x1_mm"] = _rmse(ex, syn.map_mm, visible)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, nargs="+", default=[0, 1, 2, 3], help="eval-fit scan case numbers")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    model = load_ict()
    gen = DetailGenerator(model)
    dm = DetailModel.load("default")
    rows = []
    for k in args.cases:
        rows.append(budget(k, model, gen, dm))
        if not args.json:
            print(" ".join(f"{key}={v:.4f}" if isinstance(v, float) else f"{key}={v}" for key, v in rows[-1].items()),
                  flush=True)  # fmt: skip
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
