"""The 20 FaceScape expressions as expression codes over the face model's blendshape names (neutral first).

FaceScape records each subject in 20 fixed expressions; the paper trains on them. The codes below are what each
expression does in ARKit / ICT-FaceKit terms (FACS-style: "brow raiser" = AU1+AU2 = browInnerUp + browOuterUp),
so the corpus, FaceScape maps read through `corpus.facescape`, and Blender's shape keys share one code space.
"""

from __future__ import annotations

import numpy as np

from ..errors import ShapeError

# name -> {blendshape: coefficient}; "_LR" expands to both sides.
FACESCAPE_EXPRESSIONS: tuple[tuple[str, dict[str, float]], ...] = (
    ("neutral", {}),
    ("smile", {"mouthSmile_LR": 0.8, "cheekSquint_LR": 0.5, "eyeSquint_LR": 0.3}),
    ("mouth_stretch", {"jawOpen": 0.8, "mouthStretch_LR": 0.6, "eyeWide_LR": 0.2}),
    (
        "anger",
        {"browDown_LR": 0.9, "eyeSquint_LR": 0.4, "noseSneer_LR": 0.5, "mouthPress_LR": 0.4, "mouthFrown_LR": 0.3},
    ),
    ("jaw_left", {"jawLeft": 0.8}),
    ("jaw_right", {"jawRight": 0.8}),
    ("jaw_forward", {"jawForward": 0.8}),
    ("mouth_left", {"mouthLeft": 0.8}),
    ("mouth_right", {"mouthRight": 0.8}),
    ("dimpler", {"mouthDimple_LR": 0.8, "mouthPress_LR": 0.2}),
    ("chin_raiser", {"mouthShrugLower": 0.9, "mouthShrugUpper": 0.3, "mouthPress_LR": 0.2}),
    ("lip_puckerer", {"mouthPucker": 0.9}),
    ("lip_funneler", {"mouthFunnel": 0.9, "jawOpen": 0.1}),
    ("sadness", {"browInnerUp_LR": 0.8, "mouthFrown_LR": 0.7, "mouthShrugLower": 0.3}),
    ("lip_roll", {"mouthRollLower": 0.8, "mouthRollUpper": 0.8}),
    (
        "grin",
        {
            "mouthSmile_LR": 1.0,
            "mouthStretch_LR": 0.4,
            "mouthUpperUp_LR": 0.5,
            "cheekSquint_LR": 0.7,
            "eyeSquint_LR": 0.5,
            "noseSneer_LR": 0.2,
        },
    ),
    ("cheek_blowing", {"cheekPuff_LR": 0.9}),
    ("eyes_closed", {"eyeBlink_LR": 1.0}),
    ("brow_raiser", {"browInnerUp_LR": 0.9, "browOuterUp_LR": 0.9, "eyeWide_LR": 0.3}),
    ("brow_lower", {"browDown_LR": 0.9}),
)
EXPRESSION_NAMES: tuple[str, ...] = tuple(name for name, _ in FACESCAPE_EXPRESSIONS)


def expression_code(spec: dict[str, float], names: tuple[str, ...]) -> np.ndarray:
    """(E,) float32 code over `names` from {blendshape: value}; "X_LR" sets X_L and X_R."""
    code = np.zeros(len(names), np.float32)
    for key, value in spec.items():
        targets = [key[:-3] + "_L", key[:-3] + "_R"] if key.endswith("_LR") else [key]
        for t in targets:
            if t not in names:
                raise ShapeError(f"unknown expression name {t!r}; the face model has: {', '.join(names)}")
            code[names.index(t)] = value
    return code


def expression_table(names: tuple[str, ...]) -> np.ndarray:
    """(20, E) the FaceScape expressions as codes over the face model's blendshapes; row 0 is neutral."""
    return np.stack([expression_code(spec, names) for _, spec in FACESCAPE_EXPRESSIONS])


def parse_expression_arg(text: str, names: tuple[str, ...]) -> np.ndarray:
    """A code from "name=value,name=value" (CLI and scripts); names as in the face model (or X_LR)."""
    spec = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, sep, value = item.partition("=")
        try:
            spec[key.strip()] = float(value) if sep else 1.0
        except ValueError:
            raise ShapeError(f"cannot read expression value in {item!r}: use name=value, e.g. jawOpen=0.5") from None
    return expression_code(spec, names)
