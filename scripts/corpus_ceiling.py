"""How much of a corpus' held-out detail any model could explain from expression alone, or with the identity known:
RMSE (mm, inside the face mask) of simple predictors on the test identities, as JSON.

    python scripts/corpus_ceiling.py --data data/corpus

- zero: predict 0; global_mean: the mean training map;
- expression_mean: the mean training map of the map's expression;
- expression_mean_plus_identity_mean (an oracle): that, plus the identity's own mean residual over its expressions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sdvae_addon.corpus.store import Corpus  # noqa: E402
from sdvae_addon.model.train import face_mask  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="corpus folder")
    args = ap.parse_args(argv)
    c = Corpus(args.data)
    mask = face_mask(c, c.indices("train"))
    n_expr = len(c.expression_names)
    sums = np.zeros((n_expr, int(mask.sum())))
    counts = np.zeros(n_expr)
    for e in range(n_expr):
        idx = c.indices("train", expression=e)
        for k in range(0, len(idx), 500):
            m = c.maps(idx[k : k + 500]).astype(np.float32)[:, mask]
            sums[e] += m.sum(0)
            counts[e] += len(m)
    mean_e = sums / counts[:, None]
    mean_all = sums.sum(0) / counts.sum()
    err = dict.fromkeys(("zero", "global_mean", "expression_mean", "expression_mean_plus_identity_mean"), 0.0)
    n = 0
    for ident in c.test_identities:
        for_id = [(e, c.indices("test", identity=ident, expression=e)) for e in range(n_expr)]
        rows = np.concatenate([i for _, i in for_id])
        expr = np.concatenate([np.full(len(i), e) for e, i in for_id])
        m = c.maps(rows).astype(np.float32)[:, mask]
        resid = m - mean_e[expr]
        err["zero"] += float((m**2).sum())
        err["global_mean"] += float(((m - mean_all) ** 2).sum())
        err["expression_mean"] += float((resid**2).sum())
        err["expression_mean_plus_identity_mean"] += float(((resid - resid.mean(0)) ** 2).sum())
        n += m.size
    print(
        json.dumps({k: float(np.sqrt(v / n)) for k, v in err.items()} | {"test_maps": n // int(mask.sum())}, indent=2)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
