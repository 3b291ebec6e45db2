"""`bench fit-image`: fit-image end to end on a real photo (../shared/assets/photos, the Obama portrait), the time of
each stage (landmarks, shape, light, detail, write); target 20 s a photo on a 2-core CPU. The face model, the
detail model and torch are loaded outside the timed fit (the Blender add-on keeps them loaded)."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from ..errors import AssetError

TARGET_S = 20.0
PHOTO = Path(__file__).resolve().parents[3] / "shared" / "assets" / "photos" / "obama_official_portrait.jpg"


def run(repeat: int = 3) -> dict:
    import numpy as np
    import torch

    from ..api import DetailModel
    from ..facemodel.ict import load_ict
    from ..fit.photo import PhotoFitConfig, fit_photo, write_photo_fit

    if not PHOTO.is_file():
        raise AssetError(f"{PHOTO} not found: this benchmark runs from a checkout beside ../shared/assets")
    model, dm = load_ict(), DetailModel.load("default")
    runs = []
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        c = time.process_time()
        fit = fit_photo(PHOTO, PhotoFitConfig(), model=model, detail_model=dm)
        with tempfile.TemporaryDirectory() as tmp:
            tw = time.perf_counter()
            write_photo_fit(fit, tmp, model=model)
            write_s = time.perf_counter() - tw
        s = fit.report["time_s"]
        runs.append({"total_s": time.perf_counter() - t, "cpu_s": time.process_time() - c,
                     "landmarks_s": s["load"] + s["landmarks"], "shape_s": s["fit_pose"] + s["fit_shape"],
                     "light_s": s["lighting"], "detail_s": s["detail"], "write_s": write_s,
                     "detail_evaluations": fit.report["detail"]["evaluations"]})  # fmt: skip
    out = {"photo": PHOTO.name, "threads": torch.get_num_threads(), "runs": len(runs), "target_s": TARGET_S}
    out.update({k: round(float(np.median([r[k] for r in runs])), 2) for k in runs[0]})
    out["load_average_1min"] = round(os.getloadavg()[0], 2)  # the machine is shared: wall ≠ CPU
    out["within_target"] = out["total_s"] <= TARGET_S
    return out
