"""`bench facemodel`: face-model load times (first parse and cached), vertices() and detail composition."""

from __future__ import annotations

import os
import statistics
import tempfile
import time

import numpy as np


def _median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def run(path=None, repeat: int = 5) -> dict:
    from ..detail.compose import compose_detail
    from ..detail.patterns import uv_grid
    from ..facemodel import ict

    folder = ict._folder_of(ict.locate_ict(path).path)
    old = os.environ.get("SDVAE_CACHE_DIR")
    with tempfile.TemporaryDirectory() as cache:
        os.environ["SDVAE_CACHE_DIR"] = cache  # a cold cache: the first load parses every OBJ
        try:
            t = time.perf_counter()
            model = ict.load_ict(folder)
            first_s = time.perf_counter() - t
            cached_ms = _median_ms(lambda: ict.load_ict(folder), repeat)
        finally:
            if old is None:
                os.environ.pop("SDVAE_CACHE_DIR", None)
            else:
                os.environ["SDVAE_CACHE_DIR"] = old
    rng = np.random.default_rng(0)
    ids = rng.normal(size=100).astype(np.float32)
    exps = rng.uniform(0, 1, size=53).astype(np.float32)
    out = {
        "vertices": model.num_vertices,
        "first_load_s": round(first_s, 2),
        "cached_load_ms_median": round(cached_ms, 1),
        "vertices_numpy_ms_median": round(_median_ms(lambda: model.vertices(ids, exps), repeat), 2),
    }
    verts = model.vertices(ids, exps)
    m = uv_grid(256)
    out["compose_level0_numpy_ms_median"] = round(
        _median_ms(lambda: compose_detail(verts, model.topology, m, model.skin_mask()), repeat), 1
    )
    try:
        import torch

        ti, te = torch.from_numpy(ids), torch.from_numpy(exps)
        model.vertices(ti, te)
        out["vertices_torch_ms_median"] = round(_median_ms(lambda: model.vertices(ti, te), repeat), 2)
        tv, tm = torch.from_numpy(verts), torch.from_numpy(m)
        out["compose_level0_torch_ms_median"] = round(
            _median_ms(lambda: compose_detail(tv, model.topology, tm, model.skin_mask()), repeat), 1
        )
    except ImportError:
        pass
    return out
