"""A fast reader for the Wavefront OBJ files of face models: positions, UVs and polygons (no normals)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..errors import InputFileError


@dataclasses.dataclass(frozen=True)
class ObjMesh:
    positions: np.ndarray  # (V, 3) float32, file units
    uvs: np.ndarray  # (T, 2) float32
    corner_verts: np.ndarray  # (C,) int32, 0-based
    corner_uvs: np.ndarray  # (C,) int32, 0-based (-1 where a corner has no UV)
    poly_offsets: np.ndarray  # (F+1,) int32
    poly_groups: np.ndarray  # (F,) int32 index into `groups` (the `usemtl` material of each polygon)
    groups: tuple[str, ...]


def _floats(lines: list[bytes], width: int, path: Path, what: str) -> np.ndarray:
    if not lines:
        return np.zeros((0, width), np.float32)
    flat = np.array(b" ".join(lines).split(), dtype=np.float64)
    if flat.size != len(lines) * width:
        # A line with a missing or extra component (a truncated write, a colour after the position).
        counts = [len(ln.split()) for ln in lines]
        bad = next(i for i, c in enumerate(counts) if c != width)
        raise InputFileError(
            f"{path}: {what} line {bad + 1} has {counts[bad]} numbers, expected {width}; "
            "the file is damaged: re-extract or re-download it"
        )
    return flat.reshape(-1, width).astype(np.float32)


def read_obj_positions(path: str | Path) -> np.ndarray:
    """(V, 3) float32 positions of the `v` lines only: the fast path for blendshape and identity OBJs."""
    path = Path(path)
    data = _read(path)
    lines = [b" ".join(ln.split()[1:4]) for ln in data.split(b"\n") if ln.startswith(b"v ")]
    pos = _floats(lines, 3, path, "vertex")
    if len(pos) == 0:
        raise InputFileError(f"{path}: no vertices found; is it an OBJ file?")
    return pos


def read_obj(path: str | Path) -> ObjMesh:
    """Positions, UVs and polygons (with their `usemtl` group) of an OBJ file."""
    path = Path(path)
    data = _read(path)
    v_lines, vt_lines = [], []
    corner_v, corner_t, sizes, poly_groups = [], [], [], []
    groups: list[str] = []
    current = -1
    for num, ln in enumerate(data.split(b"\n"), start=1):
        if ln.startswith(b"v "):
            v_lines.append(b" ".join(ln.split()[1:4]))
        elif ln.startswith(b"vt "):
            vt_lines.append(b" ".join(ln.split()[1:3]))
        elif ln.startswith(b"f "):
            toks = ln.split()[1:]
            if len(toks) < 3:
                raise InputFileError(f"{path}: line {num} is a face with {len(toks)} corners; the file is damaged")
            for t in toks:
                parts = t.split(b"/")
                try:
                    corner_v.append(int(parts[0]))
                    corner_t.append(int(parts[1]) if len(parts) > 1 and parts[1] else 0)
                except ValueError:
                    raise InputFileError(f"{path}: line {num}: cannot read face corner {t!r}") from None
            sizes.append(len(toks))
            poly_groups.append(current)
        elif ln.startswith(b"usemtl"):
            name = ln.split(maxsplit=1)[1].decode("utf-8", "replace").strip() if len(ln.split()) > 1 else ""
            if name not in groups:
                groups.append(name)
            current = groups.index(name)
    positions = _floats(v_lines, 3, path, "vertex")
    uvs = _floats(vt_lines, 2, path, "texture coordinate")
    cv = np.asarray(corner_v, dtype=np.int64)
    ct = np.asarray(corner_t, dtype=np.int64)
    if len(positions) == 0 or len(sizes) == 0:
        raise InputFileError(f"{path}: no vertices or no faces found; is it a complete OBJ file?")
    # OBJ indices are 1-based; negative indices count from the end.
    cv = np.where(cv < 0, cv + len(positions), cv - 1)
    ct = np.where(ct < 0, ct + len(uvs), ct - 1)
    if cv.min() < 0 or cv.max() >= len(positions):
        raise InputFileError(
            f"{path}: a face uses vertex {int(cv.max()) + 1} but the file has {len(positions)} "
            "vertices; the file is truncated or damaged"
        )
    if ct.max() >= len(uvs):
        raise InputFileError(
            f"{path}: a face uses texture coordinate {int(ct.max()) + 1} but the file has "
            f"{len(uvs)}; the file is truncated or damaged"
        )
    offsets = np.zeros(len(sizes) + 1, dtype=np.int32)
    np.cumsum(sizes, out=offsets[1:])
    return ObjMesh(
        positions,
        uvs,
        cv.astype(np.int32),
        ct.astype(np.int32),
        offsets,
        np.asarray(poly_groups, dtype=np.int32),
        tuple(groups),
    )


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputFileError(f"{path}: file not found") from None
    except OSError as e:
        raise InputFileError(f"{path}: cannot read ({e.strerror})") from None
