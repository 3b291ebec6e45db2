"""What the decoder's local output stage (`model/refine.py`) does to a reconstruction, on corpus test maps: the map,
PCA-128's reconstruction, the checkpoint's decoding before the stage and after it, and the stage's change (mm), with
each reconstruction's RMSE and RMS. Prints JSON; writes a picture.

    python scripts/output_stage_picture.py --checkpoint default --data data/corpus [--out docs/images/output_stage.png]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdvae_addon.corpus.store import Corpus  # noqa: E402
from sdvae_addon.model import checkpoint  # noqa: E402
from sdvae_addon.model.baselines import corpus_pca  # noqa: E402
from sdvae_addon.model.refine import decode_unstaged  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="default")
    ap.add_argument("--data", default="data/corpus")
    ap.add_argument("--maps", type=int, nargs="*", default=[0, 205], help="rows of the test split to show")
    ap.add_argument("--crop", type=int, nargs=4, default=[40, 168, 64, 192], help="rows and columns shown")
    ap.add_argument("--out", default="/tmp/output_stage.png")
    args = ap.parse_args(argv)
    import matplotlib
    import torch

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    corpus = Corpus(args.data)
    net = checkpoint.load(args.checkpoint).model
    if not net.config.refine_radius:
        raise SystemExit(f"{args.checkpoint} has no output stage (refine_radius 0)")
    mask = np.abs(corpus.maps(corpus.indices("train")[:64])).sum(0) > 0
    pca, _ = corpus_pca(corpus, corpus.indices("train"), 128, mask)
    rows = corpus.indices("test")[np.asarray(args.maps)]
    x = corpus.maps(rows).astype(np.float32)
    raw = decode_unstaged(net, x, corpus.code[rows], corpus.age[rows])
    with torch.no_grad():
        from sdvae_addon.model.net import refine_apply

        staged = refine_apply(raw, net.decoder.refine_weights, net.config.refine_radius)[:, 0].numpy()
    raw = raw[:, 0].numpy()
    rec = pca.reconstruct(x)
    r0, r1, c0, c1 = args.crop
    cols = [("map", x), ("PCA-128", rec), ("decoded, before the stage", raw), ("after the stage", staged)]
    fig, axes = plt.subplots(len(rows), 5, figsize=(15, 3.2 * len(rows)), squeeze=False)
    out = []
    for i in range(len(rows)):
        stats = {"test_row": int(rows[i]), "age": float(corpus.age[rows[i]])}
        for j, (name, m) in enumerate(cols):
            ax = axes[i, j]
            ax.imshow((m[i] * mask)[r0:r1, c0:c1], origin="lower", cmap="gray", vmin=-0.15, vmax=0.15)
            rms = float(np.sqrt(np.mean(m[i][mask] ** 2)))
            label = f"{name}\nRMS {rms:.4f} mm"
            if j:
                err = float(np.sqrt(np.mean((m[i] - x[i])[mask] ** 2)))
                label += f", RMSE {err:.4f}"
                stats[name] = {"rmse_mm": err, "rms_mm": rms}
            else:
                stats["rms_mm"] = rms
            ax.set_title(label, fontsize=9)
            ax.axis("off")
        ax = axes[i, 4]
        ax.imshow(((staged[i] - raw[i]) * mask)[r0:r1, c0:c1], origin="lower", cmap="RdBu_r", vmin=-0.05, vmax=0.05)
        ax.set_title("the stage's change (±0.05 mm)", fontsize=9)
        ax.axis("off")
        out.append(stats)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=72)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
