"""The synthetic detail generator: any identity, at any expression code and any age (ground truth on demand).

    map_mm = face_mask · highpass( Σ_f A_f · L_f  +  Σ_g r_g(age) · S_g  +  pores + micro-relief + moles )

L_f are an identity's dynamic wrinkle families drawn at unit depth (`families.py`), A_f their depth for an expression
code and an age: A_f = gain_f · (g(W_f · code) · (0.5 + 0.8 a) + persist_f · a^1.5) with a = (age − 16)/52, so
dynamic depth depends on the person and on age, and old faces keep their wrinkles at rest. S_g are the identity's
static fine lines in four onset-age groups (they appear one group after another as the person ages); pores deepen
with age. Every random choice comes from numpy's SeedSequence((seed, identity)), so a corpus is reproducible.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from ..errors import ShapeError
from ..facemodel.base import FaceModel
from . import families as fam
from .anatomy import UVAnatomy, uv_anatomy
from .capture import MISALIGN_TAG, capture_rng, misregistration, periphery_weight, resample_shift, scanner_noise
from .features import anatomy_layer
from .preprocess import highpass
from .strain import cached_expression_flow
from .wrinkles import Furrow, band_noise, bumps, draw_furrows, oriented_noise, pores

AGE_MIN, AGE_MAX = 16.0, 68.0
STATIC_GROUPS = 4
GLOBAL_GAIN = 1.3  # dynamic wrinkles' share; with OUTPUT_SCALE calibrated against real FaceScape statistics
OUTPUT_SCALE = 2.6  # (`synth --stats`, README: "Corpus statistics")
TEXTURE_SCALE = 0.2  # pores, papules, fine relief: incompressible per-identity noise (small at 256²)
STRUCTURE_SCALE = 1.0  # the face's anatomy (`features.py`)
ANATOMY_SHIFT = 0.15  # share of the skin's motion by which anatomy outlines shift in UV between expressions
ANATOMY_SHIFT_MAX_PX = 2.5
TEXTURE_STRAIN = 0.6  # how much the skin's texture deepens per unit of areal compression
TEXTURE_SHEAR = 3.0  # and per unit of shear (sideways jaw and mouth moves drag the cheeks)
CAPTURE_NOISE_MM = 0.0065  # scanner noise of one capture at the face's centre, before OUTPUT_SCALE
STATIC_SCALE = 0.35  # randomly placed fine lines (onset-age groups)
PERSIST = (0.5, 0.9)  # share of each dynamic family kept at rest in old age


def age_factor(age: float) -> float:
    """0 at 16, 1 at 68; extrapolates linearly beyond (clamped at 0 below 16)."""
    return max((float(age) - AGE_MIN) / (AGE_MAX - AGE_MIN), 0.0)


def identity_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream identity `index` of corpus `seed` is drawn from."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x5D7AE]))


def identity_age(seed: int, index: int) -> float:
    """The age `DetailGenerator.identity(seed, index)` draws (its first draw), without drawing the rest."""
    return float(identity_rng(seed, index).uniform(AGE_MIN, AGE_MAX))


def activation_curve(x: np.ndarray) -> np.ndarray:
    """Wrinkles need some muscle effort before they show and saturate at strong effort."""
    x = np.clip(x, 0.0, 1.6)
    return (x**1.4 / (0.25 + x**1.4) * 1.25).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class Identity:
    """One synthetic person: drawn once, rendered at any expression and age."""

    index: int
    seed: int
    age: float  # the age this identity has in the corpus (any age can be rendered)
    layers: np.ndarray  # (F, H, W) dynamic families at unit depth
    gain: np.ndarray  # (F,) person-specific depth of each family
    persist: np.ndarray  # (F,) how much of each family stays at rest in old age
    static: np.ndarray  # (G, H, W) static fine lines per onset group
    onsets: np.ndarray  # (G,) onset age of each static group
    pores: np.ndarray  # (H, W) pores and micro-relief at age 16
    moles: np.ndarray  # (H, W)
    guide: np.ndarray  # (H, W) float32 in [0, 1]: a texture-like guide image (pigment) for alignment
    anatomy: np.ndarray  # (H, W) the face's own structures (eye rings, lid and lip borders, ...; `features.py`)
    roughness: float  # how strongly a capture re-records fine texture and noise for this person


class DetailGenerator:
    """Renders detail maps for a face model's UV layout (one per model and map size; cheap to keep)."""

    def __init__(self, model: FaceModel, size: int = 256):
        if size < 32:
            raise ShapeError(f"map size must be at least 32 texels, got {size}")
        self.model = model
        self.size = size
        self.anatomy: UVAnatomy = uv_anatomy(model, size)
        self.names = model.expression_names
        self.drivers = fam.driver_matrix(self.names)  # (F, E)
        self.family_names = fam.FAMILIES
        self._side = {s: fam.side_weight(self.anatomy, s) for s in ("R", "L")}
        self._chin = fam.chin_region(self.anatomy)
        self._pore_density = self._pore_density_map()
        self._texture_amp = self._texture_amplitude_map()
        self._brow_hair = self._brows()
        self._langer = self._langer_angles()
        self._periphery = periphery_weight(self.anatomy)
        self.flow = cached_expression_flow(model, size, self.anatomy.face_mask)

    # --- identities -------------------------------------------------------------------------------------------
    def identity(self, seed: int, index: int, age: float | None = None) -> Identity:
        """Identity `index` of the corpus with `seed` (its age drawn in [16, 68] unless given)."""
        rng = identity_rng(seed, index)
        a = self.anatomy
        drawn_age = float(rng.uniform(AGE_MIN, AGE_MAX))  # the first draw: `identity_age`
        skin = float(rng.lognormal(0.0, 0.22))  # overall skin laxity / depth of this person
        layers, gains, persist = [], [], []
        for family in self.family_names:
            k = fam.kind(family)
            furrows = fam.family_furrows(rng, a, family)
            depth = fam.BASE_DEPTH_MM[k]
            layer = draw_furrows(self.size, [dataclasses.replace(f, depth_mm=f.depth_mm * depth) for f in furrows])
            if k == "chin":  # mentalis dimpling: a cobbled texture over the chin
                layer = layer + self._chin * band_noise(rng, self.size, 1.3) * depth * 0.6
            if k == "glabella":  # the brows bunch together: a bulge between them
                c = 0.5 * (a.landmarks_uv[21] + a.landmarks_uv[22]) + [0, 0.012]
                u, v = a.uv_grid()
                layer = layer + depth * 0.2 * np.exp(-((u - c[0]) ** 2 / 0.03**2 + (v - c[1]) ** 2 / 0.015**2))
            if k == "forehead":
                layer = layer * self._side[family[-1]]
            layers.append(layer)
            gains.append(skin * rng.lognormal(0.0, 0.3))
            persist.append(rng.uniform(*PERSIST))
        static, onsets = self._static_lines(rng)
        # Skin texture: pores, fine relief and mid-frequency relief, stronger on the nose, cheeks and brows.
        rough = float(rng.lognormal(0.0, 0.1))
        t = TEXTURE_SCALE
        pore = pores(rng, self._pore_density * rng.uniform(0.6, 0.9), rng.uniform(0.09, 0.12) * t)
        pore -= pores(rng, np.full_like(self._pore_density, 0.09), rng.uniform(0.1, 0.14) * t)  # papules
        pore += band_noise(rng, self.size, 0.7) * rng.uniform(0.02, 0.026) * t
        pore += band_noise(rng, self.size, 1.8) * rng.uniform(0.016, 0.022) * t
        pore += self._brow_hair * band_noise(rng, self.size, 0.6) * rng.uniform(0.05, 0.09) * t
        pore = pore * self._texture_amp * rough
        anatomy = anatomy_layer(rng, a) * STRUCTURE_SCALE
        moles = self._moles(rng)
        guide = self._guide(rng, pore, moles)
        return Identity(
            index,
            int(seed),
            drawn_age if age is None else float(age),
            np.stack(layers),
            np.asarray(gains, np.float32),
            np.asarray(persist, np.float32),
            static,
            onsets,
            pore.astype(np.float32),
            moles,
            guide,
            anatomy,
            rough * float(rng.lognormal(0.0, 0.15)),
        )

    def _static_lines(self, rng) -> tuple[np.ndarray, np.ndarray]:
        """Static wrinkles in onset-age groups (group 0 from youth; the others appear one after another with age):
        fine lines along an identity-specific direction field, and microrelief along the face's Langer lines."""
        a = self.anatomy
        inside = np.argwhere(a.face_mask > 0.9)  # (N, 2) rows, cols
        angle_field = band_noise(rng, self.size, 28.0) * np.radians(35)
        groups = []
        onsets = np.sort(rng.uniform(18.0, 75.0, STATIC_GROUPS)).astype(np.float32)
        for _ in range(STATIC_GROUPS):
            furrows = []
            for _ in range(rng.integers(25, 45)):
                j, i = inside[rng.integers(len(inside))]
                c = np.array([(i + 0.5) / self.size, (j + 0.5) / self.size])
                ang = angle_field[j, i] + rng.normal(0, 0.25)
                d = np.array([np.cos(ang), np.sin(ang)]) * rng.uniform(0.008, 0.028)
                n = 6
                pts = c + np.linspace(-1, 1, n)[:, None] * d
                depth = np.sin(np.linspace(0, np.pi, n)) ** 0.5 * rng.uniform(0.03, 0.09)
                furrows.append(
                    Furrow(
                        pts.astype(np.float32), depth.astype(np.float32), np.full(n, rng.uniform(0.55, 0.8), np.float32)
                    )
                )
            groups.append(draw_furrows(self.size, furrows) * STATIC_SCALE)
        # Microrelief along the Langer lines: half of it from youth everywhere (group 0), the other half appearing
        # region by region with the later groups (a smooth random partition of the face).
        relief = oriented_noise(rng, self._langer + rng.normal(0, 0.15), rng.uniform(1.6, 2.6), 0.6)
        relief *= rng.uniform(0.03, 0.04) * 1.6 * TEXTURE_SCALE
        logits = np.stack([band_noise(rng, self.size, 16.0) for _ in range(STATIC_GROUPS)]) * 2.0
        share = np.exp(logits - logits.max(0))
        share /= share.sum(0)
        for g in range(STATIC_GROUPS):
            groups[g] = groups[g] + relief * (0.5 * share[g] + (0.5 if g == 0 else 0.0))
        onsets[0] = min(onsets[0], 16.0)
        return np.stack(groups).astype(np.float32), onsets

    def _pore_density_map(self) -> np.ndarray:
        """Pores are densest on the nose and cheeks, sparser on the forehead and around the mouth."""
        u, v = self.anatomy.uv_grid()
        L = self.anatomy.landmarks_uv
        dens = np.full(u.shape, 0.10, np.float32)
        for c, r, extra in (
            (L[30], 0.04, 0.25),
            (0.5 * (L[31] + L[2]), 0.06, 0.14),
            (0.5 * (L[35] + L[14]), 0.06, 0.14),
        ):
            dens += extra * np.exp(-((u - c[0]) ** 2 + (v - c[1]) ** 2) / (2 * r**2))
        return dens

    def _texture_amplitude_map(self) -> np.ndarray:
        """Scanned skin is rougher on the nose and cheeks, hairy (rough) on the brows, smoother on the eyelids."""
        u, v = self.anatomy.uv_grid()
        L = self.anatomy.landmarks_uv
        amp = np.ones(u.shape, np.float32)

        def near(points, r):
            d2 = np.min([(u - p[0]) ** 2 + (v - p[1]) ** 2 for p in points], axis=0)
            return np.exp(-d2 / (2 * r**2))

        amp += 0.35 * near([L[30], L[31], L[35]], 0.03)  # nose
        amp -= 0.45 * near(L[36:48], 0.012)  # eyelids
        return amp.astype(np.float32)

    def _langer_angles(self) -> np.ndarray:
        """(H, W) direction (radians, map frame) of skin's fine lines: horizontal on the forehead and neck, radial
        around the eyes and the mouth, along the nasolabial fold on the cheeks (averaged as doubled angles)."""
        u, v = self.anatomy.uv_grid()
        L = self.anatomy.landmarks_uv
        c2, s2 = np.full(u.shape, 0.3, np.float32), np.zeros(u.shape, np.float32)  # weak horizontal default

        def add(weight, angle):
            nonlocal c2, s2
            c2 = c2 + weight * np.cos(2 * angle)
            s2 = s2 + weight * np.sin(2 * angle)

        for centre, r in ((L[36:42].mean(0), 0.06), (L[42:48].mean(0), 0.06), (L[48:60].mean(0), 0.09)):
            d2 = (u - centre[0]) ** 2 + (v - centre[1]) ** 2
            add(np.exp(-d2 / (2 * r**2)), np.arctan2(v - centre[1], u - centre[0]))
        for wing, corner in ((31, 48), (35, 54)):
            mid = 0.5 * (L[wing] + L[corner])
            d2 = (u - mid[0]) ** 2 + (v - mid[1]) ** 2
            ang = np.arctan2(L[corner, 1] - L[wing, 1], L[corner, 0] - L[wing, 0])
            add(1.2 * np.exp(-d2 / (2 * 0.05**2)), np.full(u.shape, ang))
        add(1.5 * np.clip((v - L[17:27, 1].max()) / 0.03, 0, 1), np.zeros(u.shape))  # forehead
        add(1.5 * np.clip((L[8, 1] - v) / 0.05, 0, 1), np.zeros(u.shape))  # neck
        return (0.5 * np.arctan2(s2, c2)).astype(np.float32)

    def _brows(self) -> np.ndarray:
        """(H, W) where eyebrow hair roughens a scan: a band along each brow, thinning towards its tail."""
        u, v = self.anatomy.uv_grid()
        L = self.anatomy.landmarks_uv
        out = np.zeros(u.shape, np.float32)
        for brow in (L[17:22], L[22:27]):
            pts = np.concatenate(
                [fam.bezier(brow[i], 0.5 * (brow[i] + brow[i + 1]), brow[i + 1], 6) for i in range(4)]
            ) + [0, -0.006]
            d2 = np.min([(u - p[0]) ** 2 + (v - p[1]) ** 2 for p in pts], axis=0)
            out = np.maximum(out, np.exp(-d2 / (2 * 0.009**2)))
        return out

    def _moles(self, rng) -> np.ndarray:
        n = rng.poisson(0.8)
        inside = np.argwhere(self.anatomy.face_mask > 0.95)
        if n == 0 or len(inside) == 0:
            return np.zeros((self.size, self.size), np.float32)
        pick = inside[rng.integers(len(inside), size=n)]
        centres = (pick[:, ::-1] + 0.5) / self.size
        return bumps(self.size, centres, rng.uniform(0.9, 2.2, n), rng.uniform(0.08, 0.25, n))

    def _guide(self, rng, pore, moles) -> np.ndarray:
        """A pigment-like texture (freckles, moles, blotches, a faint trace of the pores) standing in for
        FaceScape's texture maps. It is not a copy of the displacement: alignment on it is as hard as on a photo."""
        blotch = band_noise(rng, self.size, 6.0) * 0.08 + band_noise(rng, self.size, 2.0) * 0.05
        blotch += band_noise(rng, self.size, 1.0) * 0.025  # pigment speckle, independent of the relief
        freckles = np.clip(band_noise(rng, self.size, 0.9) - 1.6, 0, None) * rng.uniform(0.05, 0.25)
        g = 0.6 + blotch - freckles - 0.8 * np.clip(moles, 0, None) + 0.3 * ndimage.gaussian_filter(pore, 1.0)
        return np.clip(g, 0.0, 1.0).astype(np.float32)

    def capture_guide(self, ident: Identity, capture: int, guide: np.ndarray) -> np.ndarray:
        """One capture's guide image: the pigment seen through that capture's lighting and sensor noise."""
        rng = capture_rng(ident.seed, ident.index, capture, 0x6D1E)
        import cv2

        shade = 1.0 + 0.04 * cv2.resize(rng.standard_normal((6, 6)).astype(np.float32), guide.shape[::-1])
        return np.clip(guide * shade + 0.025 * rng.standard_normal(guide.shape), 0, 1).astype(np.float32)

    # --- rendering --------------------------------------------------------------------------------------------
    def family_depths(self, ident: Identity, code: np.ndarray, age: float) -> np.ndarray:
        """(F,) A_f: the depth multiplier of each family for an expression code and an age."""
        af = age_factor(age)
        act = activation_curve(self.drivers @ code)
        return (GLOBAL_GAIN * ident.gain * (act * (0.5 + 0.8 * af) + ident.persist * af**1.5)).astype(np.float32)

    def dynamic_map(self, ident: Identity, code: np.ndarray, age: float) -> np.ndarray:
        """(H, W) mm before scaling and high-pass: the wrinkle families at this code and age."""
        return np.tensordot(self.family_depths(ident, code, age), ident.layers, axes=1)

    def static_lines(self, ident: Identity, age: float) -> np.ndarray:
        """(H, W) mm before scaling and high-pass: the static fine lines at an age (onset groups ramping in)."""
        ramps = np.clip((age - ident.onsets) / 10.0, 0.0, 1.0) * (0.85 + 0.45 * age_factor(age))
        return np.tensordot(ramps.astype(np.float32), ident.static, axes=1)

    def texture(self, ident: Identity, age: float) -> np.ndarray:
        """(H, W) mm before scaling and high-pass: pores and fine relief at an age (deeper when old)."""
        return ident.pores * (1.0 + 0.3 * age_factor(age))

    def static_map(self, ident: Identity, age: float, capture: int | None = None) -> np.ndarray:
        """(H, W) mm before scaling and high-pass: static lines (onset groups), pores, texture and moles. A capture
        records the fine texture through its own sub-texel resampling."""
        lines = self.static_lines(ident, age)
        texture = self.texture(ident, age)
        if capture is not None:
            from .preprocess import warp

            shift = resample_shift(capture_rng(ident.seed, ident.index, capture, 0x5A3F), self.size)
            texture = warp(texture, shift)
            lines = warp(lines, shift * 0.5)
        return lines + texture + ident.moles

    def anatomy_map(self, ident: Identity, flow: np.ndarray) -> np.ndarray:
        """(H, W) mm before scaling: the identity's anatomy, shifted by an expression's skin motion `flow` (H, W, 2;
        `self.flow.flow(code)`) and deepened where the skin is compressed."""
        if not flow.any():
            return ident.anatomy
        from .preprocess import flow_magnitude, warp

        flow = flow * ANATOMY_SHIFT
        mag = flow_magnitude(flow)[..., None]
        flow = flow * np.minimum(1.0, ANATOMY_SHIFT_MAX_PX / np.maximum(mag, 1e-6))
        compress = np.clip(-self.flow.strain(flow) * 4.0, -0.5, 1.5)
        return warp(ident.anatomy, -flow) * (1.0 + 0.6 * compress)

    def capture_noise(self, ident: Identity, capture: int, age: float) -> np.ndarray:
        """(H, W) mm before scaling: what one capture records afresh (scanner noise), rougher with age."""
        rng = capture_rng(ident.seed, ident.index, capture)
        amp = CAPTURE_NOISE_MM * ident.roughness * (1.0 + 0.4 * age_factor(age))
        return scanner_noise(rng, self.size, self._periphery) * amp * self._texture_amp

    def render(
        self,
        ident: Identity,
        code,
        age: float | None = None,
        high_pass: bool = True,
        capture: int | None = None,
    ) -> np.ndarray:
        """(H, W) float32 mm: the identity's detail at an expression code (E,) and age (default: its own).

        `capture` None gives the expected map (no capture effects: the ground truth a model should predict); an
        integer renders one capture of it (the corpus uses the expression's index): its re-recorded fine texture
        and scanner noise.
        """
        code = np.asarray(code, np.float32)
        if code.shape != (len(self.names),):
            raise ShapeError(f"expression code must have {len(self.names)} entries, got shape {code.shape}")
        if not np.isfinite(code).all():
            raise ShapeError("expression code contains NaN or infinity")
        age = ident.age if age is None else float(age)
        if not np.isfinite(age) or not 0.0 <= age <= 120.0:
            raise ShapeError(f"age must be a number of years in [0, 120], got {age}")
        flow = self.flow.flow(code)
        static = self.static_map(ident, age, capture)
        if flow.any():  # compressed skin bunches its texture up, stretched skin smooths it
            squeeze = -self.flow.strain(flow) * TEXTURE_STRAIN + self.flow.shear(flow) * TEXTURE_SHEAR
            squeeze = np.clip(squeeze, -0.4, 0.8)
            static = static * (1.0 + squeeze)
        m = self.dynamic_map(ident, code, age) + static + self.anatomy_map(ident, flow)
        if capture is not None:
            m = m + self.capture_noise(ident, capture, age)
        m *= OUTPUT_SCALE
        if high_pass:
            m = highpass(m, self.anatomy.face_mask)
        return (m * self.anatomy.face_mask).astype(np.float32)

    def misalign(
        self, ident: Identity, key: int, amplitude_px: float, *images: np.ndarray
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """The images warped by one capture's misregistration (`key` seeds it; `capture.misregistration`): image(x)
        becomes image(x + flow(x)). Returns the warped images and the flow (H, W, 2) in texels."""
        from .preprocess import warp

        rng = capture_rng(ident.seed, ident.index, key, MISALIGN_TAG)
        flow = misregistration(rng, self.anatomy, amplitude_px)
        if len(images) > 1 and len({np.shape(im) for im in images}) == 1 and np.ndim(images[0]) == 2:
            # one pass over the stacked images: the same values as one at a time
            stacked = warp(np.ascontiguousarray(np.stack(images, -1), np.float32), flow)
            return [stacked[..., k] for k in range(len(images))], flow
        return [warp(im, flow) for im in images], flow

    def region_masks(self) -> dict[str, np.ndarray]:
        """(H, W) bool per family: where its furrows can lie (the union over many identities, dilated)."""
        return _region_masks(self)


def _region_masks(gen: DetailGenerator, samples: int = 24) -> dict[str, np.ndarray]:
    acc = {f: np.zeros((gen.size, gen.size), np.float32) for f in gen.family_names}
    for i in range(samples):
        rng = np.random.default_rng(np.random.SeedSequence([12345, i]))
        for f in gen.family_names:
            layer = draw_furrows(gen.size, fam.family_furrows(rng, gen.anatomy, f))
            if fam.kind(f) == "chin":
                layer = layer - gen._chin
            if fam.kind(f) == "forehead":
                layer = layer * gen._side[f[-1]]
            acc[f] += np.abs(layer)
    return {f: ndimage.binary_dilation(a > 0.02 * a.max(), iterations=2) for f, a in acc.items()}
