"""Displacement-map file I/O: round trips, FaceScape's formula, orientation (also as Blender sees it), bad input."""

from __future__ import annotations

import json
import logging
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from sdvae_addon.detail import mapio
from sdvae_addon.detail.mapio import read_map, validate_map, write_exr, write_png16
from sdvae_addon.errors import InputFileError, ShapeError

SCALE = 0.914
STEP_MM = SCALE / 32768  # one 16-bit quantisation step
# float32 rounding of a read-back value (half an ulp at 1 mm), added to quantisation tolerances
F32_MM = 6e-8


def _exr(path: Path, channels: dict) -> None:
    # A fresh header every time: OpenEXR.File fills the dict it is given (dataWindow), and a reused dict
    # silently crops the next image to the previous one's size.
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(str(path))


def _map(h=24, w=40, seed=0, sd=0.1):
    return (np.random.default_rng(seed).standard_normal((h, w)) * sd).astype(np.float32)


def _marked(h=6, w=5):
    """A map whose row 0 (v = 0, the bottom) alone is non-zero, with distinct values per column."""
    m = np.zeros((h, w), np.float32)
    m[0] = 0.1 * (np.arange(w) + 1)
    return m


def _raw_png16(path: Path, px_top_first: np.ndarray) -> None:
    """A 16-bit PNG written from the spec (big-endian samples, filter 0), independent of Pillow.

    px_top_first: (H, W) greyscale or (H, W, 3) RGB uint16, first row = top.
    """
    h, w = px_top_first.shape[:2]
    colour_type = 0 if px_top_first.ndim == 2 else 2
    rows = b"".join(b"\x00" + px_top_first[r].astype(">u2").tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 16, colour_type, 0, 0, 0)
    body = chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body)


# ---- EXR ---------------------------------------------------------------------------------------------------------


def test_exr_round_trip_is_bit_exact(tmp_path):
    m = _map(seed=1)
    m[0, 0], m[1, 1], m[2, 2] = 1e3, -7.5, 1e-40  # large, negative, subnormal
    for channels in ("Y", "RGBA"):
        p = write_exr(tmp_path / f"m_{channels}.exr", m, channels=channels)
        back = read_map(p)
        assert back.dtype == np.float32 and back.shape == m.shape
        assert np.array_equal(back.view(np.uint32), m.view(np.uint32))


def test_exr_file_layout_and_orientation(tmp_path):
    m = _marked()
    write_exr(tmp_path / "o.exr", m)
    f = OpenEXR.File(str(tmp_path / "o.exr"), separate_channels=True)
    assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
    chans = f.channels()
    assert list(chans) == ["Y"]
    y = chans["Y"].pixels
    assert y.dtype == np.float32 and y.shape == (6, 5)
    assert np.array_equal(y[-1], m[0])  # v = 0 is the file's LAST row
    assert not y[:-1].any()


def test_exr_channel_choice(tmp_path):
    a, b, c = _map(4, 3, 1), _map(4, 3, 2), _map(4, 3, 3)
    cases = {
        "rgb": ({"R": a, "G": b, "B": c, "A": np.full_like(a, 0.5)}, (a.astype(np.float64) + b + c) / 3),
        "yr": ({"Y": a, "R": b}, a),
        "r": ({"R": a, "A": np.ones_like(a)}, a),
        "z": ({"Z": a}, a),
        "half": ({"Y": a.astype(np.float16)}, a.astype(np.float16)),
    }
    for name, (chans, want) in cases.items():
        _exr(tmp_path / f"{name}.exr", chans)
        got = read_map(tmp_path / f"{name}.exr")
        np.testing.assert_array_equal(got, np.asarray(want, np.float32)[::-1], err_msg=name)
    _exr(tmp_path / "uv.exr", {"U": a, "V": b})
    with pytest.raises(InputFileError, match=r"channels \['U', 'V'\]; expected 'Y'"):
        read_map(tmp_path / "uv.exr")


def test_exr_with_nan_and_inf_raises_with_count(tmp_path):
    m = _map(8, 8)
    m[1, 2] = m[3, 3] = np.nan
    m[5, 5] = np.inf
    _exr(tmp_path / "nan.exr", {"Y": m})
    with pytest.raises(ShapeError, match=r"3 non-finite pixel\(s\) \(2 NaN, 1 infinite\) of 64"):
        read_map(tmp_path / "nan.exr")
    with pytest.raises(ShapeError, match="non-finite"):
        write_exr(tmp_path / "out.exr", m)
    assert not (tmp_path / "out.exr").exists()


def test_corrupt_and_truncated_exr(tmp_path):
    (tmp_path / "junk.exr").write_bytes(b"not an exr" * 10)
    with pytest.raises(InputFileError, match="cannot read EXR .*junk.exr"):
        read_map(tmp_path / "junk.exr")
    write_exr(tmp_path / "ok.exr", _map(32, 32))
    (tmp_path / "cut.exr").write_bytes((tmp_path / "ok.exr").read_bytes()[:-40])
    with pytest.raises(InputFileError, match="truncated/corrupt"):
        read_map(tmp_path / "cut.exr")


# ---- 16-bit PNG ----------------------------------------------------------------------------------------------------


def test_png16_round_trip_within_half_step_and_exact_on_codes(tmp_path):
    m = _map(seed=3, sd=0.2)
    assert write_png16(tmp_path / "m.png", m) == 0
    back = read_map(tmp_path / "m.png")
    assert back.dtype == np.float32 and back.shape == m.shape
    err = np.abs(back.astype(np.float64) - m)
    assert err.max() <= STEP_MM / 2 + F32_MM
    assert err.max() > STEP_MM / 4  # really quantised, not stored as float
    # Values on the code grid come back exactly, and re-encoding them reproduces the same bytes.
    codes = np.random.default_rng(4).integers(0, 65536, m.shape)
    exact = ((codes - 32768) / 32768 * SCALE).astype(np.float32)
    write_png16(tmp_path / "e.png", exact)
    assert np.array_equal(read_map(tmp_path / "e.png"), exact)
    px = np.asarray(Image.open(tmp_path / "e.png"))
    assert np.array_equal(px, codes[::-1])


def test_png16_file_is_16bit_grey_bottom_row_last_with_sidecar(tmp_path):
    m = _marked()
    write_png16(tmp_path / "o.png", m)
    head = (tmp_path / "o.png").read_bytes()[:26]
    assert (head[24], head[25]) == (16, 0)  # bit depth 16, colour type 0 (greyscale)
    px = np.asarray(Image.open(tmp_path / "o.png"))
    assert px.dtype == np.uint16 and px.shape == (6, 5)
    assert np.array_equal(px[-1], np.rint(m[0] / SCALE * 32768 + 32768))  # v = 0 is the LAST row
    assert (px[:-1] == 32768).all()
    side = json.loads((tmp_path / "o.png.json").read_text())
    assert side == {"scale_mm": SCALE, "zero": 32768, "convention": "FaceScape"}
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_facescape_formula_on_known_codes(tmp_path):
    # A FaceScape-style file written from the PNG spec (no sidecar): 0.914 mm, 32768 = 0, top row first.
    top_first = np.array([[0, 1, 16384, 32767], [32768, 32769, 49152, 65535]], np.uint16)
    _raw_png16(tmp_path / "fs.png", top_first)
    got = read_map(tmp_path / "fs.png")
    want_bottom_first = np.array(
        [
            [0.0, SCALE / 32768, SCALE / 2, SCALE * 32767 / 32768],
            [-SCALE, -SCALE * 32767 / 32768, -SCALE / 2, -SCALE / 32768],
        ]
    )
    np.testing.assert_allclose(got, want_bottom_first, rtol=0, atol=1e-7)
    assert got[0, 0] == 0.0
    assert got[0, 3] == pytest.approx(0.91397, abs=5e-6)
    assert got[1, 0] == np.float32(-0.914)
    # The same pixels written by Pillow read the same; a user scale applies without a sidecar.
    Image.fromarray(top_first).save(tmp_path / "pil.png")
    assert np.array_equal(read_map(tmp_path / "pil.png"), got)
    np.testing.assert_allclose(read_map(tmp_path / "pil.png", scale_mm=2.0), got / SCALE * 2.0, rtol=1e-6)


def test_png16_clipping_count_and_warning(tmp_path, caplog):
    m = np.zeros((4, 4), np.float32)
    m[0, 0], m[1, 1], m[2, 2] = 2.0, -5.0, SCALE  # +scale itself rounds to 65536: clipped
    m[3, 3] = -SCALE  # exactly code 0: kept
    with caplog.at_level(logging.WARNING, logger="sdvae_addon.detail.mapio"):
        assert write_png16(tmp_path / "c.png", m) == 3
    assert "3 of 16 pixels" in caplog.text
    back = read_map(tmp_path / "c.png")
    assert back[0, 0] == back[2, 2] == np.float32(SCALE * 32767 / 32768) and back[1, 1] == np.float32(-SCALE)
    assert back[3, 3] == np.float32(-SCALE)


def test_png16_scale_sidecar_and_precedence(tmp_path, caplog):
    m = _map(seed=5, sd=0.5)
    assert write_png16(tmp_path / "s.png", m, scale_mm=2.5) == 0
    assert json.loads((tmp_path / "s.png.json").read_text())["scale_mm"] == 2.5
    assert np.abs(read_map(tmp_path / "s.png") - m).max() <= 2.5 / 32768 / 2 + F32_MM
    with caplog.at_level(logging.WARNING, logger="sdvae_addon.detail.mapio"):
        np.testing.assert_array_equal(read_map(tmp_path / "s.png", scale_mm=1.0), read_map(tmp_path / "s.png"))
    assert "overrides scale_mm=1" in caplog.text
    # Rewriting without a sidecar removes the stale one, so the default 0.914 applies again.
    write_png16(tmp_path / "s.png", m * 0.1, sidecar=False)
    assert not (tmp_path / "s.png.json").exists()
    assert np.abs(read_map(tmp_path / "s.png") - m * 0.1).max() <= STEP_MM / 2 + F32_MM
    (tmp_path / "s.png.json").write_text("{not json")
    with pytest.raises(InputFileError, match="cannot read the sidecar"):
        read_map(tmp_path / "s.png")
    (tmp_path / "s.png.json").write_text(json.dumps({"scale_mm": -1, "zero": 32768}))
    with pytest.raises(InputFileError, match="expected .*'scale_mm': <positive mm>"):
        read_map(tmp_path / "s.png")
    (tmp_path / "s.png.json").write_text(json.dumps({"scale_mm": 1.0, "zero": 0}))
    with pytest.raises(InputFileError, match="fix or delete it"):
        read_map(tmp_path / "s.png")


# ---- 8-bit images, bad input ---------------------------------------------------------------------------------------


def test_8bit_images_need_a_scale(tmp_path):
    px = np.array([[0, 64, 128, 255]], np.uint8)
    Image.fromarray(px).save(tmp_path / "g8.png")
    Image.fromarray(np.repeat(px[..., None], 3, axis=2)).save(tmp_path / "g8.jpg", quality=100)
    for name in ("g8.png", "g8.jpg"):
        with pytest.raises(InputFileError, match="8-bit images have no metric scale.*pass scale_mm"):
            read_map(tmp_path / name)
    np.testing.assert_allclose(read_map(tmp_path / "g8.png", scale_mm=1.0), [[-1.0, -0.5, 0.0, 127 / 128]], atol=0)
    rgb = np.array([[[0, 128, 254]]], np.uint8)  # colour: the mean of R, G, B (as Blender's Displace does)
    Image.fromarray(rgb).save(tmp_path / "c8.png")
    np.testing.assert_allclose(read_map(tmp_path / "c8.png", scale_mm=1.28), [[(382 / 3 - 128) / 100]], rtol=1e-6)
    assert read_map(tmp_path / "g8.jpg", scale_mm=1.0).shape == (1, 4)


def test_bad_files(tmp_path):
    with pytest.raises(InputFileError, match="missing.exr does not exist"):
        read_map(tmp_path / "missing.exr")
    (tmp_path / "d.png").mkdir()
    with pytest.raises(InputFileError, match="is a folder"):
        read_map(tmp_path / "d.png")
    (tmp_path / "m.tif").write_bytes(b"II*\x00")
    with pytest.raises(InputFileError, match=r"unsupported displacement-map file type '.tif'"):
        read_map(tmp_path / "m.tif")
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    with pytest.raises(InputFileError, match="cannot read image .*junk.png.*corrupt"):
        read_map(tmp_path / "junk.png")
    write_png16(tmp_path / "ok.png", _map(64, 64, sd=0.3))
    (tmp_path / "cut.png").write_bytes((tmp_path / "ok.png").read_bytes()[:300])
    with pytest.raises(InputFileError, match="cannot read image .*cut.png"):
        read_map(tmp_path / "cut.png")
    _raw_png16(tmp_path / "rgb16.png", np.full((2, 2, 3), 32768, np.uint16))
    with pytest.raises(InputFileError, match="16-bit colour PNG \\(colour type 2\\).*16-bit greyscale"):
        read_map(tmp_path / "rgb16.png")
    Image.fromarray(np.zeros((2, 2), np.uint8)).convert("P").save(tmp_path / "pal.png")
    with pytest.raises(InputFileError, match="mode 'P'"):
        read_map(tmp_path / "pal.png", scale_mm=1.0)
    with pytest.raises(ShapeError, match="size 64x64 \\(HxW\\), expected 32x32"):
        read_map(tmp_path / "ok.png", size=32)
    assert read_map(tmp_path / "ok.png", size=(64, 64)).shape == (64, 64)
    with pytest.raises(ShapeError, match="scale_mm must be a positive"):
        read_map(tmp_path / "ok.png", scale_mm=0)


def test_bad_arguments_to_writers(tmp_path):
    with pytest.raises(InputFileError, match="write_exr writes .exr files"):
        write_exr(tmp_path / "m.png", _map())
    with pytest.raises(InputFileError, match="write_png16 writes .png files"):
        write_png16(tmp_path / "m.exr", _map())
    with pytest.raises(InputFileError, match="folder .*nowhere does not exist"):
        write_exr(tmp_path / "nowhere" / "m.exr", _map())
    with pytest.raises(ShapeError, match="scale_mm must be a positive.*got nan"):
        write_png16(tmp_path / "m.png", _map(), scale_mm=float("nan"))
    with pytest.raises(ShapeError, match="channels must be 'Y' or 'RGBA'"):
        write_exr(tmp_path / "m.exr", _map(), channels="RGB")
    assert sorted(os.listdir(tmp_path)) == []  # nothing half-written


def test_validate_map():
    m = validate_map(np.arange(6, dtype=np.float64).reshape(2, 3), size=(2, 3))
    assert m.dtype == np.float32 and m.flags.c_contiguous
    with pytest.raises(ShapeError, match=r"2-D \(H, W\) array in mm, got shape \(2, 3, 4\)"):
        validate_map(np.zeros((2, 3, 4)))
    with pytest.raises(ShapeError, match=r"empty \(shape \(0, 5\)\)"):
        validate_map(np.zeros((0, 5)))
    with pytest.raises(ShapeError, match="size 2x3 \\(HxW\\), expected 3x3"):
        validate_map(np.zeros((2, 3)), size=3)
    with pytest.raises(ShapeError, match=r"1 non-finite pixel\(s\) \(1 NaN, 0 infinite\)"):
        validate_map(np.array([[0.0, np.nan]]))
    with pytest.raises(ShapeError, match="1 infinite"):
        validate_map(np.array([[1e300, 0.0]]))  # overflows float32
    with pytest.raises(ShapeError, match="real numbers"):
        validate_map(np.array([["a"]]))


def test_core_module_imports_without_bpy():
    code = "import sys; sys.modules['bpy'] = None; import sdvae_addon.detail.mapio"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


# ---- Blender ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bpy(tmp_path_factory):
    if "bpy" not in sys.modules:
        os.environ["BLENDER_USER_RESOURCES"] = str(tmp_path_factory.mktemp("blender_user"))
    return pytest.importorskip("bpy")


def _blender_pixels(bpy, path: Path, non_color: bool = True) -> np.ndarray:
    img = bpy.data.images.load(str(path))
    try:
        if non_color:
            img.colorspace_settings.name = "Non-Color"
        w, h = img.size
        buf = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(buf)
        return buf.reshape(h, w, 4)
    finally:
        bpy.data.images.remove(img)


def test_blender_loads_exr_with_row0_at_v0(tmp_path, bpy):
    m = _map(6, 5, seed=7, sd=0.3)
    m[0] = _marked()[0]
    for channels in ("Y", "RGBA"):
        p = write_exr(tmp_path / f"b_{channels}.exr", m, channels=channels)
        for non_color in (True, False):  # single-channel Y loads as exact grey in either colourspace
            px = _blender_pixels(bpy, p, non_color)
            assert np.array_equal(px[0, :, 0], m[0])
            for c in range(3):
                assert np.array_equal(px[..., c], m), (channels, non_color, c)
            assert (px[..., 3] == 1).all()


def test_blender_loads_png16_with_row0_at_v0(tmp_path, bpy):
    m = _map(6, 5, seed=8, sd=0.3)
    m[0] = _marked()[0]
    write_png16(tmp_path / "b.png", m)
    ours = read_map(tmp_path / "b.png")
    px = _blender_pixels(bpy, tmp_path / "b.png")
    value = px[..., 0].astype(np.float64)  # Blender: px / 65535 (to ~3e-8)
    codes = np.rint(value * 65535)
    assert np.abs(value * 65535 - codes).max() < 1e-2
    mm = ((codes - 32768) / 32768 * SCALE).astype(np.float32)
    assert np.array_equal(mm[0], ours[0]) and np.array_equal(mm, ours)
    assert np.abs(mm[0] - m[0]).max() <= STEP_MM / 2 + F32_MM
    # The Displace modifier's (value - mid_level) * strength gives mm directly.
    mid, strength_mm = mapio.png16_blender_displace(SCALE)
    np.testing.assert_allclose((value - mid) * strength_mm, ours, rtol=0, atol=1e-6)
    # Left in its default sRGB colourspace, Blender bends the values: Non-Color is required.
    srgb = _blender_pixels(bpy, tmp_path / "b.png", non_color=False)[..., 0].astype(np.float64)
    assert np.abs(srgb - value).max() > 0.05
