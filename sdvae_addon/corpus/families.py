"""Where each wrinkle family lies, built from the face model's landmarks in UV, and which blendshapes drive it.

A family is a set of furrows an identity owns (their position, count, spacing, curvature, branching differ per
person); an expression code activates it through `FAMILY_DRIVERS`, the FACS muscles behind each wrinkle:
forehead lines (frontalis: brow raise), glabella lines (corrugator/procerus: brow down), crow's feet and under-eye
lines (orbicularis oculi: squint, smile), bunny lines (nasalis: sneer), nasolabial folds (zygomaticus: smile),
marionette lines and dimples (depressor anguli oris, buccinator), perioral lines (orbicularis oris: pucker,
funnel), chin dimpling (mentalis: chin raiser). "R" is the subject's right, low u in ICT-FaceKit's UV.
"""

from __future__ import annotations

import numpy as np

from .anatomy import UVAnatomy
from .wrinkles import Furrow, bezier, taper

__all__ = ["bezier", "taper"]  # re-exported for the generator's anatomy strokes

SIDES = {"R": -1.0, "L": 1.0}  # direction of "lateral" in u
_LM = {  # Multi-PIE landmark indices per side
    "R": {
        "brow_outer": 17,
        "brow_inner": 21,
        "eye_outer": 36,
        "eye_inner": 39,
        "lower_lid": (40, 41),
        "wing": 31,
        "corner": 48,
    },
    "L": {
        "brow_outer": 26,
        "brow_inner": 22,
        "eye_outer": 45,
        "eye_inner": 42,
        "lower_lid": (46, 47),
        "wing": 35,
        "corner": 54,
    },
}


def _drivers() -> dict[str, dict[str, float]]:
    d: dict[str, dict[str, float]] = {}
    for s in SIDES:
        o = "L" if s == "R" else "R"
        d[f"forehead_{s}"] = {f"browInnerUp_{s}": 0.3, f"browOuterUp_{s}": 1.0}
        d[f"crows_feet_{s}"] = {
            f"eyeSquint_{s}": 0.7,
            f"cheekSquint_{s}": 0.6,
            f"mouthSmile_{s}": 0.45,
            f"eyeBlink_{s}": 0.15,
            f"browDown_{s}": 0.35,
            # jaw and mouth moves pull the cheeks and so the eye corners (FaceScape: eye corners hold 20 % of the
            # expression residual, driven by jaw and mouth moves)
            "jawLeft": 0.6,
            "jawRight": 0.6,
            "mouthLeft": 0.6,
            "mouthRight": 0.6,
            f"mouthStretch_{s}": 0.2,
        }
        d[f"under_eye_{s}"] = {
            f"cheekSquint_{s}": 0.7,
            f"eyeSquint_{s}": 0.5,
            f"mouthSmile_{s}": 0.3,
            f"eyeBlink_{s}": 0.2,
            "jawLeft": 0.5,
            "jawRight": 0.5,
            "mouthLeft": 0.5,
            "mouthRight": 0.5,
            f"browDown_{s}": 0.2,
        }
        d[f"bunny_{s}"] = {f"noseSneer_{s}": 1.0, f"browDown_{s}": 0.35}
        d[f"nasolabial_{s}"] = {
            f"mouthSmile_{s}": 0.6,
            f"cheekSquint_{s}": 0.3,
            f"mouthUpperUp_{s}": 0.35,
            f"noseSneer_{s}": 0.3,
            "mouthRight" if s == "R" else "mouthLeft": 0.45,
            f"mouthStretch_{s}": 0.2,
            "jawRight" if s == "L" else "jawLeft": 0.3,
            f"cheekPuff_{s}": -0.6,
        }
        d[f"marionette_{s}"] = {
            f"mouthFrown_{s}": 0.45,
            f"mouthStretch_{s}": 0.3,
            f"mouthDimple_{s}": 0.7,
            "mouthRight" if s == "R" else "mouthLeft": 0.2,
            f"mouthPress_{s}": 0.2,
            f"mouthSmile_{o}": 0.0,
        }
    d["glabella"] = {
        "browDown_L": 0.85,
        "browDown_R": 0.85,
        "noseSneer_L": 0.15,
        "noseSneer_R": 0.15,
        "browInnerUp_L": 0.1,
        "browInnerUp_R": 0.1,
    }
    d["perioral"] = {
        "mouthPucker": 0.7,
        "mouthFunnel": 0.55,
        "mouthPress_L": 0.15,
        "mouthPress_R": 0.15,
        "mouthRollUpper": 0.35,
        "mouthRollLower": 0.35,
        "mouthLeft": 0.2,
        "mouthRight": 0.2,
        "jawForward": 0.25,
    }
    d["neck"] = {
        "jawOpen": 0.5,
        "mouthStretch_L": 0.4,
        "mouthStretch_R": 0.4,
        "mouthFrown_L": 0.25,
        "mouthFrown_R": 0.25,
        "mouthShrugLower": 0.15,
    }  # platysma bands and submental folds
    d["chin"] = {
        "mouthShrugLower": 1.0,
        "mouthPress_L": 0.15,
        "mouthPress_R": 0.15,
        "mouthFrown_L": 0.12,
        "mouthFrown_R": 0.12,
        "mouthPucker": 0.3,
        "jawForward": 0.2,
    }
    return {k: {n: w for n, w in v.items() if w != 0.0} for k, v in d.items()}


FAMILY_DRIVERS: dict[str, dict[str, float]] = _drivers()
FAMILIES: tuple[str, ...] = tuple(FAMILY_DRIVERS)

# Depth (mm) at full activation for a 42-year-old of average skin, and the furrow width (Gaussian sigma, texels).
BASE_DEPTH_MM = {
    "forehead": 0.5,
    "glabella": 0.6,
    "crows_feet": 0.45,
    "under_eye": 0.26,
    "bunny": 0.28,
    "nasolabial": 0.24,
    "marionette": 0.12,
    "perioral": 0.1,
    "chin": 0.07,
    "neck": 0.16,
}
WIDTH_PX = {  # real wrinkles at 256² are 1-2 texels wide (FWHM); folds (nasolabial, marionette, neck) wider
    "forehead": (0.6, 1.0),
    "glabella": (0.6, 0.9),
    "crows_feet": (0.45, 0.7),
    "under_eye": (0.45, 0.7),
    "bunny": (0.45, 0.7),
    "nasolabial": (1.5, 2.3),
    "marionette": (0.9, 1.3),
    "perioral": (0.45, 0.65),
    "chin": (0.7, 1.0),
    "neck": (0.9, 1.4),
}


def kind(family: str) -> str:
    return family.rsplit("_", 1)[0] if family[-2:] in ("_L", "_R") else family


def driver_matrix(names: tuple[str, ...]) -> np.ndarray:
    """(F, E) weights: activation of family f = W[f] @ expression code."""
    w = np.zeros((len(FAMILIES), len(names)), np.float32)
    for i, fam in enumerate(FAMILIES):
        for name, value in FAMILY_DRIVERS[fam].items():
            if name in names:
                w[i, names.index(name)] = value
    return w


def _line(rng, pts, family, depth_scale=1.0, power=0.6, wiggle=0.0):
    pts = np.asarray(pts, np.float32)
    if wiggle:
        t = np.linspace(0, 1, len(pts))
        normal = np.stack([-np.gradient(pts[:, 1]), np.gradient(pts[:, 0])], 1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        k = rng.uniform(1.0, 2.5)
        pts = pts + normal * (wiggle * np.sin(2 * np.pi * k * t + rng.uniform(0, 6.3)))[:, None]
    n = len(pts)
    lo, hi = WIDTH_PX[kind(family)]
    width = np.full(n, rng.uniform(lo, hi), np.float32) * (0.8 + 0.4 * taper(n, 1.0))
    depth = (
        taper(n, power)
        * depth_scale
        * (0.75 + 0.25 * np.cos(np.linspace(0, rng.uniform(2, 7), n) + rng.uniform(0, 6.3)))
    )
    # Real wrinkles are broken and irregular: a smooth random gate along a long line switches stretches off.
    if n < 8:
        return Furrow(pts, depth.astype(np.float32), width)
    gate = np.cos(np.linspace(0, rng.uniform(3, 9), n) + rng.uniform(0, 6.3)) + rng.normal(0, 0.35, n)
    depth = depth * np.clip(1.6 * gate + 1.1, 0.0, 1.0)
    return Furrow(pts, depth.astype(np.float32), width)


def family_furrows(rng: np.random.Generator, a: UVAnatomy, family: str) -> list[Furrow]:
    """The furrows of one family for one identity (unit depth scale: multiply by BASE_DEPTH_MM)."""
    k = kind(family)
    s = family[-1] if family[-2:] in ("_L", "_R") else ""
    lat = SIDES.get(s, 0.0)
    L = a.landmarks_uv
    out: list[Furrow] = []
    if k == "forehead":
        brow_top = max(L[17:27, 1]) + 0.022
        top = a.hairline_v - rng.uniform(0.03, 0.06)
        n = rng.integers(3, 7)
        vs = np.sort(rng.uniform(brow_top, top, n))
        arch = rng.uniform(-0.004, 0.009)
        for v in vs:
            u0 = L[17, 0] + rng.uniform(-0.03, 0.04)
            u1 = L[26, 0] + rng.uniform(-0.04, 0.03)
            # A forehead line spans both sides; each side's layer keeps its half (a soft split at the midline).
            half = (u0, 0.5 + 0.02) if s == "R" else (0.5 - 0.02, u1)
            uu = np.linspace(half[0], half[1], 20)
            vv = v + arch * (1 - ((uu - 0.5) / 0.27) ** 2) + rng.uniform(-0.003, 0.003)
            pieces = [slice(0, 20)]
            if rng.random() < 0.35:  # a broken line
                cut = rng.integers(6, 14)
                pieces = [slice(0, cut), slice(cut + 2, 20)]
            for p in pieces:
                if p.stop - p.start >= 3:
                    out.append(
                        _line(
                            rng,
                            np.stack([uu[p], vv[p]], 1),
                            family,
                            rng.uniform(0.7, 1.2),
                            0.35,
                            wiggle=rng.uniform(0, 0.003),
                        )
                    )
            if rng.random() < 0.25:  # a branch
                b0 = np.array([rng.uniform(*sorted(half)), v])
                b1 = b0 + [rng.uniform(-0.03, 0.03), rng.uniform(0.006, 0.012) * rng.choice([-1, 1])]
                out.append(_line(rng, bezier(b0, (b0 + b1) / 2 + [0, 0.002], b1, 8), family, 0.5))
    elif k == "glabella":
        n = rng.choice([1, 2, 2, 3])
        gap = rng.uniform(0.010, 0.022)
        offsets = {1: [rng.uniform(-0.008, 0.008)], 2: [-gap, gap], 3: [-gap, 0.0, gap]}[int(n)]
        top = (L[21, 1] + L[22, 1]) / 2 + rng.uniform(0.008, 0.022)
        bottom = L[27, 1] + rng.uniform(-0.004, 0.012)
        for off in offsets:
            x_top = 0.5 + off * rng.uniform(1.1, 1.4)
            x_bot = 0.5 + off * rng.uniform(0.7, 0.95)
            pts = bezier(
                (x_top, top),
                ((x_top + x_bot) / 2 + rng.uniform(-0.004, 0.004), (top + bottom) / 2),
                (x_bot, bottom),
                12,
            )
            out.append(_line(rng, pts, family, rng.uniform(0.7, 1.2), 0.5))
        for lat_side in (-1.0, 1.0):  # corrugator lines: oblique furrows above the inner brows
            for _ in range(rng.integers(1, 3)):
                inner = L[21] if lat_side < 0 else L[22]
                c = inner + np.array([lat_side * rng.uniform(0.012, 0.03), rng.uniform(0.012, 0.03)])
                d = np.array([lat_side * 0.8, 0.6]) * rng.uniform(0.012, 0.022)
                out.append(_line(rng, [c - d, c, c + d], family, rng.uniform(0.4, 0.8)))
        if rng.random() < 0.5:  # a horizontal procerus line at the nose root
            v = L[27, 1] - rng.uniform(0.0, 0.01)
            out.append(_line(rng, bezier((0.47, v), (0.5, v - 0.003), (0.53, v), 10), family, 0.6))
    elif k == "crows_feet":
        lm = _LM[s]
        origin = L[lm["eye_outer"]] + np.array([lat * rng.uniform(0.008, 0.016), rng.uniform(-0.004, 0.004)])
        n = rng.integers(3, 6)
        angles = np.sort(rng.uniform(-50, 40, n)) + rng.normal(0, 4, n)
        for ang in np.radians(angles):
            d = np.array([lat * np.cos(ang), np.sin(ang)])
            start = origin + d * rng.uniform(0.0, 0.008)
            length = rng.uniform(0.022, 0.05)
            bend = np.array([0.0, -rng.uniform(0.0, 0.006)])
            end = start + d * length
            out.append(_line(rng, bezier(start, (start + end) / 2 + bend, end, 10), family, rng.uniform(0.7, 1.2)))
    elif k == "under_eye":
        lm = _LM[s]
        inner, outer = L[lm["eye_inner"]], L[lm["eye_outer"]]
        lid = L[list(lm["lower_lid"])].mean(0)
        for _ in range(rng.integers(1, 4)):
            dv = rng.uniform(0.012, 0.032)
            p0 = inner + [lat * 0.004, -dv * 0.7]
            p2 = outer + [lat * rng.uniform(0.0, 0.015), -dv * 0.6]
            out.append(_line(rng, bezier(p0, lid + [0, -dv * 1.35], p2, 14), family, rng.uniform(0.6, 1.1)))
    elif k == "bunny":
        lm = _LM[s]
        c = 0.5 * (L[lm["eye_inner"]] + L[28]) + np.array([lat * rng.uniform(-0.004, 0.004), -0.01])
        d = np.array([lat * 0.55, -0.83])
        perp = np.array([-d[1], d[0]])
        for j in range(rng.integers(2, 5)):
            cj = c + perp * (j - 1) * rng.uniform(0.005, 0.008)
            length = rng.uniform(0.012, 0.024)
            out.append(_line(rng, [cj - d * length / 2, cj, cj + d * length / 2], family, rng.uniform(0.7, 1.1)))
    elif k == "nasolabial":
        lm = _LM[s]
        start = L[lm["wing"]] + np.array([lat * rng.uniform(0.008, 0.016), rng.uniform(0.006, 0.016)])
        end = L[lm["corner"]] + np.array([lat * rng.uniform(0.012, 0.026), -rng.uniform(0.012, 0.035)])
        ctrl = 0.5 * (start + end) + np.array([lat * rng.uniform(0.008, 0.024), 0.0])
        out.append(_line(rng, bezier(start, ctrl, end, 16), family, 1.0, 0.4))
        if rng.random() < 0.3:  # a secondary fold, lateral and shallower
            off = np.array([lat * rng.uniform(0.012, 0.02), -0.004])
            out.append(_line(rng, bezier(start + off, ctrl + off * 1.3, end + off, 14), family, 0.5, 0.5))
    elif k == "marionette":
        lm = _LM[s]
        start = L[lm["corner"]] + np.array([lat * rng.uniform(0.004, 0.01), -rng.uniform(0.008, 0.016)])
        end = start + np.array([lat * rng.uniform(0.004, 0.02), -rng.uniform(0.035, 0.06)])
        ctrl = 0.5 * (start + end) + np.array([lat * rng.uniform(0.0, 0.01), 0.0])
        out.append(_line(rng, bezier(start, ctrl, end, 12), family, 1.0, 0.5))
        dimple = L[lm["corner"]] + np.array([lat * rng.uniform(0.022, 0.035), rng.uniform(-0.004, 0.008)])
        out.append(_line(rng, [dimple + [0, 0.009], dimple, dimple - [0, 0.009]], family, 0.6))
    elif k == "perioral":
        upper = L[48:55]  # outer upper lip contour, subject's right corner to left corner
        lower = L[[54, 55, 56, 57, 58, 59, 48]]
        for contour, sign, count in ((upper, 1.0, rng.integers(4, 9)), (lower, -1.0, rng.integers(2, 6))):
            order = np.argsort(contour[:, 0])
            cu, cv = contour[order, 0], contour[order, 1]
            us = rng.uniform(cu.min() + 0.008, cu.max() - 0.008, count)
            us = us[np.abs(us - 0.5) > 0.006]  # not across the philtrum's centre
            for u in us:
                v = np.interp(u, cu, cv) + sign * 0.003
                length = rng.uniform(0.01, 0.024)
                tilt = (u - 0.5) * rng.uniform(0.3, 0.8)
                p0 = np.array([u, v])
                p1 = p0 + np.array([tilt * length / 0.02 * 0.01, sign * length])
                out.append(_line(rng, [p0, (p0 + p1) / 2, p1], family, rng.uniform(0.6, 1.2), 0.5))
    elif k == "neck":  # horizontal folds under the chin, following the jaw line
        jaw = L[4:13]
        for _ in range(rng.integers(2, 5)):
            dv = rng.uniform(0.05, 0.16)
            w = rng.uniform(0.6, 0.9)
            pts = np.stack([0.5 + (jaw[:, 0] - 0.5) * w, jaw[:, 1] - dv + (1 - w) * 0.03], 1)
            pts = pts[(pts[:, 1] > 0.02)]
            if len(pts) >= 3:
                out.append(_line(rng, pts, family, rng.uniform(0.6, 1.2), 0.5, wiggle=0.004))
    elif k == "chin":
        v = L[57, 1] - rng.uniform(0.015, 0.028)  # the mentolabial sulcus
        w = rng.uniform(0.025, 0.045)
        out.append(
            _line(rng, bezier((0.5 - w, v + 0.004), (0.5, v - 0.006), (0.5 + w, v + 0.004), 12), family, 0.8, 0.5)
        )
    return out


def chin_region(a: UVAnatomy) -> np.ndarray:
    """(H, W) soft ellipse over the mentalis (between the lower lip and the chin): where chin dimpling forms."""
    u, v = a.uv_grid()
    L = a.landmarks_uv
    c = 0.55 * L[57] + 0.45 * L[8]
    r = ((u - c[0]) / 0.05) ** 2 + ((v - c[1]) / 0.035) ** 2
    return np.exp(-(r**2)).astype(np.float32)


def side_weight(a: UVAnatomy, side: str) -> np.ndarray:
    """(H, W) a soft partition of the face into the subject's right (low u) and left halves."""
    u, _ = a.uv_grid()
    right = 1.0 / (1.0 + np.exp((u - 0.5) / 0.012))
    return (right if side == "R" else 1.0 - right).astype(np.float32)
