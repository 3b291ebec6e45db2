"""README picture of the scan denoiser: a crop of one synthetic scan's detail map (true, extracted, denoised) and the
two errors, with the RMSE over the whole measured face in the titles.

    python scripts/scan_denoise_picture.py --out docs/images/scan_denoise.png [--seed 4242] [--noise 0.035]

The scan is `fit/denoise.py`'s `simulate_pair` of a seed the shipped denoiser was not trained on (a person no
training scan had), extracted on its true surface with fit-scan's 2 x 2 rays a texel. About 15 s.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdvae_addon.corpus.generator import DetailGenerator  # noqa: E402
from sdvae_addon.facemodel.ict import load_ict  # noqa: E402
from sdvae_addon.fit.denoise import load_denoiser, rmse, simulate_pair  # noqa: E402
from sdvae_addon.paths import atomic_path  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="the PNG to write")
    ap.add_argument("--seed", type=int, default=4242, help="simulate_pair's seed (the training scans use 1)")
    ap.add_argument("--noise", type=float, default=0.035, help="the scan's vertex noise, mm (default 0.035)")
    ap.add_argument("--crop", type=int, nargs=4, default=(150, 214, 40, 104), metavar=("R0", "R1", "C0", "C1"),
                    help="rows and columns of the crop (row 0 = chin side; default: around an eye)")  # fmt: skip
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    model = load_ict()
    pair = simulate_pair(model, DetailGenerator(model), 0, args.seed, (args.noise, args.noise))
    den = load_denoiser()
    clean = den.apply(pair["extracted"], pair["mask"])
    truth, w = pair["truth"], pair["weight"]
    zero = rmse(0 * truth, truth, w)
    r0, r1, c0, c1 = args.crop
    panels = [
        (truth, f"truth (RMS {zero:.3f} mm)"),
        (pair["extracted"], f"extracted: error {rmse(pair['extracted'], truth, w):.4f} mm"),
        (clean, f"denoised: error {rmse(clean, truth, w):.4f} mm"),
        (pair["extracted"] - truth, "extracted - truth"),
        (clean - truth, "denoised - truth"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(12, 2.8))
    for ax, (img, title) in zip(axes, panels, strict=True):
        ax.imshow(np.where(w, img, 0)[r0:r1, c0:c1], origin="lower", cmap="RdBu_r", vmin=-0.12, vmax=0.12)
        ax.set_title(title, fontsize=8)
        ax.set_axis_off()
    title = (f"scan denoiser: a {r1 - r0} x {c1 - c0}-texel crop of a synthetic scan's map ({args.noise:g} mm noise "
             "a vertex, Subdivision 2), ±0.12 mm; errors over the whole measured face")  # fmt: skip
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=90)
    plt.close(fig)
    with atomic_path(args.out) as tmp:
        Image.open(buf).convert("RGB").quantize(colors=64).save(tmp, optimize=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
