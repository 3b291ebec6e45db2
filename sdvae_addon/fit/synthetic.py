"""Synthetic face scans with ground truth, for tests and `eval-fit scan`: the face model at random identity and
expression, displaced by a generator detail map of an identity never used in training, subdivided, in a random
pose and unit, with scanner noise, holes and decimation."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..corpus.expressions import expression_table
from ..detail.compose import compose_detail
from ..detail.subdivide import subdivide
from .align import UNITS_PER_CM, Similarity
from .mesh import Scan, clean_scan, vertex_normals

HELD_OUT_SEED = 9_001  # generator seed of the evaluation's identities (training corpora use seed 0)
HOLES = ("cheek", "chin", "forehead", "half")
SCAN_PARTS = ("face", "head_and_neck", "eyeball_left", "eyeball_right")
HALF_SCAN_EYE = "eyeball_left"  # the subject's left: the side a "half" hole removes (+x in the model's frame)


@dataclasses.dataclass(frozen=True, eq=False)
class SyntheticScan:
    scan: Scan
    landmarks: np.ndarray  # (68, 3) true landmarks, scan space
    identity: np.ndarray  # (I,) face-model coefficients
    expression: np.ndarray  # (E,)
    similarity: Similarity  # model cm -> scan units
    units: str
    map_mm: np.ndarray  # (H, W) the true detail map
    missing: np.ndarray  # (H, W) bool: texels of the face whose surface the hole removed
    person: object  # corpus.generator.Identity of the detail
    age_years: float
    noise_mm: float
    hole: str | None
    base_cm: np.ndarray  # (V, 3) the true coarse face vertices, model cm (before the similarity)


def random_rotation(rng, max_deg: float) -> np.ndarray:
    """A rotation about a random axis by up to max_deg degrees."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(-max_deg, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def hole_mask_uv(uv: np.ndarray, hole: str | None, landmarks_uv: np.ndarray) -> np.ndarray:
    """(N,) bool: UVs (N, 2) inside a hole region (a disk over the subject's left cheek, the chin or the forehead,
    or the subject's left half of the face)."""
    if hole is None:
        return np.zeros(len(uv), bool)
    lm = landmarks_uv
    if hole == "half":
        return uv[:, 0] > lm[27:31, 0].mean() + 0.02
    centre, radius = {
        "cheek": (0.5 * (lm[13] + lm[54]) + [0.02, 0.02], 0.09),
        "chin": (0.5 * (lm[8] + lm[57]) + [0.0, -0.01], 0.07),
        "forehead": (lm[[19, 24]].mean(0) + [0.0, 0.09], 0.09),
    }[hole]
    return np.linalg.norm(uv - centre, axis=1) < radius


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation: vertices in one grid cell merge to their mean (faces that collapse drop)."""
    key = np.floor(vertices / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    counts = np.bincount(inv)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inv, vertices)
    merged /= counts[:, None]
    f = inv[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return merged, f[np.sort(first)]


def make_synthetic_scan(
    model,
    generator,
    seed: int,
    *,
    levels: int = 2,
    hole: str | None = None,
    noise_mm: float | None = None,
    decimate_mm: float | None = None,
    units: str | None = None,
    max_rotation_deg: float = 35.0,
    identity_sigma: float = 0.7,
    person_index: int | None = None,
    person_seed: int = HELD_OUT_SEED,
) -> SyntheticScan:
    """A scan with known truth; everything not given is drawn from `seed`. The detail is generator person
    `person_index` of generator seed `person_seed` (default: the evaluation's held-out seed)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CA9]))
    names = model.expression_names
    identity = np.clip(rng.normal(0, identity_sigma, model.num_identities), -2.5, 2.5).astype(np.float32)
    table = expression_table(names)
    expression = (table[rng.integers(1, len(table))] * rng.uniform(0.4, 0.9)).astype(np.float32)
    person = generator.identity(person_seed, int(rng.integers(0, 10_000) if person_index is None else person_index))
    age = float(rng.uniform(20, 66))
    map_mm = generator.render(person, expression, age=age)
    verts = np.asarray(model.vertices(identity, expression), np.float64)
    sub = subdivide(model.topology, model.num_vertices, levels) if levels else None
    dense = compose_detail(verts.astype(np.float32), model.topology, map_mm, model.skin_mask(), subdivision=sub)
    topo = dense.topology
    dv = np.asarray(dense.vertices_cm, np.float64)
    # Keep the polygons of the scanned parts (subdivided polygons are grouped by coarse polygon).
    sizes = model.topology.polygon_sizes.astype(np.int64)
    first = model.topology.corner_verts[model.topology.poly_offsets[:-1]]
    per = np.where(sizes == 4, 4**levels, sizes * 4 ** max(levels - 1, 0)) if levels else np.ones_like(sizes)

    def of_parts(*parts) -> np.ndarray:  # (dense polygons,) bool: those of the named parts
        coarse = np.zeros(len(sizes), bool)
        for part in parts:
            lo, hi = model.parts[part]
            coarse |= (first >= lo) & (first <= hi)
        return np.repeat(coarse, per)

    keep = of_parts(*SCAN_PARTS)
    # The eyeballs have UV layouts of their own: a hole is cut by the skin's UVs, and a half scan loses the
    # hidden side's eyeball whole (a scanner that does not see that half of the face does not see that eye).
    eyes = of_parts("eyeball_left", "eyeball_right")
    if hole == "half":
        keep &= ~of_parts(HALF_SCAN_EYE)
    skin = _triangles(topo, np.flatnonzero(keep & ~eyes))
    eye_tris = _triangles(topo, np.flatnonzero(keep & eyes))
    uv = topo.vertex_uvs(len(dv))
    lm_uv = uv[model.landmark_vertices]
    in_tile = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv <= 1).all(1)
    gone = hole_mask_uv(np.nan_to_num(uv), hole, lm_uv) & in_tile
    tris = np.concatenate([skin[~gone[skin].all(axis=1)], eye_tris])
    sigma = float(rng.uniform(0.02, 0.05)) if noise_mm is None else float(noise_mm)
    n = vertex_normals(dv, tris)
    dv = dv + n * rng.normal(0, sigma / 10.0, (len(dv), 1))  # cm
    lm_cm = dv[model.landmark_vertices]
    if decimate_mm:
        dv, tris = cluster_decimate(dv, tris, decimate_mm / 10.0)
    unit = units or str(rng.choice(list(UNITS_PER_CM)))
    s = UNITS_PER_CM[unit]
    rot = random_rotation(rng, max_rotation_deg)
    sim = Similarity(s, rot, rng.uniform(-30, 30, 3) * s)
    scan = clean_scan(sim.apply(dv), tris, name=f"synthetic-{seed}")
    size = map_mm.shape[0]
    c = (np.arange(size) + 0.5) / size
    gu, gv = np.meshgrid(c, c)
    missing = hole_mask_uv(np.stack([gu.ravel(), gv.ravel()], 1), hole, lm_uv).reshape(size, size)
    return SyntheticScan(scan, sim.apply(lm_cm), identity, expression, sim, unit, map_mm, missing, person, age,
                         sigma, hole, verts)  # fmt: skip


def _triangles(topo, polys: np.ndarray) -> np.ndarray:
    off = topo.poly_offsets
    cv = topo.corner_verts.astype(np.int64)
    sizes = np.diff(off)[polys]
    out = []
    for n in np.unique(sizes):
        p = polys[sizes == n]
        for k in range(1, n - 1):
            out.append(np.stack([cv[off[p]], cv[off[p] + k], cv[off[p] + k + 1]], axis=1))
    return np.concatenate(out)
