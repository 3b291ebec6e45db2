"""On-disk storage of a detail-map corpus: float16 map shards, per-map index arrays and a JSON manifest.

A corpus folder holds

    manifest.json              settings, the shard list, the identity split and `complete`
    shards/shard-00000.npy     (n, H, W) float16 millimetres, read through a memory map
    shards/shard-00000.npz     that shard's per-map index: identity, age, expression, code, seed

A shard holds whole identities only, and its .npy is written before its .npz (each atomically), so an .npz marks
a finished shard and an interrupted run resumes at an identity boundary (`CorpusWriter.open`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import InputFileError, ShapeError
from ..paths import atomic_path, atomic_write_text

log = logging.getLogger(__name__)

FORMAT = "sdvae-detail-corpus"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
INDEX_FIELDS = ("identity", "age", "expression", "code", "seed")
_SHARD_RE = re.compile(r"^shard-(\d{5})\.(npy|npz)$")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed entry times: the same content gives the same .npz bytes
_FIX = "regenerate the corpus in a new folder, or resume it with CorpusWriter.open and the same settings"


def shard_name(k: int) -> str:
    return f"shard-{k:05d}"


class IdentitySplit(NamedTuple):
    train: np.ndarray  # (N_train,) int64, sorted
    test: np.ndarray  # (N_test,) int64, sorted


def split_identities(identities, test_fraction: float = 0.1, seed: int = 0) -> IdentitySplit:
    """Split identities (duplicates and order ignored) into train/test by a seeded permutation.

    The test set holds floor(test_fraction * N) identities, at least one when test_fraction > 0 and N >= 2: the
    paper's 605 identities at 0.1 give 545 train / 60 test.
    """
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    ids = np.unique(np.asarray(identities, dtype=np.int64).reshape(-1))
    n = len(ids)
    n_test = math.floor(test_fraction * n + 1e-9)
    if test_fraction > 0 and n >= 2:
        n_test = max(n_test, 1)
    perm = np.random.default_rng(seed).permutation(n)
    return IdentitySplit(np.sort(ids[perm[n_test:]]), np.sort(ids[perm[:n_test]]))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _normalise_meta(meta: dict) -> dict:
    try:
        return json.loads(json.dumps(dict(meta), default=_json_default, sort_keys=True))
    except (TypeError, ValueError) as e:
        raise ValueError(f"corpus meta must be JSON-serialisable (it is stored in {MANIFEST}): {e}") from e


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputFileError(f"corpus manifest {path} is not valid JSON ({e}): {_FIX}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputFileError(f"{path} is not a detail-corpus manifest (format {FORMAT!r} expected): {_FIX}")
    if int(data.get("format_version", 0)) > FORMAT_VERSION:
        raise InputFileError(
            f"{path} has corpus format version {data['format_version']}, this version reads "
            f"up to {FORMAT_VERSION}: update the add-on or regenerate the corpus"
        )
    return data


def _npy_layout(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from an .npy header; InputFileError if missing, not .npy, or shorter than its header says."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            expected = f.tell() + math.prod(shape) * dtype.itemsize
            actual = os.fstat(f.fileno()).st_size
    except FileNotFoundError as e:
        raise InputFileError(f"corpus shard {path} is missing: {_FIX}") from e
    except (OSError, ValueError, EOFError) as e:
        raise InputFileError(f"corpus shard {path} is not a readable .npy file ({e}): {_FIX}") from e
    if actual < expected:
        raise InputFileError(f"corpus shard {path} is truncated ({actual} bytes, its header needs {expected}): {_FIX}")
    return tuple(shape), dtype


def _read_index(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in INDEX_FIELDS}
    except FileNotFoundError as e:
        raise InputFileError(f"corpus shard index {path} is missing: {_FIX}") from e
    except KeyError as e:
        raise InputFileError(f"corpus shard index {path} lacks the array {e} (it needs {INDEX_FIELDS}): {_FIX}") from e
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise InputFileError(f"corpus shard index {path} cannot be read ({e}): {_FIX}") from e


def _check_shard(folder: Path, name: str, size: int, num_codes: int, count: int | None = None) -> dict:
    """Validate one shard pair against the corpus settings; return its index arrays."""
    npy = folder / f"{name}.npy"
    shape, dtype = _npy_layout(npy)
    if len(shape) != 3 or shape[1:] != (size, size) or dtype != np.float16:
        raise InputFileError(f"corpus shard {npy} holds {dtype} {shape}, expected float16 (n, {size}, {size}): {_FIX}")
    if count is not None and shape[0] != count:
        raise InputFileError(f"corpus shard {npy} holds {shape[0]} maps, the manifest says {count}: {_FIX}")
    index = _read_index(folder / f"{name}.npz")
    n = shape[0]
    bad = [k for k in INDEX_FIELDS if len(index[k]) != n]
    if bad or index["code"].ndim != 2 or index["code"].shape[1] != num_codes:
        raise InputFileError(
            f"corpus shard index {folder / name}.npz does not match its {n} maps of {num_codes} "
            f"code coefficients (arrays {bad or ['code']}): {_FIX}"
        )
    return index


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like np.savez, with fixed entry times so that equal arrays give equal bytes."""
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for key, a in arrays.items():
                with zf.open(zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_TIME), "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(a), allow_pickle=False)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())


class ResumedWriter(NamedTuple):
    writer: CorpusWriter
    stored: frozenset[int]  # identities already in finished shards: skip them


class CorpusWriter:
    """Writes a corpus identity by identity; shards of >= maps_per_shard maps, whole identities each.

    `close()` (or leaving a `with` block normally) writes the last shard and the complete manifest. Leaving on an
    exception writes nothing more: identities still buffered are lost and regenerated on resume, which keeps the
    shard layout, and so the bytes, those of an uninterrupted run.
    """

    def __init__(
        self,
        out_dir,
        size: int,
        expression_names,
        code_names,
        meta: dict,
        maps_per_shard: int = 500,
        test_fraction: float = 0.1,
        split_seed: int = 0,
    ):
        self._setup(out_dir, size, expression_names, code_names, meta, maps_per_shard, test_fraction, split_seed)
        shards = self.out_dir / SHARD_DIR
        if (self.out_dir / MANIFEST).exists() or (
            shards.is_dir() and any(_SHARD_RE.match(p.name) for p in shards.iterdir())
        ):
            raise InputFileError(
                f"{self.out_dir} already holds a corpus (complete or interrupted): resume it with "
                "CorpusWriter.open and the same settings, or write to a new folder"
            )
        self._write_manifest(complete=False)

    @classmethod
    def open(
        cls,
        out_dir,
        size: int,
        expression_names,
        code_names,
        meta: dict,
        maps_per_shard: int = 500,
        test_fraction: float = 0.1,
        split_seed: int = 0,
    ) -> ResumedWriter:
        """A writer that resumes the run in out_dir (or starts one), and the identities it already stores."""
        w = cls.__new__(cls)
        w._setup(out_dir, size, expression_names, code_names, meta, maps_per_shard, test_fraction, split_seed)
        manifest = w.out_dir / MANIFEST
        existing = _read_json(manifest) if manifest.exists() else None
        if existing is not None:
            w._check_settings(existing)
        w._remove_partial_files()
        w._load_shards()
        w._manifest_complete_on_disk = bool(existing and existing.get("complete"))
        if not w._manifest_complete_on_disk:
            w._write_manifest(complete=False)
        if w._identities:
            log.info("resuming %s: %d identities in %d shards", w.out_dir, len(w._identities), len(w._shards))
        return ResumedWriter(w, w.stored_identities)

    def _setup(self, out_dir, size, expression_names, code_names, meta, maps_per_shard, test_fraction, split_seed):
        if int(size) < 1 or int(maps_per_shard) < 1:
            raise ValueError(f"size and maps_per_shard must be positive, got {size} and {maps_per_shard}")
        self.out_dir = Path(out_dir)
        self.size = int(size)
        self.expression_names = tuple(str(s) for s in expression_names)
        self.code_names = tuple(str(s) for s in code_names)
        self.meta = _normalise_meta(meta)
        self.maps_per_shard = int(maps_per_shard)
        self.test_fraction = float(test_fraction)
        self.split_seed = int(split_seed)
        split_identities([], self.test_fraction)  # validates test_fraction now, not at close()
        self._buffer: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
        self._buffered_ids: set[int] = set()
        self._shards: list[tuple[str, int]] = []
        self._identities: list[int] = []
        self._closed = False
        self._manifest_complete_on_disk = False

    def _settings(self) -> dict:
        return {
            "size": self.size,
            "expression_names": list(self.expression_names),
            "code_names": list(self.code_names),
            "meta": self.meta,
            "maps_per_shard": self.maps_per_shard,
            "split": {"test_fraction": self.test_fraction, "seed": self.split_seed},
        }

    def _check_settings(self, existing: dict) -> None:
        mine, theirs = self._settings(), dict(existing)
        theirs["split"] = {k: existing.get("split", {}).get(k) for k in ("test_fraction", "seed")}
        diffs = []
        for key, value in mine.items():
            if key == "meta":
                old = theirs.get("meta") or {}
                diffs += [
                    f"meta[{k!r}] {old.get(k)!r} != {value.get(k)!r}"
                    for k in sorted(set(old) | set(value))
                    if old.get(k) != value.get(k)
                ]
            elif theirs.get(key) != value:
                diffs.append(f"{key} {theirs.get(key)!r} != {value!r}")
        if diffs:
            raise InputFileError(
                f"cannot resume the corpus in {self.out_dir}: its settings differ from this run's "
                f"(stored != requested: {'; '.join(diffs)}); use the same settings, or a new folder"
            )

    def _remove_partial_files(self) -> None:
        """Temporary files of writes cut short: never valid data."""
        for folder, prefix in ((self.out_dir / SHARD_DIR, ".shard-"), (self.out_dir, f".{MANIFEST}.")):
            if folder.is_dir():
                for p in folder.iterdir():
                    if p.name.startswith(prefix):
                        log.info("removing the partial file %s", p)
                        p.unlink()

    def _load_shards(self) -> None:
        folder = self.out_dir / SHARD_DIR
        found: dict[str, set[int]] = {"npy": set(), "npz": set()}
        if folder.is_dir():
            for p in folder.iterdir():
                if m := _SHARD_RE.match(p.name):
                    found[m.group(2)].add(int(m.group(1)))
        m = len(found["npz"])
        if found["npz"] != set(range(m)):
            gap = min(set(range(m)) - found["npz"])
            raise InputFileError(
                f"corpus shard index {folder / shard_name(gap)}.npz is missing while later shards exist: {_FIX}"
            )
        for k in sorted(found["npy"] - found["npz"]):  # maps written, index not: a shard cut short
            log.info("removing the unfinished shard %s", folder / f"{shard_name(k)}.npy")
            (folder / f"{shard_name(k)}.npy").unlink()
        seen: set[int] = set()
        for k in range(m):
            index = _check_shard(folder, shard_name(k), self.size, len(self.code_names))
            ids = [int(i) for i in dict.fromkeys(index["identity"].tolist())]
            expr = index["expression"]
            bad_expr = expr[(expr < 0) | (expr >= len(self.expression_names))]
            if seen & set(ids) or len(bad_expr):
                raise InputFileError(
                    f"corpus shard {folder / shard_name(k)} repeats the identities "
                    f"{sorted(seen & set(ids))} or has expression indices {bad_expr[:5].tolist()} "
                    f"outside the {len(self.expression_names)} expression names: {_FIX}"
                )
            seen |= set(ids)
            self._identities += ids
            self._shards.append((shard_name(k), len(index["identity"])))

    @property
    def stored_identities(self) -> frozenset[int]:
        """Identities in finished shards (buffered ones are not stored until their shard is written)."""
        return frozenset(self._identities)

    def write_identity(self, identity: int, maps: np.ndarray, ages, expressions, codes, seeds) -> None:
        """Buffer one identity's K maps; a shard is written once >= maps_per_shard maps are buffered.

        maps (K, H, W) float mm with H = W = size; ages (K,) years (or one scalar); expressions (K,) int indices
        into expression_names; codes (K, E) float blendshape coefficients, E = len(code_names); seeds (K,) or one int.
        """
        if self._closed:
            raise ValueError(f"the corpus writer for {self.out_dir} is closed")
        identity = int(identity)
        if identity in self._buffered_ids or identity in self._identities:
            raise ValueError(
                f"identity {identity} is already in {self.out_dir}: skip the identities CorpusWriter.open reports"
            )
        maps = np.asarray(maps)
        if maps.ndim != 3 or maps.shape[1:] != (self.size, self.size) or maps.shape[0] < 1:
            raise ShapeError(
                f"identity {identity}: maps have shape {maps.shape}, expected (K, {self.size}, "
                f"{self.size}) with K >= 1: render at the corpus size or start a new corpus"
            )
        k = maps.shape[0]
        try:
            index = {
                "identity": np.full(k, identity, np.int64),
                "age": np.broadcast_to(np.asarray(ages, np.float32), (k,)).copy(),
                "expression": np.broadcast_to(np.asarray(expressions, np.int64), (k,)).copy(),
                "code": np.broadcast_to(np.asarray(codes, np.float32), (k, len(self.code_names))).copy(),
                "seed": np.broadcast_to(np.asarray(seeds, np.int64), (k,)).copy(),
            }
        except ValueError as e:
            raise ShapeError(
                f"identity {identity}: ages, expressions, codes or seeds do not fit {k} maps with codes "
                f"of E = {len(self.code_names)} ({e}); give one value per map, codes as (K, E)"
            ) from e
        expr = index["expression"]
        if ((expr < 0) | (expr >= len(self.expression_names))).any():
            raise ShapeError(
                f"identity {identity}: expression indices {expr.tolist()} outside [0, "
                f"{len(self.expression_names)}) of the corpus's expression names"
            )
        with np.errstate(over="ignore"):  # overflow becomes inf, reported just below
            maps16 = maps.astype(np.float16)
        for name, a in (("maps", maps16), ("ages", index["age"]), ("codes", index["code"])):
            if not np.isfinite(a).all():
                raise ShapeError(
                    f"identity {identity}: {name} hold {int((~np.isfinite(a)).sum())} NaN or infinite "
                    "values (maps must stay within float16's +-65504 mm); fix the generator settings"
                )
        self._buffer.append((maps16, index))
        self._buffered_ids.add(identity)
        if sum(len(b[0]) for b in self._buffer) >= self.maps_per_shard:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        if self._manifest_complete_on_disk:  # adding to a finished corpus: it is incomplete until close()
            self._write_manifest(complete=False)
            self._manifest_complete_on_disk = False
        name = shard_name(len(self._shards))
        folder = self.out_dir / SHARD_DIR
        maps = np.concatenate([b[0] for b in self._buffer])
        index = {key: np.concatenate([b[1][key] for b in self._buffer]) for key in INDEX_FIELDS}
        _save_npy(folder / f"{name}.npy", maps)  # maps first: the index marks the shard finished
        _save_npz(folder / f"{name}.npz", index)
        self._shards.append((name, len(maps)))
        self._identities += [int(i) for i in dict.fromkeys(index["identity"].tolist())]
        self._buffer.clear()
        self._buffered_ids.clear()
        log.debug("wrote %s: %d maps", folder / name, len(maps))

    def _write_manifest(self, complete: bool) -> None:
        data = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "complete": complete,
            "unit": "mm",
            "dtype": "float16",
            **self._settings(),
        }
        data["count"] = sum(n for _, n in self._shards)
        data["num_identities"] = len(self._identities)
        data["shards"] = [{"name": n, "count": c} for n, c in self._shards]
        if complete:
            split = split_identities(self._identities, self.test_fraction, self.split_seed)
            data["split"].update(train=split.train.tolist(), test=split.test.tolist())
        atomic_write_text(self.out_dir / MANIFEST, json.dumps(data, indent=1) + "\n")

    def close(self) -> Path:
        """Write the last shard and the complete manifest; returns the corpus folder."""
        if self._closed:
            return self.out_dir
        self._flush()
        if not self._identities:
            raise ValueError(f"no identity was written to {self.out_dir}: a corpus needs at least one")
        self._write_manifest(complete=True)
        self._closed = True
        return self.out_dir

    def __enter__(self) -> CorpusWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


class Corpus:
    """A finished corpus, read lazily: index arrays in memory, maps through per-shard memory maps."""

    def __init__(self, path):
        root = Path(path)
        if root.name == MANIFEST and root.is_file():
            root = root.parent
        self.path = root
        manifest = root / MANIFEST
        if not manifest.is_file():
            raise InputFileError(
                f"no corpus manifest at {manifest}: generate a corpus there, or resume an "
                "interrupted run with CorpusWriter.open"
            )
        m = _read_json(manifest)
        if not m.get("complete"):
            raise InputFileError(
                f"the corpus in {root} is not complete ({manifest} says complete: false): resume "
                "its generation with the same settings, or regenerate it"
            )
        try:
            self.size = int(m["size"])
            self.expression_names = tuple(m["expression_names"])
            self.code_names = tuple(m["code_names"])
            self.meta = dict(m["meta"])
            shards = [(str(s["name"]), int(s["count"])) for s in m["shards"]]
            count, test_ids = int(m["count"]), np.asarray(m["split"]["test"], np.int64)
            train_ids = np.asarray(m["split"]["train"], np.int64)
        except (KeyError, TypeError, ValueError) as e:
            raise InputFileError(f"corpus manifest {manifest} lacks or mangles {e}: {_FIX}") from e
        if not shards:
            raise InputFileError(f"corpus manifest {manifest} lists no shards: {_FIX}")
        folder = root / SHARD_DIR
        parts = [_check_shard(folder, name, self.size, len(self.code_names), n) for name, n in shards]
        if sum(n for _, n in shards) != count:
            raise InputFileError(
                f"corpus manifest {manifest} counts {count} maps, its shards hold {sum(n for _, n in shards)}: {_FIX}"
            )
        for key in INDEX_FIELDS:  # identity, expression, seed (N,) int64; age (N,) float32 years; code (N, E) float32
            setattr(self, key, np.concatenate([p[key] for p in parts]))
        self.train_identities, self.test_identities = train_ids, test_ids
        missing = np.setdiff1d(self.identity, np.concatenate([train_ids, test_ids]))
        if len(missing):
            raise InputFileError(
                f"corpus manifest {manifest} splits neither into train nor test the identities "
                f"{missing[:5].tolist()}: {_FIX}"
            )
        self.split = np.where(np.isin(self.identity, test_ids), "test", "train")
        self._shard_names = [name for name, _ in shards]
        self._shard_of = np.repeat(np.arange(len(shards)), [n for _, n in shards])
        self._local = np.concatenate([np.arange(n) for _, n in shards])
        self._mmaps: dict[int, np.ndarray] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.identity)

    def __repr__(self) -> str:
        n_ids = len(self.identities)
        return f"Corpus({str(self.path)!r}: {len(self)} maps of {self.size}x{self.size} texels in mm, {n_ids} ids)"

    @property
    def identities(self) -> np.ndarray:
        return np.unique(self.identity)

    def __getstate__(self) -> dict:  # memory maps stay behind: each process (DataLoader worker) opens its own
        state = self.__dict__.copy()
        state["_mmaps"] = {}
        return state

    def _mmap(self, k: int) -> np.ndarray:
        if self._pid != os.getpid():  # forked worker: open its own maps
            self._mmaps, self._pid = {}, os.getpid()
        if k not in self._mmaps:
            path = self.path / SHARD_DIR / f"{self._shard_names[k]}.npy"
            try:
                self._mmaps[k] = np.load(path, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise InputFileError(f"corpus shard {path} cannot be memory-mapped ({e}): {_FIX}") from e
        return self._mmaps[k]

    def indices(self, split: str | None = None, identity=None, expression=None) -> np.ndarray:
        """Sorted (n,) int64 indices of the maps matching all given filters (identity, expression: int or ints)."""
        if split not in (None, "train", "test"):
            raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")
        keep = np.ones(len(self), bool)
        if split is not None:
            keep &= self.split == split
        if identity is not None:
            keep &= np.isin(self.identity, np.atleast_1d(identity))
        if expression is not None:
            keep &= np.isin(self.expression, np.atleast_1d(expression))
        return np.flatnonzero(keep)

    def map(self, i: int) -> np.ndarray:
        """Map i as (H, W) float32 mm."""
        i = int(np.arange(len(self))[i])
        return np.asarray(self._mmap(int(self._shard_of[i]))[self._local[i]], dtype=np.float32)

    def maps(self, indices) -> np.ndarray:
        """Maps at `indices`, in that order, as (n, H, W) float32 mm; reads only those maps."""
        idx = np.arange(len(self))[np.asarray(indices, np.int64).reshape(-1)]
        out = np.empty((len(idx), self.size, self.size), np.float32)
        shard_of = self._shard_of[idx]
        for k in np.unique(shard_of):
            sel = shard_of == k
            out[sel] = self._mmap(int(k))[self._local[idx[sel]]]
        return out
