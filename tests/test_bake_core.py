"""Normal maps, texel sizes and baking to files: exact normals of ramps, orientation, round trips, names, errors."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from PIL import Image

from sdvae_addon.detail.bake import bake_map, bake_sequence, frame_stem, write_normal_png
from sdvae_addon.detail.mapio import read_map
from sdvae_addon.detail.normalmap import tangent_normal_map, texel_size_mm
from sdvae_addon.errors import InputFileError, SdvaeError, ShapeError
from sdvae_addon.facemodel.base import FaceModel, FaceTopology

STEP_MM = 0.914 / 32768  # one 16-bit PNG step at FaceScape's scale
F32_MM = 6e-8


class _FlatModel(FaceModel):
    """A tiny face model whose `vertices` is its neutral shape (for exact texel sizes)."""

    def vertices(self, identity=None, expression=None):
        return self.neutral_cm


def _flat_model(verts_cm, polys, uvs, skin=None) -> _FlatModel:
    corners = np.concatenate(polys).astype(np.int32)
    offsets = np.cumsum([0] + [len(p) for p in polys]).astype(np.int32)
    topo = FaceTopology(corners, offsets, np.asarray(uvs, np.float32), corners.copy())
    n = len(verts_cm)
    skin = np.arange(n, dtype=np.int32) if skin is None else np.asarray(skin, np.int32)
    return _FlatModel(
        "flat", np.asarray(verts_cm, np.float32), topo, (), np.zeros(68, np.int32), skin, {"face": (0, n - 1)}
    )


def _decode(rgb01: np.ndarray) -> np.ndarray:
    return rgb01.astype(np.float64) * 2.0 - 1.0


def _bump(n=33, sigma=5.0, amp=2.0):
    j, i = np.mgrid[0:n, 0:n]
    c = n // 2
    return (amp * np.exp(-((i - c) ** 2 + (j - c) ** 2) / (2 * sigma**2))).astype(np.float32), c


# ---- tangent_normal_map


def test_ramp_along_u_gives_the_exact_constant_normal():
    tu, tv, a = 0.7, 1.9, 0.5  # mm per texel along u and v; slope in mm of height per mm of skin
    h, w = 9, 12
    x_mm = np.arange(w) * tu
    ramp = np.broadcast_to(a * x_mm, (h, w)).astype(np.float32)
    texel = np.broadcast_to(np.array([tu, tv], np.float32), (h, w, 2))
    n = _decode(tangent_normal_map(ramp, texel))
    want = np.array([-a, 0.0, 1.0]) / np.sqrt(1 + a * a)  # rising towards +u tilts the normal towards -u
    np.testing.assert_allclose(n, np.broadcast_to(want, n.shape), atol=2e-6)
    assert n[..., 0].max() < -0.4  # sign and magnitude of x: -0.447


def test_ramp_along_v_uses_the_v_texel_size_and_rows_as_plus_v():
    tu, tv, b = 0.7, 1.9, -0.25
    h, w = 10, 7
    ramp = np.broadcast_to((b * np.arange(h) * tv)[:, None], (h, w)).astype(np.float32)  # row 0 = v 0
    n = _decode(tangent_normal_map(ramp, np.array([tu, tv])))
    want = np.array([0.0, -b, 1.0]) / np.sqrt(1 + b * b)
    np.testing.assert_allclose(n, np.broadcast_to(want, n.shape), atol=2e-6)


def test_flat_map_is_the_up_normal():
    out = tangent_normal_map(np.zeros((4, 5), np.float32), np.ones((4, 5, 2)))
    assert out.dtype == np.float32 and out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out, np.broadcast_to([0.5, 0.5, 1.0], out.shape))


def test_directx_flips_only_green():
    bump, _ = _bump()
    texel = np.full(bump.shape + (2,), 1.1)
    gl = tangent_normal_map(bump, texel, "OPENGL")
    dx = tangent_normal_map(bump, texel, "DIRECTX")
    np.testing.assert_array_equal(dx[..., [0, 2]], gl[..., [0, 2]])
    np.testing.assert_allclose(dx[..., 1], 1.0 - gl[..., 1], atol=1e-6)
    assert np.abs(gl[..., 1] - 0.5).max() > 0.1  # green is not trivially 0.5


def test_bump_normals_point_away_from_the_peak():
    bump, c = _bump()
    n = _decode(tangent_normal_map(bump, np.array([1.0, 1.0])))
    assert n[c, c - 4, 0] < -0.05 and n[c, c + 4, 0] > 0.05  # left of the peak: -u, right: +u
    assert n[c - 4, c, 1] < -0.05 and n[c + 4, c, 1] > 0.05  # below (lower v): -v, above: +v
    np.testing.assert_allclose(n[c, c], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)


def test_normal_map_border_uses_one_sided_differences():
    m = np.zeros((3, 4), np.float32)
    m[:, 0] = 1.0  # one-sided at column 0: dh/dx = (0 - 1) / 1 = -1 -> n_x = +1/sqrt(2)
    n = _decode(tangent_normal_map(m, np.array([1.0, 1.0])))
    np.testing.assert_allclose(n[:, 0, 0], 1 / np.sqrt(2), atol=1e-6)
    np.testing.assert_allclose(n[:, 1, 0], 0.5 / np.sqrt(1.25), atol=1e-6)  # central: (0 - 1) / 2


@pytest.mark.parametrize(
    "texel, convention",
    [
        (np.ones((4, 5, 2)), "OPENGL"),  # map is (5, 5)
        (np.ones((5, 5, 3)), "OPENGL"),
        (np.ones((5, 5, 2)), "opengl"),
        (np.ones((5, 5, 2)), "METAL"),
        (np.zeros((5, 5, 2)), "OPENGL"),
        (np.full((5, 5, 2), np.nan), "OPENGL"),
    ],
)
def test_normal_map_rejects_bad_texels_and_conventions(texel, convention):
    with pytest.raises(ShapeError):
        tangent_normal_map(np.zeros((5, 5), np.float32), texel, convention)


def test_normal_map_rejects_bad_maps():
    with pytest.raises(ShapeError):
        tangent_normal_map(np.zeros((5, 5, 1), np.float32), np.ones(2))
    bad = np.zeros((5, 5), np.float32)
    bad[2, 2] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        tangent_normal_map(bad, np.ones(2))


# ---- texel_size_mm


def test_texel_size_of_a_rectangle_is_exact_and_ignores_non_skin_polygons():
    # A 2 cm x 1 cm skin rectangle on u in [0, 0.5]; a 10x larger non-skin square on u in [0.5, 1] is ignored.
    verts = [[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [0, 0, 5], [10, 0, 5], [10, 10, 5], [0, 10, 5]]
    uvs = [[0, 0], [0.5, 0], [0.5, 1], [0, 1], [0.5, 0], [1, 0], [1, 1], [0.5, 1]]
    model = _flat_model(verts, [np.arange(4), np.arange(4, 8)], uvs, skin=np.arange(4))
    t = texel_size_mm(model, 8)
    assert t.shape == (8, 8, 2) and t.dtype == np.float32
    # dP/du = 20 mm / 0.5 = 40 mm per unit u -> 5 mm per texel; dP/dv = 10 mm per unit v -> 1.25 mm per texel.
    # The right half, not covered by skin, takes the nearest covered texel's value: the same.
    np.testing.assert_allclose(t[..., 0], 5.0, rtol=1e-6)
    np.testing.assert_allclose(t[..., 1], 1.25, rtol=1e-6)


def test_texel_size_of_a_sheared_triangle():
    # P = (10u + 10v, 20v, 0) mm: |dP/du| = 10 mm, |dP/dv| = sqrt(100 + 400) mm, per unit UV.
    model = _flat_model([[0, 0, 0], [1, 0, 0], [1, 2, 0]], [np.arange(3)], [[0, 0], [1, 0], [0, 1]])
    t = texel_size_mm(model, 4)
    np.testing.assert_allclose(t[..., 0], 10 / 4, rtol=1e-6)
    np.testing.assert_allclose(t[..., 1], np.sqrt(500) / 4, rtol=1e-6)


def test_texel_size_rejects_a_bad_size():
    model = _flat_model([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [np.arange(3)], [[0, 0], [1, 0], [0, 1]])
    for size in (0, -3, 2.5, True):
        with pytest.raises(ShapeError):
            texel_size_mm(model, size)


def test_texel_size_on_the_face_model(ict_model):
    from sdvae_addon.corpus.anatomy import uv_anatomy

    texel_size_mm(ict_model, 64)  # warm-up (imports)
    t0 = time.perf_counter()
    t = texel_size_mm(ict_model, 256)
    elapsed = time.perf_counter() - t0
    assert t.shape == (256, 256, 2) and t.dtype == np.float32
    assert np.isfinite(t).all() and (t > 0).all()
    skin = uv_anatomy(ict_model, 256).skin_mask
    med = np.median(t[skin], axis=0)
    assert ((0.8 < med) & (med < 1.5)).all(), med  # about 1.1 mm per texel at 256
    assert elapsed < 1.0, elapsed  # about 0.05 s
    # Halving the resolution doubles the texel size.
    t128 = texel_size_mm(ict_model, 128)
    np.testing.assert_allclose(np.median(t128[skin[::2, ::2]], 0), 2 * med, rtol=0.05)


def test_texel_size_follows_the_expression(ict_model):
    e = np.zeros(ict_model.num_expressions, np.float32)
    e[ict_model.expression_index("jawOpen")] = 1.0
    neutral = texel_size_mm(ict_model, 64)
    opened = texel_size_mm(ict_model, 64, expression=e)
    assert np.isfinite(opened).all()
    assert np.abs(opened - neutral).max() > 0.05


# ---- files


def _map(h=24, w=20, seed=0):
    rng = np.random.default_rng(seed)
    m = rng.standard_normal((h, w)) * 0.1
    m[:, : w // 2] += np.linspace(0, 0.3, h)[:, None]  # not symmetric in rows or columns
    return m.astype(np.float32)


def test_bake_map_round_trips(tmp_path):
    m = _map()
    texel = np.array([0.9, 1.2])
    out = bake_map(m, tmp_path / "sub" / "face.v2", texel_mm=texel)
    assert set(out) == {"exr", "png", "png_sidecar", "normal"}
    assert out["exr"].name == "face.v2.exr" and out["normal"].name == "face.v2_normal.png"
    assert all(p.is_file() for p in out.values())
    assert out["png_sidecar"].name == "face.v2.png.json"
    np.testing.assert_array_equal(read_map(out["exr"]), m)
    np.testing.assert_allclose(read_map(out["png"]), m, atol=STEP_MM / 2 + F32_MM)
    want = tangent_normal_map(m, texel)
    px = cv2.imread(str(out["normal"]), cv2.IMREAD_UNCHANGED)
    assert px.dtype == np.uint16 and px.shape == (24, 20, 3)
    back = px[::-1, :, ::-1].astype(np.float64) / 65535.0
    np.testing.assert_allclose(back, want, atol=1 / 65535)
    # The file is upright and RGB (not BGR) for other readers: its first row is v = 1.
    with Image.open(out["normal"]) as im:
        rgb = np.asarray(im.convert("RGB"), np.float64) / 255.0
    np.testing.assert_allclose(rgb[0], want[-1], atol=1 / 255 + 1 / 65535)  # Pillow truncates 16 -> 8 bits


def test_write_normal_png_8_bit_and_errors(tmp_path):
    n01 = tangent_normal_map(_map(), np.ones(2))
    p = write_normal_png(tmp_path / "n8.png", n01, bits=8)
    px = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert px.dtype == np.uint8
    np.testing.assert_allclose(px[::-1, :, ::-1] / 255.0, n01, atol=0.5 / 255 + 1e-7)
    with pytest.raises(ShapeError):
        write_normal_png(tmp_path / "x.png", n01, bits=12)
    with pytest.raises(ShapeError):
        write_normal_png(tmp_path / "x.png", n01[..., :2])
    with pytest.raises(ShapeError):
        write_normal_png(tmp_path / "x.png", n01 * 2 - 1)
    with pytest.raises(InputFileError):
        write_normal_png(tmp_path / "x.jpg", n01)
    (tmp_path / "d.png").mkdir()
    with pytest.raises(InputFileError):
        write_normal_png(tmp_path / "d.png", n01)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["d.png", "n8.png"]  # no stray temporary files


def test_bake_map_options_and_errors(tmp_path):
    m = _map()
    only_exr = bake_map(m, tmp_path / "a", png16=False, normal=None)
    assert list(only_exr) == ["exr"]
    dx = bake_map(m, tmp_path / "b", exr=False, png16=False, normal="DIRECTX", texel_mm=np.ones(2))
    gl = tangent_normal_map(m, np.ones(2))
    back = cv2.imread(str(dx["normal"]), cv2.IMREAD_UNCHANGED)[::-1, :, ::-1] / 65535.0
    np.testing.assert_allclose(back[..., 1], 1 - gl[..., 1], atol=1.5 / 65535)
    bad = m.copy()
    bad[3, 4] = np.inf
    with pytest.raises(ShapeError, match="non-finite"):
        bake_map(bad, tmp_path / "c", texel_mm=np.ones(2))
    with pytest.raises(ShapeError):
        bake_map(m, tmp_path / "c", normal="directx", texel_mm=np.ones(2))
    with pytest.raises(ShapeError):
        bake_map(m, tmp_path / "c", texel_mm=np.ones((3, 3, 2)))
    with pytest.raises(ShapeError, match="square"):
        bake_map(m, tmp_path / "c")  # 24x20: no texel sizes from the face model
    with pytest.raises(SdvaeError):
        bake_map(m, tmp_path / "c", exr=False, png16=False, normal=None)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputFileError, match="not a folder"):
        bake_map(m, tmp_path / "file" / "c", texel_mm=np.ones(2))
    assert not any(p.name.startswith("c") for p in tmp_path.iterdir())  # nothing written by the failures


def test_bake_map_default_texels_come_from_the_face_model(ict_model, tmp_path):
    m = np.zeros((32, 32), np.float32)
    m[10:20, 12:22] = 0.2
    out = bake_map(m, tmp_path / "f", exr=False, png16=False)
    want = tangent_normal_map(m, texel_size_mm(ict_model, 32))
    back = cv2.imread(str(out["normal"]), cv2.IMREAD_UNCHANGED)[::-1, :, ::-1] / 65535.0
    np.testing.assert_allclose(back, want, atol=1 / 65535)


def test_bake_sequence_names_and_order(tmp_path):
    frames = [(1, _map(seed=1)), (12, _map(seed=2)), (10000, _map(seed=3))]
    paths = bake_sequence(iter(frames), tmp_path / "seq", "face", texel_mm=np.ones(2))
    names = [p.name for p in paths]
    assert names == [
        f"face_{n}{ext}" for n in ("0001", "0012", "10000") for ext in (".exr", ".png", ".png.json", "_normal.png")
    ]
    assert all(p.parent == tmp_path / "seq" and p.is_file() for p in paths)
    np.testing.assert_array_equal(read_map(tmp_path / "seq" / "face_0012.exr"), frames[1][1])
    assert frame_stem(tmp_path, "x", 7).name == "x_0007"
    only = bake_sequence([(0, _map())], tmp_path / "seq2", "m", png16=False, normal=None)
    assert [p.name for p in only] == ["m_0000.exr"]


def test_bake_sequence_errors(tmp_path):
    m = _map()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputFileError, match="not a folder"):
        bake_sequence([(1, m)], tmp_path / "afile", "f", texel_mm=np.ones(2))
    for prefix in ("", "a/b", ".."):
        with pytest.raises(InputFileError):
            bake_sequence([(1, m)], tmp_path / "s", prefix, texel_mm=np.ones(2))
    for frames in ([(-1, m)], [(1.0, m)], [(True, m)], [(1, m), (1, m)], [m]):
        with pytest.raises(ShapeError):
            bake_sequence(frames, tmp_path / "s", "f", normal=None)
