"""README picture: one held-out identity edited by the model, against the generator's truth.

    python scripts/edit_strip.py --run default --data data/corpus --out docs/images/edit_strip.png [--identity N]

Columns: the neutral capture (the source a user has), then edits to expressions and ages. Rows: the truth (the
generator's expected map at that state), the direct decode G(z, target), what a sampled face with the source's code
shows (generated: `DetailModel.generate`, decoded neutral at the reference age and moved by the edit head), the
residual edit x + G(z, t) − G(z, s)
(without the edit head), with the checkpoint's edit head if it has one (and the same denoised),
and leaving the map unchanged. Maps in grey, ±0.15 mm, forehead up, cropped to the face.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

EDITS = (("smile", 0), ("brow_raiser", 0), ("anger", 0), ("jaw_left", 0), ("neutral", -20), ("neutral", 20))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="default", help="checkpoint name, file or run folder")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "corpus", help="the corpus (its test identities)")
    ap.add_argument("--identity", type=int, help="a test identity (default: the first)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "edit_strip.png")
    ap.add_argument("--px", type=int, default=150)
    args = ap.parse_args(argv)

    from corpus_pictures import GAP, to_image

    from sdvae_addon.api import DetailModel
    from sdvae_addon.corpus.expressions import EXPRESSION_NAMES
    from sdvae_addon.corpus.generator import DetailGenerator
    from sdvae_addon.corpus.store import Corpus
    from sdvae_addon.facemodel.ict import load_ict

    corpus = Corpus(args.data)
    ident = args.identity if args.identity is not None else int(np.unique(corpus.identity[corpus.indices("test")])[0])
    rows = corpus.indices(identity=ident)
    rows = rows[np.argsort(corpus.expression[rows])]
    codes = corpus.code[rows].astype(np.float32)
    age = float(corpus.age[rows[0]])
    source = corpus.map(int(rows[0]))  # the neutral capture
    gen = DetailGenerator(load_ict(), corpus.size)
    person = gen.identity(int(corpus.meta["seed"]), ident)
    model = DetailModel.load(args.run)
    z = model.encode(source[None])
    states = [(codes[EXPRESSION_NAMES.index(n)], float(np.clip(age + d, 16, 80)), n, d) for n, d in EDITS]
    truth = [gen.render(person, c, a) for c, a, _, _ in states]
    t_codes = np.stack([c for c, _, _, _ in states])
    t_ages = np.array([a for _, a, _, _ in states], np.float32)
    zz = np.repeat(z, len(states), 0)
    direct = model.decode(zz, t_codes, t_ages)
    n = len(states)
    sources, s_codes, s_ages = np.repeat(source[None], n, 0), codes[[0] * n], np.full(n, age, np.float32)
    grid = [("truth", truth), ("direct", list(direct)), ("generated", list(model.generate(zz, t_codes, t_ages)))]
    grid.append(("residual", list(model.edit(sources, zz, s_codes, s_ages, t_codes, t_ages, "residual", local=False))))
    if model.edit_head is not None:  # the checkpoint's edit head: the person's own detail moved, and denoised
        for label, denoise in (("+ head", False), ("denoised", True)):
            maps = model.edit(sources, zz, s_codes, s_ages, t_codes, t_ages, "residual", denoise=denoise)
            grid.append((label, list(maps)))
    grid.append(("unchanged", [source] * n))
    px, gap = args.px, GAP
    th = to_image(source, px).height
    left, top = 76, 34
    img = Image.new("L", (left + (px + gap) * (len(states) + 1), top + (th + gap) * len(grid)), 255)
    draw = ImageDraw.Draw(img)
    draw.text((left + 2, 3), f"source: neutral\ncapture, {age:.0f} y", fill=0)
    for c, (_, a, n, d) in enumerate(states, start=1):
        label = n.replace("_", " ") if d == 0 else f"{a:.0f} y ({d:+d})"
        draw.text((left + c * (px + gap) + 2, 3), label, fill=0)
    for r, (label, maps) in enumerate(grid):
        y = top + r * (th + gap)
        draw.text((4, y + th // 2 - 6), label, fill=0)
        img.paste(to_image(source, px), (left, y))
        for c, m in enumerate(maps, start=1):
            img.paste(to_image(np.asarray(m), px), (left + c * (px + gap), y))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    img.save(args.out, optimize=True)
    mask = gen.anatomy.core_mask > 0.5
    for label, maps in grid[1:]:
        err = [float(np.sqrt(((np.asarray(m) - t)[mask] ** 2).mean())) for m, t in zip(maps, truth, strict=True)]
        print(f"{label:10s} RMSE per edit (mm): " + " ".join(f"{e:.4f}" for e in err))
    print(f"identity {ident}, age {age:.0f}: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
