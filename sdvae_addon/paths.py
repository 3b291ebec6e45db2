"""Where the project keeps per-user data (caches, downloaded assets), and atomic file writes."""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

CACHE_ENV = "SDVAE_CACHE_DIR"


def user_cache_dir() -> Path:
    """The per-user cache: $SDVAE_CACHE_DIR, else the platform's cache folder + /sdvae (created on use)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
        return base / "sdvae" / "cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "sdvae"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sdvae"


def scratch_dir(prefix: str) -> Path:
    """A new temporary folder that is removed when the process exits, also after an error."""
    folder = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return folder


def scratch_blender_user(prefix: str) -> None:
    """Point BLENDER_USER_RESOURCES (read when bpy is imported) at a throw-away folder removed at exit, unless it
    is set: scripts and tests never touch a real Blender installation, and leave no folder behind."""
    if not os.environ.get("BLENDER_USER_RESOURCES"):
        os.environ["BLENDER_USER_RESOURCES"] = str(scratch_dir(prefix))


def sha256_file(path: str | os.PathLike, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in blocks (checkpoints, downloads, farm manifests)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path in the destination folder; on success it replaces `path` atomically.

    On any exception the temporary file is removed and `path` is left as it was. The temporary name keeps the
    destination's suffix so libraries that choose a format by extension (OpenEXR, pillow) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix, dir=path.parent
    )
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a written file gets the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
