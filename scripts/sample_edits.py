"""What a generated face's sliders do with a checkpoint: prior samples decoded at neutral, smile, brow raise, anger
and 65 years, directly (G(z, target)) and through the edit head applied to the sample's own neutral decode (the
residual edit from G(z, neutral, 30 years)). Prints the maps' RMS and their change from the neutral decode (mm,
JSON) and writes a picture.

    python scripts/sample_edits.py --checkpoint default [--head default] [--out /tmp/sample_edits.png]

`--head`: the checkpoint whose edit head to use (default: the one beside --checkpoint; a checkpoint without one
borrows the shipped head this way).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdvae_addon.api import DetailModel  # noqa: E402
from sdvae_addon.corpus.expressions import EXPRESSION_NAMES, expression_table  # noqa: E402
from sdvae_addon.facemodel.ict import load_ict  # noqa: E402

STATES = (("neutral", 30.0), ("smile", 30.0), ("brow_raiser", 30.0), ("anger", 30.0), ("neutral", 65.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="default")
    ap.add_argument("--head", help="checkpoint whose edit head to use (default: --checkpoint's)")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default="/tmp/sample_edits.png")
    args = ap.parse_args(argv)
    dm = DetailModel.load(args.checkpoint)
    if args.head:
        dm.edit_head = DetailModel.load(args.head).edit_head
    table = expression_table(load_ict().expression_names)
    names = list(EXPRESSION_NAMES)
    codes = {n: table[names.index(n)] for n, _ in STATES}
    z = dm.sample(args.samples, seed=args.seed)
    report, pictures = {"checkpoint": str(dm.source), "head": dm.edit_head is not None, "samples": []}, []
    for i in range(len(z)):
        neutral = dm.decode(z[i], codes["neutral"], 30.0)
        row = {}
        for name, age in STATES:
            key = f"{name}_{age:.0f}y"
            direct = dm.decode(z[i], codes[name], age)
            row[key] = {"direct_rms_mm": float(np.sqrt(np.mean(direct**2))),
                        "direct_change_mm": float(np.sqrt(np.mean((direct - neutral) ** 2)))}  # fmt: skip
            pics = [direct]
            if dm.edit_head is not None:
                head = dm.edit(neutral, z[i], codes["neutral"], 30.0, codes[name], age)
                row[key] |= {"head_rms_mm": float(np.sqrt(np.mean(head**2))),
                             "head_change_mm": float(np.sqrt(np.mean((head - neutral) ** 2)))}  # fmt: skip
                pics.append(head)
            pictures.append((i, key, pics))
        report["samples"].append(row)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 2 if dm.edit_head is not None else 1
    fig, axes = plt.subplots(
        rows * len(z), len(STATES), figsize=(2.2 * len(STATES), 2.3 * rows * len(z)), squeeze=False
    )
    for k, (i, key, pics) in enumerate(pictures):
        for r, (img, what) in enumerate(zip(pics, ("direct", "edit head"), strict=False)):
            ax = axes[i * rows + r, k % len(STATES)]
            ax.imshow(img, origin="lower", cmap="RdBu_r", vmin=-0.15, vmax=0.15)
            ax.set_title(f"sample {i} {key}: {what}", fontsize=7)
            ax.set_axis_off()
    fig.suptitle(f"{Path(str(dm.source)).name}: prior samples (mm, ±0.15, forehead up)", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=70)
    report["picture"] = args.out
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
