"""Score scan denoisers on simulated scans none of them was trained on (the README's denoiser table).

    python scripts/denoiser_heldout.py sdvae_addon/checkpoints/scan_denoiser.safetensors [OTHER.safetensors ...] \
        [--seed 5] [--scans 16] [--cache runs/denoiser-val-cache]

The scans are `fit/denoise.py`'s `simulate_pairs` of another seed than the training scans' (1): persons, holes,
decimation and noise of their own, extracted on their true surface with fit-scan's 2 x 2 rays a texel (about 8 s a
scan the first time, then read from the cache). Prints JSON: per denoiser the mean RMSE (mm) over the measured face
of the raw extraction, of the zero map and of the denoised map, with and without mirror averaging.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdvae_addon.fit.denoise import ScanDenoiser, TrainConfig, rmse, simulate_pairs  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("denoisers", nargs="+", help="denoiser files (.safetensors)")
    ap.add_argument("--seed", type=int, default=5, help="the scans' seed (not the training scans' 1)")
    ap.add_argument("--scans", type=int, default=16)
    ap.add_argument("--cache", default="runs/denoiser-val-cache", help="keep the simulated scans here")
    args = ap.parse_args(argv)
    if args.seed == TrainConfig().seed:
        ap.error(f"seed {args.seed} is the training scans' seed: pick another")
    pairs = simulate_pairs(TrainConfig(scans=args.scans, seed=args.seed), cache=Path(args.cache))
    raw = [rmse(p["extracted"], p["truth"], p["weight"]) for p in pairs]
    out = {"scans": len(pairs), "seed": args.seed, "extracted_mm": float(np.mean(raw)),
           "zero_mm": float(np.mean([rmse(0 * p["truth"], p["truth"], p["weight"]) for p in pairs]))}  # fmt: skip
    for path in args.denoisers:
        den = ScanDenoiser.load(path)
        row = {"config": dataclasses.asdict(den.cfg)}
        for key, mirror in (("denoised", False), ("mirror_averaged", True)):
            den.cfg = dataclasses.replace(den.cfg, mirror=mirror)
            err = float(np.mean([rmse(den.apply(p["extracted"], p["mask"]), p["truth"], p["weight"]) for p in pairs]))
            row[f"{key}_mm"], row[f"{key}_over_extracted"] = err, err / out["extracted_mm"]
        out[path] = row
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
