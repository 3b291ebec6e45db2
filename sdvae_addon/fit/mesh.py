"""Scans as plain arrays: loading (OBJ, PLY, STL, GLB/glTF through trimesh), cleaning, normals, subsampling.

A scan keeps the file's own length unit; the fit finds the similarity to the face model (cm) and, from its scale,
the unit (`align.resolve_units`). glTF declares metres by specification whatever the data is, so a file's declared
unit is only a hint.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from ..errors import InputFileError, ShapeError

log = logging.getLogger(__name__)

FORMATS = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
UNITS = ("auto", "mm", "cm", "m", "face")
MIN_POINTS = 200  # fewer points cannot hold a face at any resolution worth fitting
MAX_POINTS = 500_000  # larger scans are subsampled for the fit (and the result says so)


@dataclasses.dataclass(frozen=True, eq=False)
class Scan:
    """A scan: vertices in the file's unit, triangles (or None for a point cloud), and what loading noticed."""

    vertices: np.ndarray  # (N, 3) float64, the file's unit
    faces: np.ndarray | None  # (F, 3) int64 triangles, or None (point cloud)
    name: str = "scan"
    units: str = "auto"  # "auto" or the unit the caller declared ("mm", "cm", "m", "face")
    notes: tuple[str, ...] = ()  # what loading changed (dropped NaN vertices, degenerate faces, ...)

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None

    def __post_init__(self):
        v = np.asarray(self.vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ShapeError(f"scan vertices must be (N, 3), got shape {v.shape}")
        if self.faces is not None:
            f = np.asarray(self.faces)
            if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= len(v))):
                raise ShapeError(f"scan faces must be (F, 3) indices into {len(v)} vertices, got shape {f.shape}")
        check_units(self.units)


def check_units(units: str) -> str:
    if units not in UNITS:
        raise ShapeError(
            f"units {units!r} is not one of {', '.join(UNITS)}: give the scan's length unit, 'auto' to guess it from "
            "the face's size, or 'face' for a scan without a real unit (the face model's size sets the scale)"
        )
    return units


def load_scan(path, units: str = "auto") -> Scan:
    """Read a mesh or point cloud (OBJ, PLY, STL, GLB/glTF, OFF) into a `Scan` (scene graphs are flattened with
    their transforms). Raises InputFileError for a missing, unreadable, empty or degenerate file."""
    check_units(units)
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"scan not found at {p}: give the path of an {'/'.join(FORMATS)} file")
    if p.suffix.lower() not in FORMATS:
        raise InputFileError(
            f"{p.name}: unsupported scan format {p.suffix!r}; export it as one of {', '.join(FORMATS)}"
        )
    import trimesh

    try:
        loaded = trimesh.load(str(p), process=False)
    except Exception as e:  # trimesh raises many types for a broken file; the message says which file and why
        raise InputFileError(f"cannot read scan {p}: {type(e).__name__}: {e}; check that the file is complete") from e
    if p.suffix.lower() == ".stl" and isinstance(loaded, trimesh.Trimesh):
        loaded.merge_vertices()  # STL stores three corners per triangle: weld them back into a mesh
    vertices, faces = _flatten(loaded, p)
    return clean_scan(vertices, faces, name=p.stem, units=units)


def _flatten(loaded, p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            g = loaded.geometry[geom_name]
            v = np.asarray(g.vertices, np.float64)
            v = v @ transform[:3, :3].T + transform[:3, 3]
            f = np.asarray(g.faces, np.int64) if isinstance(g, trimesh.Trimesh) else None
            parts.append((v, f))
        if not parts:
            raise InputFileError(f"scan {p} holds no geometry: export the mesh or point cloud itself")
        if all(f is not None for _, f in parts):
            offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
            return np.concatenate([v for v, _ in parts]), np.concatenate(
                [f + o for (_, f), o in zip(parts, offsets, strict=True)]
            )
        return np.concatenate([v for v, _ in parts]), None  # mixed meshes and clouds: use the points
    if isinstance(loaded, trimesh.Trimesh):
        return np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, np.float64), None
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise InputFileError(f"scan {p} holds a {type(loaded).__name__}, not a mesh or point cloud")
    return np.asarray(vertices, np.float64), None


def clean_scan(vertices, faces=None, name: str = "scan", units: str = "auto") -> Scan:
    """A `Scan` from raw arrays: drops non-finite vertices, degenerate and repeated faces; a mesh whose faces are
    all degenerate becomes a point cloud. Raises InputFileError when too few usable points remain."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputFileError(f"scan {name}: vertices must be (N, 3), got shape {v.shape}")
    notes = []
    f = None if faces is None or len(faces) == 0 else np.asarray(faces, np.int64)
    if f is not None and (f.ndim != 2 or f.shape[1] != 3):
        raise InputFileError(f"scan {name}: faces must be triangles (F, 3), got shape {f.shape}")
    if f is not None and len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InputFileError(f"scan {name}: faces index vertices outside 0..{len(v) - 1}; the file is corrupt")
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        notes.append(f"dropped {int((~finite).sum())} vertices with NaN or infinite coordinates")
        remap = np.cumsum(finite) - 1
        if f is not None:
            f = remap[f[finite[f].all(axis=1)]]
        v = v[finite]
    if f is not None:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        scale = max(float(np.ptp(v, axis=0).max()), 1e-300) if len(v) else 1.0
        good = (area2 > 1e-12 * scale**2) & (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        if not good.all():
            notes.append(f"dropped {int((~good).sum())} degenerate faces (zero area or a repeated vertex)")
        f = f[good]
        if len(f) == 0:
            notes.append("no usable faces: treated as a point cloud (point-to-point fitting, no ray casting)")
            f = None
        else:
            used = np.zeros(len(v), bool)
            used[f] = True
            if not used.all():  # loose points of a mesh are usually scanner debris
                remap = np.cumsum(used) - 1
                f, v = remap[f], v[used]
    if len(v) < MIN_POINTS:
        raise InputFileError(
            f"scan {name} has {len(v)} usable points; a face needs at least {MIN_POINTS}: export the full mesh"
        )
    sv = np.linalg.svd(v[:: max(1, len(v) // 20000)] - v.mean(axis=0), compute_uv=False)
    if sv[0] <= 0 or sv[2] < 1e-3 * sv[0]:
        shape = "a point" if sv[0] <= 0 else "a line" if sv[1] < 1e-6 * sv[0] else "a plane"
        raise InputFileError(
            f"scan {name} is degenerate: its points lie on {shape} (principal extents {sv.round(6).tolist()}); "
            "a face scan is a curved 3D surface: check the export"
        )
    for n in notes:
        log.info("%s: %s", name, n)
    return Scan(np.ascontiguousarray(v), None if f is None else np.ascontiguousarray(f), name, units, tuple(notes))


# --------------------------------------------------------------------------------------------------- geometry
def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) unit area-weighted vertex normals of a triangle mesh (zero for vertices no face uses)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(b - a, c - a)  # twice the area times the unit normal
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.where(length > 0, length, 1.0)


def point_cloud_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """(N, 3) unit normals of a point cloud from the smallest principal axis of each point's k neighbours
    (unoriented: the fit orients them towards the face model)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=min(k, len(points)))
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def boundary_vertices(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(N,) bool: vertices on an edge used by one face only (hole and scan borders, where ICP must not pull)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    key = e[:, 0] * np.int64(num_vertices) + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    border = uniq[counts == 1]
    out = np.zeros(num_vertices, bool)
    out[border // num_vertices] = True
    out[border % num_vertices] = True
    return out


def subsample(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of `count` points spread over the cloud (a random subset, reproducible)."""
    if len(points) <= count:
        return np.arange(len(points))
    return np.sort(np.random.default_rng(seed).choice(len(points), size=count, replace=False))
