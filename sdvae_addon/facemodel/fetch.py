"""`fetch ict-facekit`: download (or take a local archive of) ICT-FaceKit, verify every file, install it.

The download is the upstream repository's archive at the pinned commit; every file of `FaceXModel/` is checked
against the SHA-256 sums embedded in `ict_checksums.py` before it is installed into the user cache, so a
half-downloaded or altered model is never used. Offline, `--from-file` takes the same archive (or an archive of
just the `FaceXModel/` folder) from disk.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

from ..errors import AssetError, DownloadError
from .ict import extract_archive, find_facexmodel, ict_cache_dir, installed_dir
from .ict_checksums import ICT_FACEKIT_COMMIT, ICT_FACEKIT_SHA256

log = logging.getLogger(__name__)

ICT_FACEKIT_URL = f"https://github.com/ICT-VGL/ICT-FaceKit/archive/{ICT_FACEKIT_COMMIT}.tar.gz"

Progress = Callable[[int, int | None], None]  # (bytes done, total or None)


def verify_facexmodel(folder: Path) -> list[str]:
    """Names of files that are missing or differ from the pinned checksums (empty list: all good)."""
    bad = []
    for name, want in ICT_FACEKIT_SHA256.items():
        p = folder / name
        if not p.is_file():
            bad.append(f"{name} (missing)")
            continue
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        if h.hexdigest() != want:
            bad.append(f"{name} (checksum mismatch)")
    return bad


def download(
    url: str, dest: Path, progress: Progress | None = None, timeout_s: float = 30.0, offline_hint: str | None = None
) -> None:
    """Stream `url` to `dest` atomically; raise DownloadError with a way out when offline (`offline_hint`: what to
    do instead; the default names the ICT-FaceKit ways)."""
    tmp = dest.with_name(dest.name + ".part")
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r, open(tmp, "wb") as f:
            total = int(r.headers.get("Content-Length") or 0) or None
            done = 0
            for chunk in iter(lambda: r.read(1 << 20), b""):
                f.write(chunk)
                done += len(chunk)
                if progress:
                    progress(done, total)
        os.replace(tmp, dest)
    except (urllib.error.URLError, OSError, TimeoutError) as e:
        tmp.unlink(missing_ok=True)
        reason = getattr(e, "reason", e)
        hint = offline_hint or (
            "`python -m sdvae_addon fetch ict-facekit --from-file ARCHIVE`, or set SDVAE_ICT_FACEKIT to an unpacked "
            "FaceXModel folder"
        )
        raise DownloadError(
            f"could not download {url} ({reason}). If this machine is offline, download that file elsewhere and run "
            f"{hint}"
        ) from None


def fetch_ict_facekit(
    from_file: str | os.PathLike | None = None,
    url: str = ICT_FACEKIT_URL,
    progress: Progress | None = None,
    force: bool = False,
) -> Path:
    """Install a verified FaceXModel folder into the user cache and return its path."""
    target = installed_dir()
    if target.is_dir() and not force and not verify_facexmodel(target):
        log.info("ICT-FaceKit already installed and verified at %s", target)
        return target
    cache = ict_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".fetch-", dir=cache))
    try:
        if from_file is None:
            archive = work / "ict-facekit.tar.gz"
            download(url, archive, progress)
        else:
            archive = Path(from_file).expanduser()
            if not archive.is_file():
                raise AssetError(
                    f"{archive}: file not found (expected the ICT-FaceKit repository archive or an "
                    "archive of its FaceXModel folder)"
                )
        extract_archive(archive, work / "x", members_under="FaceXModel")
        folder = find_facexmodel(work / "x")
        if folder is None:
            raise AssetError(
                f"{archive} holds no FaceXModel folder: is it the ICT-FaceKit archive at commit {ICT_FACEKIT_COMMIT}?"
            )
        bad = verify_facexmodel(folder)
        if bad:
            raise AssetError(
                f"{archive}: {len(bad)} of {len(ICT_FACEKIT_SHA256)} files fail verification against "
                f"commit {ICT_FACEKIT_COMMIT} (e.g. {', '.join(bad[:3])}); the archive is damaged or "
                "from another version: download it again"
            )
        old = target.with_name(target.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        if target.exists():
            os.replace(target, old)
        os.replace(folder, target)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    log.info("installed ICT-FaceKit into %s", target)
    return target
