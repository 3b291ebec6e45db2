"""Batch fitting of a folder of scans (`fit-scan --folder DIR`): one input per index, so a farm runs one task each.

Inputs are the folder's scan files (OBJ, PLY, STL, GLB/glTF, OFF; not its subfolders) sorted by name; input I is
written to OUT/<stem>/ with `fit_done.json` last: the input's SHA-256, the options that shape the fit, SDVAE's
version and the SHA-256 of every output. A rerun skips an input whose record matches and whose outputs still hash
the same, and redoes the rest, so a killed or requeued task resumes. A landmarks file beside a scan
(`<stem>.landmarks.json`, `.txt` or `.npy`) is used for it; without one the landmarks are found automatically. One
failed input does not stop the others: it is listed in the summary (OUT/summaries/fit_<which>.json) and the exit is 1.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from .. import version
from ..errors import InputFileError, SdvaeError
from ..farm.manifest import sha256_file
from ..paths import atomic_write_text
from .mesh import FORMATS

DONE = "fit_done.json"
FORMAT = "sdvae-fit-done-1"
SUMMARIES = "summaries"
LANDMARK_SUFFIXES = (".json", ".txt", ".npy")

# fit_one(scan_path, landmarks_path | None, out_dir, options) -> {name: Path} of the files it wrote
FitOne = Callable[[Path, "Path | None", Path, dict], dict]


def list_scans(folder: str | os.PathLike) -> list[Path]:
    """The folder's scan files sorted by name (the task index of each is its position). InputFileError for a
    missing folder, one without scans, or two scans with one stem (they would share an output folder)."""
    d = Path(folder)
    if not d.is_dir():
        raise InputFileError(f"scan folder not found at {d}: give a folder of {'/'.join(FORMATS)} files")
    scans = sorted((p for p in d.iterdir() if p.is_file() and p.suffix.lower() in FORMATS), key=lambda p: p.name)
    if not scans:
        raise InputFileError(f"{d} holds no scans: put {'/'.join(FORMATS)} files in it (subfolders are not read)")
    seen: dict[str, Path] = {}
    for p in scans:
        if p.stem == SUMMARIES:
            raise InputFileError(f"{p.name} in {d} would write OUT/{SUMMARIES}/, where the summaries go: rename it")
        if p.stem in seen:
            raise InputFileError(
                f"{seen[p.stem].name} and {p.name} in {d} share the name {p.stem!r} and would write one output "
                "folder: rename one"
            )
        seen[p.stem] = p
    return scans


def select(scans: list[Path], index: int | None) -> list[int]:
    """The indices to run: all of them (index None), or the one given; InputFileError when it is out of range."""
    if index is None:
        return list(range(len(scans)))
    if not 0 <= index < len(scans):
        raise InputFileError(
            f"--index {index} is out of range: the folder holds {len(scans)} scan(s), indices 0-{len(scans) - 1} "
            f"(submit the job with Indices=0-{len(scans) - 1})"
        )
    return [index]


def landmarks_for(scan: Path) -> Path | None:
    """`<stem>.landmarks.json|txt|npy` beside the scan, when there is one."""
    for suffix in LANDMARK_SUFFIXES:
        p = scan.with_name(f"{scan.stem}.landmarks{suffix}")
        if p.is_file():
            return p
    return None


def _record(scan: Path, landmarks: Path | None, options: dict) -> dict:
    return {
        "format": FORMAT,
        "input": scan.name,
        "input_sha256": sha256_file(scan),
        "landmarks_sha256": sha256_file(landmarks) if landmarks else None,
        "options": options,
        "sdvae_version": version(),  # a new release refits (its models may differ)
    }


def is_done(out_dir: Path, expected: dict) -> bool:
    """True when OUT/<stem>/fit_done.json matches the input and options and every listed output still verifies."""
    try:
        done = json.loads((out_dir / DONE).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(done, dict) or any(done.get(k) != v for k, v in expected.items()):
        return False
    files = done.get("files")
    if not isinstance(files, dict) or not files:
        return False
    for name, digest in files.items():
        p = out_dir / name
        if not p.is_file() or sha256_file(p) != digest:
            return False
    return True


def run_folder(
    folder, out, *, index: int | None = None, options: dict | None = None, force: bool = False,
    fit_one: FitOne | None = None, log: Callable[[str], None] = lambda s: None,
) -> dict:  # fmt: skip
    """Fit the selected inputs of `folder` into `out`; returns the summary (also written to OUT/summaries/).
    Bad input (folder, index, output folder) raises before anything is written; a failed fit is recorded and the
    others still run."""
    scans = list_scans(folder)
    chosen = select(scans, index)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputFileError(f"cannot write to the output folder {out}: {e.strerror or e}") from e
    options = dict(options or {})
    fit_one = fit_one or fit_scan_file
    t0 = time.perf_counter()
    done, skipped, failed = [], [], []
    for i in chosen:
        scan = scans[i]
        dest = out / scan.stem
        lm = landmarks_for(scan)
        expected = _record(scan, lm, options)
        entry = {"index": i, "input": scan.name, "out": str(dest)}
        if not force and is_done(dest, expected):
            skipped.append(entry)
            log(f"[{i}] {scan.name}: done before, outputs verify")
            continue
        start = time.perf_counter()
        log(f"[{i}] {scan.name}: fitting{' with ' + lm.name if lm else ''}")
        try:
            (dest / DONE).unlink(missing_ok=True)
            paths = fit_one(scan, lm, dest, options)
            files = {Path(p).relative_to(dest).as_posix(): sha256_file(p) for p in paths.values()}
            atomic_write_text(dest / DONE, json.dumps({**expected, "files": files}, indent=1, sort_keys=True))
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:  # one input's failure is reported; the others still run
            msg = str(e) if isinstance(e, SdvaeError) else f"{type(e).__name__}: {e}"
            failed.append({**entry, "error": msg})
            log(f"[{i}] {scan.name}: failed: {msg}")
            if not isinstance(e, SdvaeError):
                log(traceback.format_exc())
            continue
        done.append({**entry, "seconds": round(time.perf_counter() - start, 2)})
    which = "all" if index is None else f"{index:04d}"
    summary = {
        "folder": str(Path(folder)),
        "out": str(out),
        "inputs": len(scans),
        "selected": chosen,
        "done": done,
        "skipped": skipped,
        "failed": failed,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    path = out / SUMMARIES / f"fit_{which}.json"
    path.parent.mkdir(exist_ok=True)
    atomic_write_text(path, json.dumps(summary, indent=1))
    summary["summary_file"] = str(path)
    return summary


def fit_scan_file(scan: Path, landmarks: Path | None, out_dir: Path, options: dict) -> dict:
    """The real fit of one input (what `fit-scan SCAN` does): load, fit, write; returns name -> Path."""
    from .landmark_io import read_landmarks
    from .scan import FitConfig, fit_scan, load_scan, write_fit

    units = options.get("units", "auto")
    s = load_scan(scan, units=units)
    fit = fit_scan(
        s, landmarks=read_landmarks(landmarks) if landmarks else None, checkpoint=options.get("checkpoint", "default"),
        iterations=options.get("iterations"), units=units, age_years=options.get("age_years"),
        config=FitConfig(denoise=options.get("denoise", True)),
    )  # fmt: skip
    return write_fit(fit, out_dir)
