"""The export manifest: which outputs a (kind, frame) produced, their SHA-256 and the hash of the inputs they came
from, so a rerun skips work whose outputs still verify and redoes the rest (idempotent, resumable after a kill).

Layout in the output folder: `manifest/<kind>_<key>.json`, one record per unit of work (`maps_0001.json`,
`mesh_0001-0048.abc.json`, `wrinkle-set_all.json`), written atomically after its outputs, so chunk tasks running at
once on one folder never write the same file; `manifest.json` merges them all (rewritten at the end of every run).
A unit is done when its record's inputs hash matches and every listed file exists with its SHA-256. A kill leaves
at most whole outputs without a record (redone on resume) and temporary `.<name>.*` files (removed on resume).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

from ..errors import ExportError
from ..paths import atomic_write_text, sha256_file

RECORDS = "manifest"
MERGED = "manifest.json"
FORMAT = "sdvae-export-manifest-1"


def inputs_hash(**inputs) -> str:
    """SHA-256 of the inputs as canonical JSON (sorted keys): the .blend's SHA-256, versions, options."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()


def remove_stale_temps(paths: Iterable[Path]) -> int:
    """Delete `.<name>.*` files beside each path: temporaries of `paths.atomic_path` left by a killed process."""
    n = 0
    for p in paths:
        if not p.parent.is_dir():
            continue
        for tmp in p.parent.glob(f".{p.name}.*"):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                n += 1
    return n


class Manifest:
    """The records of one output folder."""

    def __init__(self, out_dir: str | os.PathLike):
        self.out = Path(out_dir)
        self.records = self.out / RECORDS

    def _path(self, kind: str, key: str) -> Path:
        return self.records / f"{kind}_{key}.json"

    def load(self, kind: str, key: str) -> dict | None:
        try:
            record = json.loads(self._path(kind, key).read_text())
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None  # a missing or unreadable record means: not done
        return record if isinstance(record, dict) and record.get("format") == FORMAT else None

    def verified(self, kind: str, key: str, inputs: str) -> bool:
        """True when (kind, key) was done from the same inputs and all its outputs are intact."""
        record = self.load(kind, key)
        if record is None or record.get("inputs") != inputs or not record.get("outputs"):
            return False
        for rel, digest in record["outputs"].items():
            p = self.out / rel
            if not p.is_file() or sha256_file(p) != digest:
                return False
        return True

    def write(self, kind: str, key: str, inputs: str, outputs: Iterable[Path], **extra) -> dict:
        """Hash the outputs (under the output folder) and record them; call after they are all written."""
        files = {}
        for p in outputs:
            p = Path(p)
            try:
                rel = p.resolve().relative_to(self.out.resolve()).as_posix()
            except ValueError:
                raise ExportError(f"{p} is outside the output folder {self.out}") from None
            files[rel] = sha256_file(p)
        record = {"format": FORMAT, "kind": kind, "key": key, "inputs": inputs, "outputs": files, **extra}
        atomic_write_text(self._path(kind, key), json.dumps(record, indent=1, sort_keys=True) + "\n")
        return record

    def merge(self) -> Path:
        """Write `manifest.json`: every record in the folder, sorted (atomic; concurrent runs each write a whole
        file, the last one holding every record finished before it)."""
        records = []
        for p in sorted(self.records.glob("*.json")) if self.records.is_dir() else []:
            with contextlib.suppress(json.JSONDecodeError, UnicodeDecodeError, FileNotFoundError):
                r = json.loads(p.read_text())
                if isinstance(r, dict) and r.get("format") == FORMAT:
                    records.append(r)
        files = {rel: digest for r in records for rel, digest in r["outputs"].items()}
        path = self.out / MERGED
        atomic_write_text(path, json.dumps({"format": FORMAT, "records": records, "files": files}, indent=1) + "\n")
        return path
