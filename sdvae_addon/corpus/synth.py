"""`synth`: generate a corpus of N identities × the 20 FaceScape expressions, preprocessed and sharded.

Per identity: draw it (its age in [16, 68]), render the 20 expressions, misregister the 19 non-neutral ones by a
small smooth UV warp (as real captures are), align them back onto the neutral map with DIS optical flow on the
identity's texture-like guide (the paper's preprocessing), and store. Identities run in worker processes; finished
shards survive a kill and a rerun with the same arguments resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import version
from ..errors import ShapeError
from .expressions import EXPRESSION_NAMES, expression_table

_WORKER: dict = {}
EPE_EVERY = 6  # measure the alignment's flow error on every 6th expression


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    identities: int
    seed: int = 0
    size: int = 256
    misalign_px: float = 2.2  # mean magnitude of each expression's UV misregistration; 0 = none
    align: bool = True  # run the DIS alignment (the paper's preprocessing) on the misregistered maps
    maps_per_shard: int = 500
    workers: int = 2
    face_model: str | None = None  # ICT-FaceKit path (None: the default search order)

    def meta(self) -> dict:
        return {
            "generator": "sdvae synthetic v3",
            "sdvae": version(),
            "seed": self.seed,
            "misalign_px": self.misalign_px,
            "align": self.align,
            "identities": self.identities,
        }


@dataclasses.dataclass(frozen=True)
class SynthReport:
    path: Path
    identities: int
    generated: int  # identities generated in this run (the rest were resumed)
    maps: int
    seconds: float
    maps_per_s: float
    epe_before_px: float | None  # mean misregistration (texels) of the generated maps, before alignment
    epe_after_px: float | None  # mean flow error after alignment


def _build(face_model: str | None, size: int) -> None:
    """The generator of this process (`_WORKER`), unless it is already there (as in a forked worker)."""
    from ..facemodel.ict import load_ict
    from .generator import DetailGenerator

    if _WORKER.get("key") == (face_model, size):
        return
    model = load_ict(face_model)
    _WORKER["gen"] = DetailGenerator(model, size)
    _WORKER["table"] = expression_table(model.expression_names)
    _WORKER["key"] = (face_model, size)


def _init_worker(face_model: str | None, size: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    _build(face_model, size)


def warm(face_model: str | None, size: int) -> None:
    """Compute what every worker would otherwise compute at start (the generator's expression flow fields, kept
    in the user cache: `strain.cached_expression_flow`) here, once, before workers start."""
    from ..facemodel.ict import load_ict
    from .anatomy import uv_anatomy
    from .strain import cached_expression_flow

    model = load_ict(face_model)
    cached_expression_flow(model, size, uv_anatomy(model, size).face_mask)


def generator_pool(workers: int, face_model: str | None, size: int, method: str = "spawn"):
    """A multiprocessing pool of `workers` generator processes (`_init_worker`). What each would compute at start
    is computed here once first: forked workers inherit the generator (`_build`), spawned ones read the flow fields
    `warm` left in the user cache (computing them in several processes at once stalled for minutes)."""
    if method == "fork":
        _build(face_model, size)
    else:
        warm(face_model, size)
    return mp.get_context(method).Pool(workers, _init_worker, (face_model, size))


def inverse_flow(flow: np.ndarray, iterations: int = 10) -> np.ndarray:
    """g with g(x) + flow(x + g(x)) = 0: undoes the warp x -> x + flow(x) (fixed-point iteration)."""
    from .preprocess import warp_flow

    g = -flow.copy()
    for _ in range(iterations):
        g = -warp_flow(flow, g)
    return g


def make_identity(index: int, seed: int, misalign_px: float, align: bool, keep_captured: bool = False) -> dict:
    """One identity's 20 maps and metadata (runs in a worker; also usable directly after `_init_worker`)."""
    from .preprocess import alignment_flows, flow_magnitude, warp, warp_flow

    gen, table = _WORKER["gen"], _WORKER["table"]
    ident = gen.identity(seed, index)
    # Each expression is its own capture (capture = expression index): re-recorded fine texture, scanner noise.
    maps = np.stack([gen.render(ident, code, capture=e) for e, code in enumerate(table)])
    captured = maps.copy() if keep_captured else None
    epe_before = epe_after = None
    if misalign_px > 0:
        # The misregistered maps themselves are needed only as captured or when they stay unaligned: the aligned
        # map is taken from the clean one (below), so otherwise only the guides are warped.
        keep = captured is not None or not align
        warped, guides, flows = [], [], []
        for e in range(1, len(table)):
            images, flow = gen.misalign(ident, e, misalign_px, *((maps[e], ident.guide) if keep else (ident.guide,)))
            if keep:
                warped.append(images[0])
            guides.append(gen.capture_guide(ident, e, images[-1]))
            flows.append(flow)
        if captured is not None:  # as captured: misregistered, before alignment
            captured[1:] = np.stack(warped) * gen.anatomy.face_mask
        if align:
            found = alignment_flows(guides, ident.guide, gen.anatomy.face_mask)
            # The remaining misregistration, measured on a few expressions (inverting a flow costs ~10 remaps).
            mask = gen.anatomy.core_mask > 0.5
            sample = range(0, len(flows), EPE_EVERY)
            truth = {k: inverse_flow(flows[k]) for k in sample}
            epe_before = float(np.mean([flow_magnitude(truth[k])[mask].mean() for k in sample]))
            epe_after = float(np.mean([flow_magnitude(found[k] - truth[k])[mask].mean() for k in sample]))
            # A real capture is sharp where it is misregistered, and alignment resamples it once. Our misregistered
            # map is itself a resampling, so take the aligned map from the clean one through the composite warp
            # (misregistration then alignment): one resampling, as in the real pipeline, with its residual error.
            warped = [warp(maps[k + 1], a + warp_flow(f, a)) for k, (f, a) in enumerate(zip(flows, found, strict=True))]
        maps[1:] = np.stack(warped) * gen.anatomy.face_mask
    n = len(table)
    return {
        "identity": index,
        "maps": maps.astype(np.float32),
        "ages": np.full(n, ident.age, np.float32),
        "expressions": np.arange(n),
        "codes": table,
        "seeds": np.full(n, seed),
        "epe": (epe_before, epe_after),
        **({"captured": captured.astype(np.float32)} if captured is not None else {}),
    }


def synthesize(
    out: str | os.PathLike, config: SynthConfig, progress: Callable[[int, int], None] | None = None
) -> SynthReport:
    """Generate (or resume) the corpus in `out`."""
    from ..facemodel.ict import load_ict
    from .store import CorpusWriter

    if config.identities < 1:
        raise ShapeError(f"--identities must be at least 1, got {config.identities}")
    if config.size < 32:
        raise ShapeError(f"--size must be at least 32, got {config.size}")
    model = load_ict(config.face_model)  # fails early, with the message that says how to get it
    writer, stored = CorpusWriter.open(
        out,
        config.size,
        EXPRESSION_NAMES,
        model.expression_names,
        config.meta(),
        maps_per_shard=config.maps_per_shard,
        split_seed=config.seed,
    )
    todo = [i for i in range(config.identities) if i not in stored]
    t0 = time.perf_counter()
    epes = []
    done = config.identities - len(todo)
    if progress:
        progress(done, config.identities)
    args = [(i, config.seed, config.misalign_px, config.align) for i in todo]
    if config.workers > 1 and len(todo) > 1:
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with generator_pool(config.workers, config.face_model, config.size, method) as pool:
            for item in pool.imap(_star_make_identity, args, chunksize=1):
                _store(writer, item, epes)
                done += 1
                if progress:
                    progress(done, config.identities)
    else:
        _init_worker(config.face_model, config.size)
        for a in args:
            _store(writer, make_identity(*a), epes)
            done += 1
            if progress:
                progress(done, config.identities)
    path = writer.close()
    dt = time.perf_counter() - t0
    n_maps = len(todo) * len(EXPRESSION_NAMES)
    before = [e[0] for e in epes if e[0] is not None]
    after = [e[1] for e in epes if e[1] is not None]
    return SynthReport(
        Path(path),
        config.identities,
        len(todo),
        n_maps,
        dt,
        n_maps / dt if dt > 0 else 0.0,
        float(np.mean(before)) if before else None,
        float(np.mean(after)) if after else None,
    )


def _star_make_identity(a):
    item = make_identity(*a)
    # The corpus stores float16: cast in the worker, so half the bytes travel back (the same values as the
    # writer's own cast)
    item["maps"] = item["maps"].astype(np.float16)
    return item


def _store(writer, item: dict, epes: list) -> None:
    writer.write_identity(
        item["identity"], item["maps"], item["ages"], item["expressions"], item["codes"], item["seeds"]
    )
    epes.append(item["epe"])
