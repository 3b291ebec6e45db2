"""Training data drawn from the generator without end: a CPU run never repeats a person (`train --stream`).

The stream's identity i is `synth.make_identity(i, stream_seed, misalign_px, align)`: a pure function of
(stream seed, i), with the stored corpus' generator settings. The generator seeds identity i of seed s with
SeedSequence([s, i]), so a stream seed that differs from every seed in the corpus never yields one of its
identities (the validation and test identities included); `stream_seed` refuses one that does not.

Which map trains at which step is a pure function of (seed, step) too. The stream is cut into windows of W
identities; a window's W × M maps are used `reuse` times each, in `reuse` passes of a seeded permutation, and the
batches take the window's items in that order (a batch may straddle two windows). So step s needs only window
(s · B) // (W · M · reuse) and the next one: workers generate the next window while the current one trains, a
resumed run regenerates the window it stopped in and continues bit-identically, and each identity is reused
exactly `reuse` × M times before it leaves. Where generation is slower than training, training waits (the
history's `stream_wait_s` says how long): raise the reuse or the workers.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time

import numpy as np

from ..errors import InputFileError, ShapeError

log = logging.getLogger(__name__)

DEFAULT_SEED_OFFSET = 1000  # the stream seed when none is given: 1000 + the corpus seed
_IN_PROCESS: dict = {}  # the generator set up in this process (workers=0)


@dataclasses.dataclass(frozen=True)
class StreamSchedule:
    """The map of every step of one process's stream (rank `rank` of `world` processes)."""

    seed: int  # the training seed (orders the windows' items), not the generator's stream seed
    batch: int
    maps_per_identity: int  # M: the generator's expressions per identity (20)
    window: int = 16  # W: identities per window
    reuse: int = 4  # uses of each map
    world: int = 1
    rank: int = 0

    def __post_init__(self):
        if self.window < 1 or self.reuse < 1 or self.batch < 1 or self.maps_per_identity < 1:
            raise ShapeError(
                f"stream window, reuse, batch and maps per identity must be positive, got {self.window}, "
                f"{self.reuse}, {self.batch}, {self.maps_per_identity}"
            )

    @property
    def items_per_window(self) -> int:
        return self.window * self.maps_per_identity * self.reuse

    @functools.lru_cache(maxsize=4)  # noqa: B019  (frozen, hashable, a handful of schedules per process)
    def window_items(self, w: int) -> np.ndarray:
        """(W·M·reuse,) int64 local item codes (local identity · M + expression) of window w, in training order."""
        m = self.maps_per_identity
        first = w * self.window * m
        passes = [
            first + np.random.default_rng([self.seed, self.rank, w, r, 0x57EA]).permutation(self.window * m)
            for r in range(self.reuse)
        ]
        return np.concatenate(passes)

    def global_identity(self, local: np.ndarray | int):
        """Stream identity index of a local one: ranks interleave, so processes never share an identity."""
        return np.asarray(local) * self.world + self.rank

    def batch_items(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(stream identity indices (B,), expression indices (B,)) int64 of the batch at `step`."""
        p = step * self.batch + np.arange(self.batch)
        w, off = np.divmod(p, self.items_per_window)
        codes = np.concatenate([self.window_items(int(k))[off[w == k]] for k in np.unique(w)])
        local, expr = np.divmod(codes, self.maps_per_identity)
        return self.global_identity(local), expr

    def windows_of(self, step: int) -> tuple[int, int]:
        """The first and last window that the batch at `step` draws from."""
        p0 = step * self.batch
        return p0 // self.items_per_window, (p0 + self.batch - 1) // self.items_per_window

    def identities_of_window(self, w: int) -> np.ndarray:
        return self.global_identity(np.arange(w * self.window, (w + 1) * self.window))

    def seen(self, steps: int) -> dict:
        """Distinct identities drawn in the first `steps` steps and the mean uses per drawn map."""
        if steps <= 0:
            return {"stream_identities": 0, "stream_uses_per_map": 0.0}
        last = steps * self.batch - 1
        w, off = divmod(last, self.items_per_window)
        current = len(np.unique(self.window_items(w)[: off + 1] // self.maps_per_identity))
        ids = w * self.window + current
        maps = w * self.window * self.maps_per_identity + min(off + 1, self.window * self.maps_per_identity)
        return {"stream_identities": int(ids), "stream_uses_per_map": (last + 1) / maps}


def stream_seed(corpus, requested: int | None) -> int:
    """The generator seed of the training stream: `requested`, or 1000 + the corpus seed; never a corpus seed."""
    meta = corpus.meta
    if "seed" not in meta or not str(meta.get("generator", "")).startswith("sdvae synthetic"):
        raise InputFileError(
            f"{corpus.path} was not written by `synth` (its manifest names no synthetic generator and seed): "
            "--stream draws identities from the generator with the corpus' settings, so it needs a synth corpus"
        )
    taken = {int(meta["seed"]), *(int(s) for s in np.unique(corpus.seed))}
    seed = int(meta["seed"]) + DEFAULT_SEED_OFFSET if requested is None else int(requested)
    if seed in taken:
        raise InputFileError(
            f"stream seed {seed} is a generator seed of the corpus {corpus.path} (its seeds: {sorted(taken)}): "
            "the stream would train on its validation and test identities; pass --stream-seed with another "
            f"value (default: corpus seed + {DEFAULT_SEED_OFFSET})"
        )
    return seed


@dataclasses.dataclass(frozen=True)
class GeneratorSettings:
    seed: int  # the stream seed
    size: int
    misalign_px: float
    align: bool
    face_model: str | None = None

    @classmethod
    def of_corpus(cls, corpus, seed: int, face_model: str | None = None) -> GeneratorSettings:
        meta = corpus.meta
        return cls(seed, corpus.size, float(meta.get("misalign_px", 0.0)), bool(meta.get("align", True)), face_model)


def _generate(index: int, settings: GeneratorSettings) -> dict:
    """One stream identity (runs in a worker after `synth._init_worker`): maps as float16, like a stored corpus."""
    from ..corpus import synth

    t = time.perf_counter()
    item = synth.make_identity(int(index), settings.seed, settings.misalign_px, settings.align)
    return {
        "maps": np.asarray(item["maps"], np.float32).astype(np.float16),  # (M, H, W) mm, rounded as the corpus is
        "codes": np.asarray(item["codes"], np.float32),  # (M, E)
        "ages": np.asarray(item["ages"], np.float32),  # (M,) years
        "seconds": time.perf_counter() - t,
    }


class IdentityStream:
    """Stream identities by index: generated ahead in worker processes (or here with workers=0), held while needed."""

    def __init__(self, settings: GeneratorSettings, workers: int = 1):
        from ..corpus import synth

        self.settings = settings
        self._held: dict[int, dict] = {}
        self._pending: dict[int, object] = {}
        self._pool = None
        self.wait_s = 0.0  # time the trainer spent waiting for identities
        self.generated = 0
        self.generate_s = 0.0  # worker time spent generating
        if workers > 0:
            # spawn: the workers never inherit torch's thread pools (forking after torch has run is unsafe)
            self._pool = synth.generator_pool(workers, settings.face_model, settings.size)
        elif _IN_PROCESS.get("init") != (settings.face_model, settings.size):
            synth._init_worker(settings.face_model, settings.size)  # loads the face model: once per process
            _IN_PROCESS["init"] = (settings.face_model, settings.size)

    def request(self, indices) -> None:
        """Start generating these identities (no-op for those held or under way)."""
        for i in (int(i) for i in np.atleast_1d(indices)):
            if i in self._held or i in self._pending:
                continue
            if self._pool is None:
                self._pending[i] = None  # generated on first `get`
            else:
                self._pending[i] = self._pool.apply_async(_generate, (i, self.settings))

    def get(self, index: int) -> dict:
        index = int(index)
        if index not in self._held:
            self.request(index)
            t = time.perf_counter()
            job = self._pending.pop(index)
            item = _generate(index, self.settings) if job is None else job.get()
            self.wait_s += time.perf_counter() - t
            self.generated += 1
            self.generate_s += item["seconds"]
            self._held[index] = item
        return self._held[index]

    def keep_only(self, indices) -> None:
        """Release held identities not in `indices` (windows that are done)."""
        keep = {int(i) for i in np.atleast_1d(indices)}
        for i in [i for i in self._held if i not in keep]:
            del self._held[i]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> IdentityStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stream_items(corpus, first: int, count: int, workers: int = 1, seed: int | None = None, progress=None):
    """The generated items (`IdentityStream.get`) of the corpus' training-stream identities first .. first + count − 1,
    in order, a few requested ahead; for the closed-form fits (edit head, output stage). `progress(done, count)`."""
    settings = GeneratorSettings.of_corpus(corpus, stream_seed(corpus, seed))
    with IdentityStream(settings, workers=workers) as s:
        ahead = max(2 * workers, 1)
        last = first + count
        for i in range(first, last):
            s.request(range(i, min(i + ahead + 1, last)))
            item = s.get(i)
            s.keep_only([])
            if progress is not None:
                progress(i - first + 1, count)
            yield item


class StreamBatches:
    """The batches of the stream: maps (B, H, W) float32 mm, codes (B, E), ages (B,) years, for each step."""

    def __init__(self, schedule: StreamSchedule, stream: IdentityStream):
        self.schedule = schedule
        self.stream = stream

    def batch(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.schedule
        first, last = s.windows_of(step)
        needed = np.concatenate([s.identities_of_window(w) for w in range(first, last + 1)])
        self.stream.keep_only(needed)
        self.stream.request(needed)
        self.stream.request(s.identities_of_window(last + 1))  # the next window, while this one trains
        ids, expr = s.batch_items(step)
        items = [self.stream.get(i) for i in ids]
        if items[0]["maps"].shape[0] != s.maps_per_identity:
            raise ShapeError(
                f"the generator made {items[0]['maps'].shape[0]} maps per identity, the corpus has "
                f"{s.maps_per_identity} expressions: regenerate the corpus with this version"
            )
        maps = np.stack([it["maps"][e] for it, e in zip(items, expr, strict=True)]).astype(np.float32)
        codes = np.stack([it["codes"][e] for it, e in zip(items, expr, strict=True)])
        ages = np.array([it["ages"][e] for it, e in zip(items, expr, strict=True)], np.float32)
        return maps, codes, ages

    def close(self) -> None:
        self.stream.close()

    def stats(self, steps: int, elapsed_s: float) -> dict:
        """Identities drawn and uses per map (of the whole run), waiting and generation rates (of this process)."""
        st = self.stream
        out = self.schedule.seen(steps)
        out["stream_wait_s"] = st.wait_s
        out["stream_generated"] = st.generated
        if st.generate_s > 0:  # per worker: maps per second of generation
            out["stream_maps_per_s_per_worker"] = st.generated * self.schedule.maps_per_identity / st.generate_s
        if elapsed_s > 0:
            out["stream_maps_per_s"] = st.generated * self.schedule.maps_per_identity / elapsed_s
        return out
