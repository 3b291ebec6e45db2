"""The edit head from sources and to targets beyond the corpus' neutral → preset edits (README, "The edit head").

    python scripts/edit_head_sources.py sources [--checkpoint default]   # neutral, preset, random-mixture sources
    python scripts/edit_head_sources.py between [--checkpoint default]   # sources between the presets
    python scripts/edit_head_sources.py targets [--checkpoint default]   # from neutral to codes between presets
    python scripts/edit_head_sources.py timing                            # ms per 256² map, neutral / preset source

Identities of seed 9001 (no corpus uses it), each person at its own age; the truth is the generator's expected map
at the target. Per kind of source (or target): RMSE in mm inside the face for leaving the map unchanged, the
residual edit with G only (`local=False`) and with the head (the default). `--checkpoint` a checkpoint whose
`NAME.edit.safetensors` lies beside it (e.g. a folder with the first head, to compare). Prints JSON; ~1-2 min each.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SEED = 9001


def _setup(checkpoint: str):
    from sdvae_addon.api import DetailModel
    from sdvae_addon.corpus.expressions import expression_table
    from sdvae_addon.corpus.generator import DetailGenerator
    from sdvae_addon.facemodel.ict import load_ict

    model = load_ict()
    gen = DetailGenerator(model)
    return gen, DetailModel.load(checkpoint), expression_table(model.expression_names)


def _score(gen, dm, cases) -> dict:
    """cases: (person, z, source code, source map, target code) → mean RMSE per (kind, method)."""
    face, fm = gen.anatomy.face_mask > 0.5, gen.anatomy.face_mask
    res: dict = {}
    for kind, person, z, code, x, target in cases:
        want = gen.render(person, target, age=person.age)
        rows = {
            "unchanged": x * fm,
            "residual (G only)": dm.edit(x, z, code, person.age, target, person.age, local=False) * fm,
            "residual + head": dm.edit(x, z, code, person.age, target, person.age) * fm,
        }
        for method, got in rows.items():
            res.setdefault(kind, {}).setdefault(method, []).append(float(np.sqrt(np.mean((got - want)[face] ** 2))))
    return {k: {m: round(float(np.mean(v)), 4) for m, v in d.items()} | {"edits": len(d["unchanged"])}
            for k, d in res.items()}  # fmt: skip


def sources(gen, dm, table) -> dict:
    """8 identities; a neutral, a preset and a random 53-blendshape source each, to 3 random presets."""
    rng = np.random.default_rng(5)
    cases = []
    for i in range(8):
        p = gen.identity(SEED, i)
        z = dm.encode(gen.render(p, table[0], capture=0))
        srcs = {"neutral": table[0], "preset": table[int(rng.integers(1, 20))],
                "random mixture": np.clip(rng.uniform(-0.3, 0.6, 53), 0, 1).astype(np.float32)}  # fmt: skip
        for kind, code in srcs.items():
            x = gen.render(p, code, age=p.age)
            cases += [(kind, p, z, code, x, table[q]) for q in rng.choice(np.arange(1, 20), 3, replace=False)]
    return _score(gen, dm, cases)


def _between_codes(rng, table):
    yield "sparse 3-blendshape", np.where(rng.random(53) < 3 / 53, rng.uniform(0.3, 1, 53), 0).astype(np.float32)
    a, b = rng.choice(np.arange(1, 20), 2, replace=False)
    yield "two presets at 0.6", np.clip(0.6 * table[a] + 0.6 * table[b], 0, 1).astype(np.float32)
    yield "half a preset", (0.5 * table[int(rng.integers(1, 20))]).astype(np.float32)


def between(gen, dm, table) -> dict:
    """6 identities; sources between the presets, each to 2 random presets and to neutral."""
    rng = np.random.default_rng(11)
    cases = []
    for i in range(6):
        p = gen.identity(SEED, i)
        z = dm.encode(gen.render(p, table[0], capture=0))
        for kind, code in _between_codes(rng, table):  # drawn one after another, each source's targets between
            x = gen.render(p, code, age=p.age)
            targets = [*rng.choice(np.arange(1, 20), 2, replace=False), 0]
            cases += [(kind, p, z, code, x, table[q]) for q in targets]
    return _score(gen, dm, cases)


def targets(gen, dm, table) -> dict:
    """6 identities × 2 draws; from the neutral map to codes between (and far from) the presets."""
    rng = np.random.default_rng(7)
    cases = []
    for i in range(6):
        p = gen.identity(SEED, i)
        x = gen.render(p, table[0], age=p.age)
        z = dm.encode(x)
        for _ in range(2):
            random = np.clip(rng.uniform(-0.3, 0.6, 53), 0, 1).astype(np.float32)
            draws = [("random mixture", random), *_between_codes(rng, table)]
            cases += [(kind, p, z, table[0], x, code) for kind, code in draws]
    return _score(gen, dm, cases)


def timing(gen, dm, table) -> dict:
    head = dm.edit_head
    x = np.random.default_rng(0).normal(0, 0.05, (gen.size, gen.size)).astype(np.float32)
    out = {}
    for kind, code in (("from neutral", table[0]), ("from a preset", table[3])):
        ts = []
        for _ in range(7):
            t = time.perf_counter()
            head.change(x, code, table[1], 40.0)
            ts.append(time.perf_counter() - t)
        out[kind] = {"median_ms": round(1000 * float(np.median(ts)), 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("sources", "between", "targets", "timing"))
    ap.add_argument("--checkpoint", default="default", help="a checkpoint with its edit head beside it")
    args = ap.parse_args(argv)
    gen, dm, table = _setup(args.checkpoint)
    if dm.edit_head is None:
        print(f"error: {args.checkpoint} has no edit head beside it", file=sys.stderr)
        return 2
    fn = {"sources": sources, "between": between, "targets": targets, "timing": timing}[args.what]
    print(json.dumps(fn(gen, dm, table), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
