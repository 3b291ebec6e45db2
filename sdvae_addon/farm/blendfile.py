"""What a .blend file's header says before Blender opens it: is it a .blend at all, and which version saved it.

Headers: `BLENDER-v405` (12 bytes: pointer size `_`/`-`, endianness `v`/`V`, version 405 = 4.5) and, from 5.0,
`BLENDER17-01v0500` (header size, format version, endianness, version 0500 = 5.0). zstd-compressed files (5.0's
default) and gzip-compressed ones (before 3.0) start with their compressor's magic; their version is checked
after Blender opened them (`bpy.data.version`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

from ..errors import InputFileError

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
GZIP_MAGIC = b"\x1f\x8b"
_LEGACY = re.compile(rb"^BLENDER[_-][vV](\d)(\d\d)")
_LARGE = re.compile(rb"^BLENDER\d\d-\d\d[vV](\d\d)(\d\d)")


@dataclasses.dataclass(frozen=True)
class BlendHeader:
    compression: str  # "none", "zstd" or "gzip"
    version: tuple[int, int] | None  # (major, minor) when the header is readable uncompressed


def read_header(path: str | os.PathLike) -> BlendHeader:
    """The header of a .blend file.

    Raises:
        InputFileError: missing, a folder, empty, or not a .blend file (says what the first bytes are).
    """
    p = Path(path)
    if not p.exists():
        raise InputFileError(f".blend file {p} does not exist: check the path (on a farm: the path mapping)")
    if not p.is_file():
        raise InputFileError(f"{p} is a folder, not a .blend file")
    try:
        with open(p, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise InputFileError(f"cannot read {p}: {e}") from e
    if head.startswith(ZSTD_MAGIC):
        return BlendHeader("zstd", None)
    if head.startswith(GZIP_MAGIC):
        return BlendHeader("gzip", None)
    for pattern in (_LEGACY, _LARGE):
        m = pattern.match(head)
        if m:
            return BlendHeader("none", (int(m.group(1)), int(m.group(2))))
    what = "empty" if not head else f"starts with {head[:12]!r}"
    raise InputFileError(
        f"{p} is not a .blend file ({what}; a .blend starts with 'BLENDER' or is zstd/gzip-compressed): "
        "the file is corrupt or truncated, re-save or re-upload it"
    )


def check_version(path: str | os.PathLike, file_version: tuple[int, int] | None, app_version: tuple) -> None:
    """Refuse a file saved by a newer Blender than the one running (data it wrote may be lost or misread).

    Raises:
        InputFileError: file_version > app_version's (major, minor).
    """
    if file_version is None:
        return
    app = tuple(app_version[:2])
    if tuple(file_version) > app:
        raise InputFileError(
            f"{Path(path).name} was saved by Blender {file_version[0]}.{file_version[1]}, newer than this Blender "
            f"{'.'.join(map(str, app_version))}: run the export with Blender {file_version[0]}.{file_version[1]} or "
            "newer (the farm's Blender), or save the file from the older version"
        )
