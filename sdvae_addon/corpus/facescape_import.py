"""`facescape`: FaceScape's TU displacement maps into the corpus format, preprocessed as the synthetic corpus is.

The same storage, split and Dataset as `synth`, so training and evaluation run unchanged on either source. Each
subject's maps are high-passed (8 texels) and every expression is aligned to the subject's neutral map with DIS
optical flow, using the displacement map itself as the guide (no texture is read). FaceScape maps live in
FaceScape's UV layout, not ICT-FaceKit's: the manifest records `uv_layout: "facescape"`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import numpy as np

from .. import version
from ..errors import InputFileError
from .expressions import EXPRESSION_NAMES
from .facescape import FULL_MAP, iter_facescape, read_info_list, scan_facescape
from .preprocess import align_to_reference, highpass


@dataclasses.dataclass(frozen=True)
class ImportReport:
    subjects: int
    maps: int
    skipped_expressions: int


def import_facescape(
    root,
    info_list,
    out,
    code_names: tuple[str, ...],
    size: int = 256,
    crop=FULL_MAP,
    align: bool = True,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> ImportReport:
    """Convert (or resume converting) a FaceScape TU release into a corpus folder."""
    from .store import CorpusWriter

    ages = read_info_list(info_list) if isinstance(info_list, (str, os.PathLike)) else dict(info_list)
    subjects = sorted({m.subject for m in scan_facescape(root)})
    meta = {
        "generator": "FaceScape TU displacement maps",
        "sdvae": version(),
        "uv_layout": "facescape",
        "crop": list(map(float, crop)),
        "align": align,
        "seed": seed,
    }
    writer, stored = CorpusWriter.open(out, size, EXPRESSION_NAMES, code_names, meta, split_seed=seed)
    todo = [s for s in subjects if s not in stored]
    if not todo and not stored:
        raise InputFileError(f"{root}: no FaceScape subjects to import")
    done, maps, skipped = len(subjects) - len(todo), 0, 0
    for subject in iter_facescape(root, ages, code_names, size=size, crop=crop):
        if subject.subject in stored:
            continue
        mask = (np.abs(subject.maps_mm).sum(0) > 0).astype(np.float32)
        hp = np.stack([highpass(m, mask) for m in subject.maps_mm])
        neutral = np.flatnonzero(subject.expression_indices == 0)
        if align and len(neutral):
            ref = hp[neutral[0]]
            others = [k for k in range(len(hp)) if k != neutral[0]]
            result = align_to_reference([hp[k] for k in others], [hp[k] for k in others], ref, mask)
            for k, aligned in zip(others, result.aligned, strict=True):
                hp[k] = aligned * mask
        n = len(hp)
        writer.write_identity(
            subject.subject,
            hp.astype(np.float32),
            np.full(n, subject.age, np.float32),
            subject.expression_indices,
            subject.codes,
            np.full(n, seed),
        )
        maps += n
        skipped += len(subject.missing)
        done += 1
        if progress:
            progress(done, len(subjects))
    writer.close()
    return ImportReport(len(subjects), maps, skipped)
