"""Reader of FaceScape's TU-model displacement maps (licence holders only): maps in mm, ages and expression codes.

FaceScape's "TU models" release has one folder per subject id with the 20 expression displacement maps:
```
<root>/1/dpmap/1_neutral.png ... 20_brow_lower.png
<root>/2/dpmap/...
info_list_v1.txt                 one line per subject: id, gender, age (or a header naming the columns)
```
Only the leading index k of a map's file name counts (k = 1..20 in FaceScape's order, `expressions.EXPRESSION_NAMES`);
missing expressions are skipped with a warning and listed in each subject's result.

Conventions: the 4096² uint16 PNGs hold `mm = (px - 32768) / 32768 * 0.914` with the file's top row at v = 1
(`row = H - v*H, col = u*W`); they are read through `detail.mapio.read_map`, so in memory row 0 is v = 0. A map is
cropped to a box in UV fractions `(u0, v0, u1, v1)`, then resized to `size`² by area averaging (cv2.INTER_AREA).

**The crop is the user's to set.** The default crop is the whole map (0, 0, 1, 1). Where FaceScape's UV layout
puts the face (as opposed to scalp, ears and neck) could not be checked here, because no FaceScape data is
available to this project: look at a few of your own dpmap PNGs and pass the face box (the CLI's `--crop u0 v0 u1
v1`). Fractions are in UV (v up), not image rows; a non-square box is stretched to a square map.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..detail.mapio import FACESCAPE_SCALE_MM, read_map
from ..errors import InputFileError, ShapeError
from .expressions import EXPRESSION_NAMES, expression_table

log = logging.getLogger(__name__)

# FaceScape's own spelling of the 20 dpmap file names (k = index + 1); the same order as EXPRESSION_NAMES.
FACESCAPE_FILE_NAMES: tuple[str, ...] = (
    "neutral", "smile", "mouth_stretch", "anger", "jaw_left", "jaw_right", "jaw_forward", "mouth_left",
    "mouth_right", "dimpler", "chin_raiser", "lip_puckerer", "lip_funneler", "sadness", "lip_roll", "grin",
    "cheek_blowing", "eye_closed", "brow_raiser", "brow_lower",
)  # fmt: skip
NUM_EXPRESSIONS = len(FACESCAPE_FILE_NAMES)
FULL_MAP: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)  # (u0, v0, u1, v1): no crop
DPMAP_FOLDER = "dpmap"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_LEADING_INDEX = re.compile(r"^\s*(\d+)(?!\d)")
_ID_COLUMNS = ("id", "subject", "subject_id", "subjectid", "sub_id")


def _squash(name: str) -> str:
    return re.sub(r"[^a-z]", "", name.lower())


_KNOWN_NAMES = {_squash(n): k for names in (FACESCAPE_FILE_NAMES, EXPRESSION_NAMES) for k, n in enumerate(names)}


@dataclass(frozen=True)
class FaceScapeMap:
    """One displacement-map file: subject id, 0-based expression index (0 = neutral), its name, the PNG."""

    subject: int
    expression_index: int
    expression_name: str  # EXPRESSION_NAMES[expression_index] (FaceScape's "eye_closed" is "eyes_closed" there)
    path: Path


class FaceScapeSubject(NamedTuple):
    """What `iter_facescape` yields for one subject."""

    subject: int
    age: float  # years, from the info list
    maps_mm: np.ndarray  # (K, size, size) float32 mm, row 0 = v = 0; K = the expressions found
    expression_indices: np.ndarray  # (K,) int64, 0-based FaceScape indices (0 = neutral)
    codes: np.ndarray  # (K, E) float32, rows of expression_table(code_names)
    missing: tuple[str, ...]  # EXPRESSION_NAMES of the expressions with no map in dpmap/


# --- the info list -------------------------------------------------------------------------------------------------


def read_info_list(path: str | os.PathLike, strict: bool = False) -> dict[int, float]:
    """Subject id -> age in years from FaceScape's `info_list_v1.txt`.

    Whitespace-separated lines, one subject each; `#` starts a comment; blank lines are ignored. A first line
    with a column named `age` (any case) is a header (the id is the column `id`/`subject`, else the first);
    without one the columns are `id gender age`. A subject whose age is missing or not a non-negative number is
    skipped with a logged warning, or raises with `strict=True`.
    Raises:
        InputFileError: missing/unreadable file, a header without `age`, a non-integer id, conflicting ages for
            one id, no usable age at all, or (strict) a subject without an age.
    """
    path = Path(path)
    if not path.is_file():
        where = "is a folder" if path.is_dir() else "does not exist"
        raise InputFileError(
            f"FaceScape info list {path} {where}; pass the info_list_v1.txt that comes with FaceScape "
            "(one line per subject: id gender age)"
        )
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(f"cannot read the FaceScape info list {path}: {e}; expected a plain text file") from None
    id_col, age_col = 0, 2
    header_seen = False
    ages: dict[int, float] = {}
    skipped: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        if not header_seen:
            header_seen = True  # only the first non-blank line may be a header
            lower = [t.lower() for t in tokens]
            if "age" in lower:
                if lower.count("age") > 1:
                    raise InputFileError(f"{path}:{lineno}: the header {raw.strip()!r} has two columns named age")
                age_col = lower.index("age")
                id_col = next((lower.index(c) for c in _ID_COLUMNS if c in lower), 0)
                continue
            if not _is_int(tokens[0]):
                raise InputFileError(
                    f"{path}:{lineno}: the header {raw.strip()!r} has no column named 'age'; name the age column "
                    "'age', or remove the header (then the columns are: id gender age)"
                )
        if len(tokens) <= id_col or not _is_int(tokens[id_col]):
            got = tokens[id_col] if len(tokens) > id_col else "(nothing)"
            raise InputFileError(
                f"{path}:{lineno}: subject id {got!r} is not an integer in {raw.strip()!r}; expected one subject "
                "per line (id gender age, or the columns its header names)"
            )
        subject = int(tokens[id_col])
        age = _age_or_none(tokens[age_col]) if len(tokens) > age_col else None
        if age is None:
            what = repr(tokens[age_col]) if len(tokens) > age_col else "missing"
            if strict:
                raise InputFileError(
                    f"{path}:{lineno}: subject {subject} has age {what}; expected a non-negative number of years: "
                    "fix the line, or read without strict to skip the subject"
                )
            log.warning("%s:%d: subject %d has age %s; skipping it", path, lineno, subject, what)
            skipped.append(subject)
            continue
        if subject in ages and ages[subject] != age:
            raise InputFileError(
                f"{path}:{lineno}: subject {subject} is listed twice with different ages ({ages[subject]:g} and "
                f"{age:g}); keep one line per subject"
            )
        ages[subject] = age
    if not ages:
        raise InputFileError(
            f"the FaceScape info list {path} holds no subject with a usable age ({len(skipped)} skipped); expected "
            "lines 'id gender age' or a header naming an 'age' column"
        )
    return dict(sorted(ages.items()))


def _is_int(token: str) -> bool:
    return token.isdecimal()  # not isdigit(): '²' is a digit that int() refuses


def _age_or_none(token: str) -> float | None:
    try:
        age = float(token)
    except ValueError:
        return None
    return age if math.isfinite(age) and age >= 0 else None


# --- finding the maps ----------------------------------------------------------------------------------------------


def scan_facescape(root: str | os.PathLike) -> list[FaceScapeMap]:
    """Every `<root>/<id>/dpmap/<k>_<expression>.png`, sorted by subject then expression.

    Subject folders are the integer-named folders of `root`; one without `dpmap/` or with some of the 20
    expressions missing is logged as a warning (`iter_facescape` lists the missing ones per subject).
    Raises:
        InputFileError: `root` missing, no subject folders, no map at all, or two files with one index k.
    """
    root = Path(root)
    if not root.is_dir():
        where = "is a file" if root.exists() else "does not exist"
        raise InputFileError(
            f"FaceScape folder {root} {where}; pass the folder of FaceScape's TU models that holds one folder "
            "per subject (1/, 2/, ...)"
        )
    subjects = sorted((int(p.name), p) for p in root.iterdir() if p.is_dir() and p.name.isdecimal())
    if not subjects:
        hint = " (this looks like a subject's dpmap folder: pass its grandparent)" if root.name == DPMAP_FOLDER else ""
        if (root / DPMAP_FOLDER).is_dir():
            hint = " (this looks like one subject's folder: pass its parent)"
        raise InputFileError(
            f"no subject folders in {root}{hint}; expected integer-named folders 1/, 2/, ... each holding "
            f"{DPMAP_FOLDER}/1_neutral.png ... 20_brow_lower.png"
        )
    found: list[FaceScapeMap] = []
    for subject, folder in subjects:
        dpmap = folder / DPMAP_FOLDER
        if not dpmap.is_dir():
            log.warning("FaceScape subject %d has no %s/ folder (%s); skipping it", subject, DPMAP_FOLDER, dpmap)
            continue
        by_index: dict[int, Path] = {}
        for p in sorted(dpmap.iterdir()):
            if p.suffix.lower() != ".png" or not p.is_file():
                continue
            m = _LEADING_INDEX.match(p.stem)
            k = int(m.group(1)) if m else 0
            if not 1 <= k <= NUM_EXPRESSIONS:
                log.warning("%s: no leading expression index 1..%d in the name; ignoring it", p, NUM_EXPRESSIONS)
                continue
            if k in by_index:
                raise InputFileError(
                    f"two maps for expression {k} ({FACESCAPE_FILE_NAMES[k - 1]}) of subject {subject}: "
                    f"{by_index[k].name} and {p.name} in {dpmap}; only the leading index counts: remove one"
                )
            said = _KNOWN_NAMES.get(_squash(p.stem[m.end() :]))
            if said is not None and said != k - 1:
                log.warning(
                    "%s: the name says %s but index %d is %s in FaceScape's order; using the index",
                    p, FACESCAPE_FILE_NAMES[said], k, FACESCAPE_FILE_NAMES[k - 1],
                )  # fmt: skip
            by_index[k] = p
        missing = [FACESCAPE_FILE_NAMES[i] for i in range(NUM_EXPRESSIONS) if i + 1 not in by_index]
        if missing:
            log.warning(
                "FaceScape subject %d lacks %d of %d expression maps in %s: %s",
                subject, len(missing), NUM_EXPRESSIONS, dpmap, ", ".join(missing),
            )  # fmt: skip
        for k in sorted(by_index):
            found.append(FaceScapeMap(subject, k - 1, EXPRESSION_NAMES[k - 1], by_index[k]))
    if not found:
        raise InputFileError(
            f"no displacement maps under {root}: none of its {len(subjects)} subject folder(s) holds "
            f"{DPMAP_FOLDER}/<k>_<expression>.png files"
        )
    return found


# --- reading one map -----------------------------------------------------------------------------------------------


def load_facescape_map(path: str | os.PathLike, size: int = 256, crop: Sequence[float] = FULL_MAP) -> np.ndarray:
    """A FaceScape dpmap PNG as a (size, size) float32 map in mm, row 0 = v = 0, cropped and area-averaged.

    Args:
        crop: (u0, v0, u1, v1) UV fractions with 0 <= u0 < u1 <= 1 and 0 <= v0 < v1 <= 1; edges round to the
            nearest pixel. The default is the whole map: the face box of FaceScape's layout is the user's to set.
    Raises:
        InputFileError: missing, not a PNG, truncated/corrupt, or not 16-bit greyscale.
        ShapeError: bad size or crop box.
    """
    size = _check_size(size)
    crop = _check_crop(crop)
    path = Path(path)
    _check_png16_grey(path)
    full_mm = read_map(path, scale_mm=FACESCAPE_SCALE_MM)  # (H, W) mm, row 0 = v = 0
    return _crop_resize(full_mm, size, crop, what=str(path))


def _check_png16_grey(path: Path) -> None:
    if not path.is_file():
        where = "is a folder" if path.is_dir() else "does not exist"
        raise InputFileError(f"FaceScape displacement map {path} {where}; check the path")
    try:
        with open(path, "rb") as f:
            head = f.read(29)
    except OSError as e:
        raise InputFileError(f"cannot read {path}: {e}") from None
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise InputFileError(
            f"{path} is not a PNG or is truncated/corrupt ({len(head)} header bytes); FaceScape displacement maps "
            "are 16-bit greyscale PNGs: download or unpack the file again"
        )
    depth, colour = head[24], head[25]
    if depth != 16 or colour != 0:
        kind = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}.get(colour, f"type {colour}")
        raise InputFileError(
            f"{path} is a {depth}-bit {kind} PNG, but FaceScape displacement maps are 16-bit greyscale (uint16, "
            "32768 = 0 mm); use the original dpmap PNG, not a converted or 8-bit preview copy"
        )


def _crop_resize(map_mm: np.ndarray, size: int, crop: tuple[float, float, float, float], what: str) -> np.ndarray:
    """(size, size) float32: the crop box of a (H, W) map (row 0 = v = 0), area-averaged with cv2.INTER_AREA."""
    import cv2

    h, w = map_mm.shape
    u0, v0, u1, v1 = crop
    r0, c0 = min(round(v0 * h), h - 1), min(round(u0 * w), w - 1)
    r1, c1 = max(round(v1 * h), r0 + 1), max(round(u1 * w), c0 + 1)
    box = np.ascontiguousarray(map_mm[r0:r1, c0:c1], dtype=np.float32)
    if box.shape[0] < size or box.shape[1] < size:
        log.warning(
            "%s: the crop %s is only %dx%d pixels, fewer than the %dx%d output; the map is upsampled",
            what, crop, box.shape[0], box.shape[1], size, size,
        )  # fmt: skip
    if box.shape == (size, size):
        return box
    return cv2.resize(box, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32, copy=False)


def _check_size(size) -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ShapeError(f"size must be a positive integer number of pixels, got {size!r}; e.g. 256")
    return int(size)


def _check_crop(crop) -> tuple[float, float, float, float]:
    try:
        box = tuple(float(x) for x in crop)
    except (TypeError, ValueError):
        box = ()
    ok = (
        len(box) == 4
        and all(math.isfinite(x) for x in box)
        and 0.0 <= box[0] < box[2] <= 1.0
        and 0.0 <= box[1] < box[3] <= 1.0
    )
    if not ok:
        raise ShapeError(
            f"bad crop box {crop!r}; expected (u0, v0, u1, v1) UV fractions with 0 <= u0 < u1 <= 1 and "
            "0 <= v0 < v1 <= 1 (v up), e.g. --crop 0 0 1 1 for the whole map"
        )
    return box  # type: ignore[return-value]


# --- the whole data set --------------------------------------------------------------------------------------------


def iter_facescape(
    root: str | os.PathLike,
    info_list: str | os.PathLike | Mapping[int, float],
    code_names: Sequence[str],
    size: int = 256,
    crop: Sequence[float] = FULL_MAP,
    skip_missing_age: bool = False,
) -> Iterator[FaceScapeSubject]:
    """Per subject (in id order): its age, its maps (K, size, size) mm, their 0-based indices and codes (K, E).

    Everything but the maps is checked when this is called, before any map is read: the crop, the size, the
    code names, the info list (a path, read with `read_info_list`, or an id -> age mapping) and the folders.
    Args:
        code_names: the face model's blendshape names (E); codes are rows of `expression_table(code_names)`.
        skip_missing_age: leave out (with a logged warning) subjects the info list gives no age, instead of raising.
    Raises:
        InputFileError: see `scan_facescape`, `read_info_list`, `load_facescape_map`; a subject without an age.
        ShapeError: bad size or crop, a code name unknown to the expression table.
    """
    size = _check_size(size)
    crop = _check_crop(crop)
    table = expression_table(tuple(code_names))  # (20, E)
    source = "the given ages" if isinstance(info_list, Mapping) else str(info_list)
    ages = dict(info_list) if isinstance(info_list, Mapping) else read_info_list(info_list)
    by_subject: dict[int, list[FaceScapeMap]] = {}
    for m in scan_facescape(root):
        by_subject.setdefault(m.subject, []).append(m)
    no_age = [s for s in by_subject if s not in ages]
    if no_age:
        listed = ", ".join(map(str, no_age[:10])) + (f" and {len(no_age) - 10} more" if len(no_age) > 10 else "")
        if not skip_missing_age:
            raise InputFileError(
                f"{len(no_age)} FaceScape subject(s) have no age in {source}: {listed}; add their ages to the "
                "info list, or pass skip_missing_age=True to leave them out"
            )
        log.warning("leaving out %d FaceScape subject(s) without an age in %s: %s", len(no_age), source, listed)
        for s in no_age:
            del by_subject[s]
    return _iter_subjects(by_subject, ages, table, size, crop)


def _iter_subjects(
    by_subject: dict[int, list[FaceScapeMap]],
    ages: Mapping[int, float],
    table: np.ndarray,
    size: int,
    crop: tuple[float, float, float, float],
) -> Iterator[FaceScapeSubject]:
    for subject, entries in by_subject.items():
        maps_mm = np.stack([load_facescape_map(m.path, size, crop) for m in entries])  # (K, size, size)
        indices = np.array([m.expression_index for m in entries], dtype=np.int64)  # (K,)
        present = set(indices.tolist())
        missing = tuple(EXPRESSION_NAMES[i] for i in range(NUM_EXPRESSIONS) if i not in present)
        yield FaceScapeSubject(subject, float(ages[subject]), maps_mm, indices, table[indices], missing)
