"""`bench fit`: the scan fit end to end on a synthetic 50k-vertex scan (target: 60 s on a 2-core CPU), with each
stage's time. Face model and checkpoint loading are outside the timed fit (the Blender add-on keeps them loaded)."""

from __future__ import annotations

import time

TARGET_S = 60.0


def run(repeat: int = 1) -> dict:
    import torch

    from ..api import DetailModel
    from ..corpus.generator import DetailGenerator
    from ..facemodel.ict import load_ict
    from ..fit.scan import fit_scan
    from ..fit.synthetic import make_synthetic_scan

    model = load_ict()
    gen = DetailGenerator(model)
    dm = DetailModel.load("default")
    syn = make_synthetic_scan(model, gen, seed=11, levels=2, hole="cheek", decimate_mm=1.75, units="mm")
    out = {"scan_vertices": int(len(syn.scan.vertices)), "scan_faces": int(len(syn.scan.faces)),
           "threads": torch.get_num_threads(), "target_s": TARGET_S}  # fmt: skip
    runs = []
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        fit = fit_scan(syn.scan, landmarks=syn.landmarks, face_model=model, detail_model=dm)
        runs.append((time.perf_counter() - t, fit.report["time_s"]))
    total, stages = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
    out["total_s"] = round(total, 2)
    out.update({f"{k}_s": v for k, v in stages.items() if k != "total"})
    out["within_target"] = total <= TARGET_S
    return out
