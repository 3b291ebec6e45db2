"""ICT-FaceKit (ICT Face Model Light, MIT): locate, unpack, parse once, and load from a fast binary cache.

Location order: explicit path > $SDVAE_ICT_FACEKIT > the user cache (filled by `python -m sdvae_addon fetch
ict-facekit`). A path may be the upstream `FaceXModel/` folder or a `.tar.xz`/`.tar.gz`/`.zip` archive holding it.
The first load of a folder parses its 155 OBJs (~10 s) and writes `<cache>/ict-facekit/model-<key>.npz`, where the
key is a hash of every file's SHA-256; later loads find the key through the files' sizes and modification times
(no re-hashing) and take well under a second.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import lzma
import os
import shutil
import tarfile
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import AssetError, InputFileError
from ..paths import atomic_path, atomic_write_text, sha256_file, user_cache_dir
from .base import FaceTopology
from .ict_checksums import ICT_FACEKIT_SHA256
from .linear import LinearFaceModel
from .obj import read_obj, read_obj_positions

log = logging.getLogger(__name__)

ENV_VAR = "SDVAE_ICT_FACEKIT"
CACHE_FORMAT = 1
NUM_VERTICES = 26719

# Vertex ranges of the geometry pieces, inclusive (upstream README, "Face Model Topology", light model).
PARTS: dict[str, tuple[int, int]] = {
    "face": (0, 9408),
    "head_and_neck": (9409, 11247),
    "mouth_socket": (11248, 13293),
    "eye_socket_left": (13294, 13677),
    "eye_socket_right": (13678, 14061),
    "gums_and_tongue": (14062, 17038),
    "teeth": (17039, 21450),
    "eyeball_left": (21451, 23020),
    "eyeball_right": (23021, 24590),
    "lacrimal_fluid_left": (24591, 24794),
    "lacrimal_fluid_right": (24795, 24998),
    "eye_blend_left": (24999, 25022),
    "eye_blend_right": (25023, 25046),
    "eye_occlusion_left": (25047, 25198),
    "eye_occlusion_right": (25199, 25350),
    "eyelashes_left": (25351, 26034),
    "eyelashes_right": (26035, 26718),
}
SKIN_PARTS = ("face", "head_and_neck")

HOW_TO_GET = (
    "run `python -m sdvae_addon fetch ict-facekit` (downloads and verifies the pinned upstream commit), or "
    "`python -m sdvae_addon fetch ict-facekit --from-file ARCHIVE` for an archive you already have, or set "
    f"{ENV_VAR} to a FaceXModel folder or archive"
)


def ict_cache_dir() -> Path:
    return user_cache_dir() / "ict-facekit"


def installed_dir() -> Path:
    """Where `fetch ict-facekit` installs the verified FaceXModel folder."""
    return ict_cache_dir() / "FaceXModel"


@dataclasses.dataclass(frozen=True)
class Located:
    path: Path  # the FaceXModel folder or an archive
    how: str  # "argument", "environment", "user cache"


def locate_ict(path: str | os.PathLike | None = None) -> Located:
    """Find ICT-FaceKit by the documented order, or raise AssetError saying how to get it."""
    if path is not None:
        p = Path(path).expanduser()
        if not p.exists():
            raise AssetError(f"ICT-FaceKit not found at {p}: {HOW_TO_GET}")
        return Located(p, "argument")
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser()
        if not p.exists():
            raise AssetError(f"ICT-FaceKit not found at {p} (from ${ENV_VAR}): fix the variable, or {HOW_TO_GET}")
        return Located(p, "environment")
    if (installed_dir() / "generic_neutral_mesh.obj").exists():
        return Located(installed_dir(), "user cache")
    raise AssetError(f"ICT-FaceKit not found (no argument, no ${ENV_VAR}, nothing in {installed_dir()}): {HOW_TO_GET}")


def load_ict(path: str | os.PathLike | None = None) -> LinearFaceModel:
    """Load ICT-FaceKit from a folder or archive, located as `locate_ict` documents."""
    located = locate_ict(path)
    folder = _folder_of(located.path)
    model = _load_folder(folder)
    return dataclasses.replace(model, source=f"{located.path} ({located.how})")


def _folder_of(path: Path) -> Path:
    """The FaceXModel folder for a folder or archive path (archives are unpacked once into the user cache)."""
    if path.is_dir():
        inner = find_facexmodel(path)
        if inner is None:
            raise AssetError(
                f"{path} is not an ICT-FaceKit FaceXModel folder (no generic_neutral_mesh.obj inside): {HOW_TO_GET}"
            )
        return inner
    return unpack_archive(path)


def find_facexmodel(root: Path) -> Path | None:
    """The folder holding generic_neutral_mesh.obj: root itself, root/FaceXModel, or one level further down."""
    for cand in (root, root / "FaceXModel", *sorted(root.glob("*/FaceXModel"))):
        if (cand / "generic_neutral_mesh.obj").is_file():
            return cand
    return None


def unpack_archive(archive: Path) -> Path:
    """Unpack an archive holding FaceXModel/ into the user cache once (keyed by the archive's SHA-256)."""
    digest = _sha256_file(archive)[:16]
    dest = ict_cache_dir() / f"unpacked-{digest}"
    found = find_facexmodel(dest) if dest.is_dir() else None
    if found is not None:
        return found
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=dest.parent))
    try:
        extract_archive(archive, tmp)
        if find_facexmodel(tmp) is None:
            raise AssetError(
                f"{archive} holds no FaceXModel folder (no generic_neutral_mesh.obj): is it the "
                f"ICT-FaceKit archive? {HOW_TO_GET}"
            )
        shutil.rmtree(dest, ignore_errors=True)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("unpacked %s into %s", archive, dest)
    return find_facexmodel(dest)


def extract_archive(archive: Path, dest: Path, members_under: str | None = None) -> None:
    """Extract a .tar(.xz/.gz/.bz2) or .zip safely (no absolute paths or links out), raising AssetError if corrupt."""
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                names = [n for n in zf.namelist() if members_under is None or f"/{members_under}/" in f"/{n}"]
                for n in names:
                    if n.startswith("/") or ".." in Path(n).parts:
                        raise AssetError(f"{archive}: unsafe member path {n!r}; refusing to extract")
                zf.extractall(dest, members=names)
            return
        with tarfile.open(archive) as tf:
            members = [m for m in tf.getmembers() if members_under is None or f"/{members_under}/" in f"/{m.name}"]
            tf.extractall(dest, members=members, filter="data")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError, ValueError, lzma.LZMAError, zlib.error) as e:
        if isinstance(e, FileNotFoundError):
            raise AssetError(f"{archive}: archive not found") from None
        raise AssetError(
            f"{archive} is corrupt or not an archive ({type(e).__name__}: {e}); download it again, or {HOW_TO_GET}"
        ) from None


def _sha256_file(path: Path) -> str:
    try:
        return sha256_file(path)
    except OSError as e:
        raise AssetError(f"{path}: cannot read ({e.strerror})") from None


def _model_files(folder: Path) -> tuple[list[str], list[str]]:
    """(expression names, identity file names) of a FaceXModel folder, validated."""
    idx_path = folder / "vertex_indices.json"
    try:
        meta = json.loads(idx_path.read_text())
        expressions = [str(e) for e in meta["expressions"]]
    except FileNotFoundError:
        raise AssetError(
            f"{folder}: vertex_indices.json is missing; the FaceXModel folder is incomplete: {HOW_TO_GET}"
        ) from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise InputFileError(f"{idx_path}: cannot read the expression list ({e}); the file is damaged") from None
    identities = sorted(p.name for p in folder.glob("identity[0-9][0-9][0-9].obj"))
    missing = [f"{e}.obj" for e in expressions if not (folder / f"{e}.obj").is_file()]
    if not identities or missing:
        what = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "") if missing else "identity*.obj"
        raise AssetError(f"{folder}: missing {what}; the FaceXModel folder is incomplete: {HOW_TO_GET}")
    return expressions, identities


def _stat_fingerprint(folder: Path, names: list[str]) -> str:
    h = hashlib.sha256(str(folder.resolve()).encode())
    for n in names:
        st = (folder / n).stat()
        h.update(f"{n}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _content_key(folder: Path, names: list[str]) -> tuple[str, dict[str, str]]:
    sums = {n: _sha256_file(folder / n) for n in names}
    h = hashlib.sha256(f"format{CACHE_FORMAT};".encode())
    for n in names:
        h.update(f"{n}:{sums[n]};".encode())
    return h.hexdigest()[:24], sums


def _load_folder(folder: Path) -> LinearFaceModel:
    expressions, identities = _model_files(folder)
    names = ["generic_neutral_mesh.obj", "vertex_indices.json", *identities, *[f"{e}.obj" for e in expressions]]
    cache = ict_cache_dir()
    index_path = cache / "index.json"
    try:
        index = json.loads(index_path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        index = {}
    fp = _stat_fingerprint(folder, names)
    key = index.get(fp)
    if key is not None:
        model = _read_cache(cache / f"model-{key}.npz")
        if model is not None:
            return model
    key, sums = _content_key(folder, names)
    cache_file = cache / f"model-{key}.npz"
    model = _read_cache(cache_file)
    if model is None:
        model = _parse_folder(folder, expressions, identities)
        unverified = [n for n in names if ICT_FACEKIT_SHA256.get(n) not in (None, sums[n])]
        if unverified:
            log.warning(
                "%d ICT-FaceKit files differ from the pinned upstream release (e.g. %s); loading them anyway",
                len(unverified),
                unverified[0],
            )
        _write_cache(cache_file, model)
    index[fp] = key
    try:
        atomic_write_text(index_path, json.dumps(index, indent=0))
    except OSError as e:  # a read-only cache only costs speed
        log.warning("cannot write the face-model cache index %s: %s", index_path, e)
    return model


def _parse_folder(folder: Path, expressions: list[str], identities: list[str]) -> LinearFaceModel:
    log.info("parsing ICT-FaceKit OBJs in %s (once; later loads use the cache)", folder)
    base = read_obj(folder / "generic_neutral_mesh.obj")
    neutral = base.positions
    if neutral.shape[0] != NUM_VERTICES:
        raise InputFileError(
            f"{folder / 'generic_neutral_mesh.obj'} has {neutral.shape[0]} vertices, expected "
            f"{NUM_VERTICES} (ICT Face Model Light); the file is damaged or from another model"
        )
    if (base.corner_uvs < 0).any():
        raise InputFileError(f"{folder / 'generic_neutral_mesh.obj'}: some face corners have no UV")

    def deltas(files: list[str]) -> np.ndarray:
        out = np.empty((len(files), NUM_VERTICES, 3), dtype=np.float32)
        for i, name in enumerate(files):
            pos = read_obj_positions(folder / name)
            if pos.shape[0] != NUM_VERTICES:
                raise InputFileError(
                    f"{folder / name} has {pos.shape[0]} vertices, expected {NUM_VERTICES}: the "
                    "file is truncated or from another model; re-extract or re-download it"
                )
            out[i] = pos - neutral
        return out

    meta = json.loads((folder / "vertex_indices.json").read_text())
    landmarks = np.asarray(meta["idx_to_landmark_verts"], dtype=np.int32)
    if landmarks.shape != (68,):
        raise InputFileError(f"{folder / 'vertex_indices.json'}: expected 68 landmark vertices, got {landmarks.shape}")
    topo = FaceTopology(base.corner_verts, base.poly_offsets, base.uvs, base.corner_uvs)
    skin = np.concatenate([np.arange(PARTS[p][0], PARTS[p][1] + 1) for p in SKIN_PARTS]).astype(np.int32)
    return LinearFaceModel(
        name="ICT-FaceKit",
        neutral_cm=neutral,
        topology=topo,
        expression_names=tuple(expressions),
        landmark_vertices=landmarks,
        skin_vertices=skin,
        parts=dict(PARTS),
        meta={
            "fitting_vertices": np.asarray(meta.get("idx_to_fitting_verts", []), dtype=np.int32),
            "rigid_vertices": np.asarray(meta.get("idx_to_rigid_verts", []), dtype=np.int32),
            "poly_groups": base.poly_groups,
            "groups": base.groups,
        },
        identity_basis_cm=deltas(identities),
        expression_basis_cm=deltas([f"{e}.obj" for e in expressions]),
    )


def _write_cache(path: Path, m: LinearFaceModel) -> None:
    arrays = {
        "format": np.asarray(CACHE_FORMAT),
        "neutral_cm": m.neutral_cm,
        "identity_basis_cm": m.identity_basis_cm,
        "expression_basis_cm": m.expression_basis_cm,
        "corner_verts": m.topology.corner_verts,
        "poly_offsets": m.topology.poly_offsets,
        "uvs": m.topology.uvs,
        "corner_uvs": m.topology.corner_uvs,
        "expression_names": np.asarray(m.expression_names),
        "landmark_vertices": m.landmark_vertices,
        "skin_vertices": m.skin_vertices,
        "fitting_vertices": m.meta["fitting_vertices"],
        "rigid_vertices": m.meta["rigid_vertices"],
        "poly_groups": m.meta["poly_groups"],
        "groups": np.asarray(m.meta["groups"]),
    }
    try:
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, **arrays)
    except OSError as e:
        log.warning("cannot write the face-model cache %s: %s", path, e)


def _read_cache(path: Path) -> LinearFaceModel | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format"]) != CACHE_FORMAT:
                return None
            a = {k: z[k] for k in z.files}
    except (FileNotFoundError, OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None  # missing or damaged cache: rebuild it
    topo = FaceTopology(a["corner_verts"], a["poly_offsets"], a["uvs"], a["corner_uvs"])
    return LinearFaceModel(
        name="ICT-FaceKit",
        neutral_cm=a["neutral_cm"],
        topology=topo,
        expression_names=tuple(str(s) for s in a["expression_names"]),
        landmark_vertices=a["landmark_vertices"],
        skin_vertices=a["skin_vertices"],
        parts=dict(PARTS),
        meta={
            "fitting_vertices": a["fitting_vertices"],
            "rigid_vertices": a["rigid_vertices"],
            "poly_groups": a["poly_groups"],
            "groups": tuple(str(s) for s in a["groups"]),
            "cache": str(path),
        },
        identity_basis_cm=a["identity_basis_cm"],
        expression_basis_cm=a["expression_basis_cm"],
    )
