"""Wrinkle-map sets, the convention artists know from MetaHuman: a neutral map plus one delta map per expression
group and an age delta, blended linearly by weights that simple drivers compute from the shape-key values:

    map ≈ neutral + Σ_g w_g · delta_g + w_age · delta_age,   w_g = max(values of the group's keys),
    w_age = (age - age_neutral) / (age_key - age_neutral)

Each delta is decoded exactly at its key pose (the group's keys at 1, the others at 0, at the neutral age), so the
blend reproduces exact decoding at every key pose by construction; between and across poses it is the linear
approximation a renderer without the add-on can evaluate. `blend_error` measures how far that is from exact
decoding over an animation.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import ShapeError

# Expression groups: which shape keys wrinkle the same skin. Sides stay apart (the map is spatial), the eye-look
# and jaw-sideways keys move no skin detail worth a map.
GROUPS: dict[str, tuple[str, ...]] = {
    "brow_raise_L": ("browInnerUp_L", "browOuterUp_L"),
    "brow_raise_R": ("browInnerUp_R", "browOuterUp_R"),
    "brow_down_L": ("browDown_L",),
    "brow_down_R": ("browDown_R",),
    "squint_L": ("eyeSquint_L", "eyeBlink_L", "cheekSquint_L"),
    "squint_R": ("eyeSquint_R", "eyeBlink_R", "cheekSquint_R"),
    "sneer_L": ("noseSneer_L", "mouthUpperUp_L"),
    "sneer_R": ("noseSneer_R", "mouthUpperUp_R"),
    "smile_L": ("mouthSmile_L", "mouthDimple_L", "mouthStretch_L"),
    "smile_R": ("mouthSmile_R", "mouthDimple_R", "mouthStretch_R"),
    "frown_L": ("mouthFrown_L", "mouthPress_L", "mouthLowerDown_L"),
    "frown_R": ("mouthFrown_R", "mouthPress_R", "mouthLowerDown_R"),
    "pucker": ("mouthPucker", "mouthFunnel", "mouthRollLower", "mouthRollUpper"),
    "chin": ("mouthShrugLower", "mouthShrugUpper", "mouthClose"),
    "jaw_open": ("jawOpen",),
    "puff": ("cheekPuff_L", "cheekPuff_R"),
}


@dataclasses.dataclass(frozen=True)
class WrinkleSet:
    neutral: np.ndarray  # (H, W) mm at expression 0, age_neutral
    deltas: dict[str, np.ndarray]  # group -> (H, W) mm: decode(key pose) - neutral
    age_delta: np.ndarray  # (H, W) mm: decode(expression 0, age_key) - neutral
    groups: dict[str, tuple[str, ...]]  # group -> the shape keys (model names) whose max drives it
    age_neutral: float
    age_key: float

    def weights(self, code: np.ndarray, names: tuple[str, ...], age_years: float) -> dict[str, float]:
        """The driver values: each group's max key value, and the age weight."""
        index = {n: k for k, n in enumerate(names)}
        w = {g: float(max(code[index[n]] for n in keys)) for g, keys in self.groups.items()} if len(names) else {}
        w["age"] = (float(age_years) - self.age_neutral) / (self.age_key - self.age_neutral)
        return w

    def blend(self, weights: dict[str, float]) -> np.ndarray:
        out = self.neutral.astype(np.float32).copy()
        for g, d in self.deltas.items():
            if weights.get(g, 0.0):
                out += np.float32(weights[g]) * d
        if weights.get("age", 0.0):
            out += np.float32(weights["age"]) * self.age_delta
        return out


def key_pose(group_keys: tuple[str, ...], names: tuple[str, ...]) -> np.ndarray:
    code = np.zeros(len(names), np.float32)
    for n in group_keys:
        code[names.index(n)] = 1.0
    return code


def build(decode, names: tuple[str, ...], age_neutral: float, age_key: float, groups=None) -> WrinkleSet:
    """Decode the set with `decode(code (E,), age_years) -> (H, W) mm` (one identity)."""
    groups = dict(GROUPS if groups is None else groups)
    missing = sorted({n for keys in groups.values() for n in keys} - set(names))
    if missing:
        groups = {g: tuple(n for n in keys if n in names) for g, keys in groups.items()}
        groups = {g: keys for g, keys in groups.items() if keys}
    if not groups:
        raise ShapeError("none of the wrinkle groups' shape keys are in this model's expressions")
    if abs(age_key - age_neutral) < 1e-3:
        raise ShapeError("the age key must differ from the neutral age")
    zero = np.zeros(len(names), np.float32)
    neutral = np.asarray(decode(zero, age_neutral), np.float32)
    deltas = {
        g: np.asarray(decode(key_pose(keys, names), age_neutral), np.float32) - neutral for g, keys in groups.items()
    }
    age_delta = np.asarray(decode(zero, age_key), np.float32) - neutral
    return WrinkleSet(neutral, deltas, age_delta, groups, float(age_neutral), float(age_key))


def blend_error(ws: WrinkleSet, decode, codes: np.ndarray, ages: np.ndarray, names, mask=None) -> dict:
    """RMSE and max abs error (mm) of the blend against exact decoding over frames (codes (F, E), ages (F,))."""
    sq, mx, n = 0.0, 0.0, 0
    per_frame = []
    for code, age in zip(codes, ages, strict=True):
        exact = np.asarray(decode(code, float(age)), np.float32)
        diff = ws.blend(ws.weights(code, names, float(age))) - exact
        if mask is not None:
            diff = diff[mask]
        e2 = float(np.mean(diff.astype(np.float64) ** 2))
        per_frame.append(np.sqrt(e2))
        sq += e2
        mx = max(mx, float(np.abs(diff).max()))
        n += 1
    return {
        "rmse_mm": float(np.sqrt(sq / max(n, 1))),
        "max_abs_mm": mx,
        "median_frame_rmse_mm": float(np.median(per_frame)) if per_frame else 0.0,
        "frames": n,
    }
