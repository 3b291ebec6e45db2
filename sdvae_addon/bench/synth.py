"""`bench synth`: corpus generation speed (maps/s, the whole pipeline with alignment) and its parts."""

from __future__ import annotations

import os
import statistics
import tempfile
import time


def run(repeat: int = 5, identities: int = 60, workers: int = 2) -> dict:
    from ..corpus import synth
    from ..corpus.preprocess import align_to_reference
    from ..model.precision import cpu_info

    rates = []  # the whole pipeline `repeat` times: this machine's timings vary run to run, the median less
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            report = synth.synthesize(tmp, synth.SynthConfig(identities=identities, workers=workers))
        rates.append(report.maps_per_s)
    synth._init_worker(None, 256)
    gen, table = synth._WORKER["gen"], synth._WORKER["table"]
    t_ident, t_render, t_align = [], [], []
    for i in range(repeat):
        t = time.perf_counter()
        ident = gen.identity(99, i)
        t_ident.append(time.perf_counter() - t)
        t = time.perf_counter()
        maps = [gen.render(ident, c) for c in table]
        t_render.append((time.perf_counter() - t) / len(table))
        warped = [gen.misalign(ident, e, 1.5, maps[e], ident.guide)[0] for e in range(1, 4)]
        t = time.perf_counter()
        align_to_reference([w[0] for w in warped], [w[1] for w in warped], ident.guide, gen.anatomy.face_mask)
        t_align.append((time.perf_counter() - t) / len(warped))
    return {
        "maps_per_s": round(statistics.median(rates), 1),
        "maps_per_s_runs": [round(r, 1) for r in rates],
        "workers": workers,
        "identities": identities,
        "seconds_last_run": round(report.seconds, 2),
        "identity_ms_median": round(1000 * statistics.median(t_ident), 1),
        "render_ms_per_map_median": round(1000 * statistics.median(t_render), 2),
        "align_ms_per_map_median": round(1000 * statistics.median(t_align), 2),
        "misalignment_px": round(report.epe_before_px, 3),
        "after_alignment_px": round(report.epe_after_px, 3),
        "alignment_error_reduction": round(report.epe_before_px / report.epe_after_px, 1),
        "cores": os.cpu_count(),
        "cpu": cpu_info().to_dict(),
    }
