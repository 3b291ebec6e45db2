"""The FaceScape TU-model dpmap reader on tiny synthetic 16-bit PNGs written in FaceScape's format (no real data)."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from sdvae_addon.corpus.expressions import EXPRESSION_NAMES, FACESCAPE_EXPRESSIONS
from sdvae_addon.corpus.facescape import (
    FACESCAPE_FILE_NAMES,
    iter_facescape,
    load_facescape_map,
    read_info_list,
    scan_facescape,
)
from sdvae_addon.errors import InputFileError, ShapeError

SCALE_MM = 0.914
ZERO = 32768


def px_to_mm(px):
    return (np.asarray(px, np.float64) - ZERO) / ZERO * SCALE_MM


def write_png(path, file_px):
    """Write `file_px` (rows as stored: the top row, v = 1, first) as a PNG; uint16 gives FaceScape's format."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), file_px)
    return path


def code_names() -> tuple[str, ...]:
    """The blendshape names the expression table uses (ICT-FaceKit names, `_LR` expanded)."""
    names = set()
    for _, spec in FACESCAPE_EXPRESSIONS:
        for key in spec:
            names.update([key[:-3] + "_L", key[:-3] + "_R"] if key.endswith("_LR") else [key])
    return tuple(sorted(names))


def ramp_px(n=64, offset=0):
    """(n, n) uint16 file pixels: 32768 + offset + 100*col + 7*row_in_file (distinct everywhere)."""
    rows, cols = np.mgrid[0:n, 0:n]
    return (ZERO + offset + 100 * cols + 7 * rows).astype(np.uint16)


# --- one map -------------------------------------------------------------------------------------------------------


def test_conversion_and_orientation(tmp_path):
    px = ramp_px(64)
    px[0] = 40000  # the FILE's top row (v = 1) is the LAST in-memory row
    m = load_facescape_map(write_png(tmp_path / "1_neutral.png", px), size=64)
    assert m.shape == (64, 64) and m.dtype == np.float32
    np.testing.assert_allclose(m[-1], (40000 - 32768) / 32768 * 0.914, rtol=0, atol=1e-6)
    np.testing.assert_allclose(m, px_to_mm(px[::-1]), rtol=0, atol=1e-6)
    assert m[0, 5] == pytest.approx((ZERO + 500 + 7 * 63 - ZERO) / ZERO * SCALE_MM, abs=1e-6)  # row 0 = file bottom


@pytest.mark.parametrize(
    "crop, rows, cols",
    [
        ((0.0, 0.0, 0.5, 0.5), slice(0, 32), slice(0, 32)),  # low u, low v: the file's bottom-left quadrant
        ((0.5, 0.0, 1.0, 0.5), slice(0, 32), slice(32, 64)),
        ((0.0, 0.5, 0.5, 1.0), slice(32, 64), slice(0, 32)),  # high v: the file's top-left quadrant
    ],
)
def test_crop_selects_the_uv_quadrant(tmp_path, crop, rows, cols):
    px = ramp_px(64)
    m = load_facescape_map(write_png(tmp_path / "2_smile.png", px), size=32, crop=crop)
    np.testing.assert_allclose(m, px_to_mm(px[::-1])[rows, cols], rtol=0, atol=1e-6)


def test_crop_of_file_quadrant_by_constant_values(tmp_path):
    px = np.full((64, 64), ZERO, np.uint16)
    px[32:, :32] = 36000  # file bottom-left = low v, low u
    m = load_facescape_map(write_png(tmp_path / "1.png", px), size=8, crop=(0, 0, 0.5, 0.5))
    np.testing.assert_allclose(m, (36000 - ZERO) / ZERO * SCALE_MM, atol=1e-6)


def test_resize_averages_areas(tmp_path):
    blocks = (np.indices((32, 32)).sum(0) % 2).repeat(2, 0).repeat(2, 1)  # 64x64 checkerboard of 2x2 blocks
    px = np.rint(np.where(blocks == 1, 0.5, -0.5) / SCALE_MM * ZERO + ZERO).astype(np.uint16)
    m = load_facescape_map(write_png(tmp_path / "1.png", px), size=16)
    assert m.shape == (16, 16)
    assert np.abs(m).max() < 1e-4  # each 4x4 output cell averages 2 blocks of +0.5 and 2 of -0.5 mm

    noise = np.random.default_rng(0).integers(20000, 45000, size=(64, 64)).astype(np.uint16)  # bilinear != mean
    m = load_facescape_map(write_png(tmp_path / "2.png", noise), size=16)
    naive = np.empty((16, 16))
    full = px_to_mm(noise[::-1])
    for r in range(16):
        for c in range(16):
            naive[r, c] = full[4 * r : 4 * r + 4, 4 * c : 4 * c + 4].mean()
    np.testing.assert_allclose(m, naive, rtol=0, atol=1e-5)


# --- the info list -------------------------------------------------------------------------------------------------


def test_info_list_without_header(tmp_path):
    p = tmp_path / "info_list_v1.txt"
    p.write_text("# FaceScape subjects\n1 m 24\n\n2 f 31.5  # a comment\n10 m 60\n")
    assert read_info_list(p) == {1: 24.0, 2: 31.5, 10: 60.0}


def test_info_list_with_header_any_column_order(tmp_path, caplog):
    p = tmp_path / "info.txt"
    p.write_text("Gender AGE ID\nm 24 1\nf - 2\nf 45 3\nm 50\n")  # '-': no age; the last line lacks its id column
    with pytest.raises(InputFileError, match="subject id"):
        read_info_list(p)
    p.write_text("Gender AGE ID\nm 24 1\nf - 2\nf 45 3\n")
    with caplog.at_level(logging.WARNING):
        assert read_info_list(p) == {1: 24.0, 3: 45.0}
    assert "subject 2 has age '-'" in caplog.text
    with pytest.raises(InputFileError, match="subject 2 has age '-'"):
        read_info_list(p, strict=True)


def test_info_list_errors(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        read_info_list(tmp_path / "nope.txt")
    p = tmp_path / "info.txt"
    p.write_text("id gender years\n1 m 24\n")
    with pytest.raises(InputFileError, match="no column named 'age'"):
        read_info_list(p)
    p.write_text("1 m 24\n1 m 25\n")
    with pytest.raises(InputFileError, match="listed twice"):
        read_info_list(p)
    p.write_text("1 m\n2 f nan\n")
    with pytest.raises(InputFileError, match="no subject with a usable age"):
        read_info_list(p)


# --- the data set --------------------------------------------------------------------------------------------------


def expression_value(k: int) -> int:
    return ZERO + 300 * k  # each expression map is a constant: k = 1..20


def make_root(tmp_path, n=16):
    """Subjects 1 (all 20 maps), 2 (3 maps, odd names and junk) and 10 (neutral only), plus non-subject folders."""
    root = tmp_path / "facescape"
    for k, name in enumerate(FACESCAPE_FILE_NAMES, start=1):
        write_png(root / "1" / "dpmap" / f"{k}_{name}.png", np.full((n, n), expression_value(k), np.uint16))
    for fname, k in (("01_Neutral.png", 1), ("2-smile_v2.PNG", 2), ("18_eyes_closed.png", 18)):
        write_png(root / "2" / "dpmap" / fname, np.full((n, n), expression_value(k) + 1, np.uint16))
    (root / "2" / "dpmap" / "notes.txt").write_text("not a map")
    write_png(root / "2" / "dpmap" / "preview.png", np.zeros((4, 4), np.uint16))  # no leading index: ignored
    write_png(root / "10" / "dpmap" / "1_neutral.png", np.full((n, n), ZERO, np.uint16))
    (root / "models").mkdir()
    (root / "3").mkdir()  # a subject folder without dpmap/: skipped with a warning
    info = tmp_path / "info_list_v1.txt"
    info.write_text("1 m 24\n2 f 37\n10 m 61\n")
    return root, info


def test_scan_sorts_by_subject_then_expression(tmp_path, caplog):
    root, _ = make_root(tmp_path)
    with caplog.at_level(logging.WARNING):
        maps = scan_facescape(root)
    assert [m.subject for m in maps] == [1] * 20 + [2] * 3 + [10]  # integer order: 10 after 2
    assert [m.expression_index for m in maps[:20]] == list(range(20))
    s2 = [m for m in maps if m.subject == 2]
    assert [(m.expression_index, m.expression_name, m.path.name) for m in s2] == [
        (0, "neutral", "01_Neutral.png"),
        (1, "smile", "2-smile_v2.PNG"),
        (17, "eyes_closed", "18_eyes_closed.png"),
    ]
    assert "subject 3 has no dpmap/" in caplog.text and "preview.png" in caplog.text
    assert "subject 2 lacks 17 of 20" in caplog.text


def test_iter_facescape_maps_ages_codes(tmp_path):
    root, info = make_root(tmp_path)
    names = code_names()
    subjects = list(iter_facescape(root, info, names, size=8))
    assert [s.subject for s in subjects] == [1, 2, 10]
    assert [s.age for s in subjects] == [24.0, 37.0, 61.0]
    s1, s2, s10 = subjects
    assert s1.maps_mm.shape == (20, 8, 8) and s1.maps_mm.dtype == np.float32
    np.testing.assert_allclose(s1.maps_mm[:, 3, 3], px_to_mm([expression_value(k) for k in range(1, 21)]), atol=1e-6)
    assert s1.missing == () and s1.codes.shape == (20, len(names))
    np.testing.assert_array_equal(s2.expression_indices, [0, 1, 17])
    assert s2.missing == tuple(n for i, n in enumerate(EXPRESSION_NAMES) if i not in (0, 1, 17))
    np.testing.assert_allclose(s2.maps_mm[1], px_to_mm(expression_value(2) + 1), atol=1e-6)
    assert np.all(s2.codes[0] == 0)  # neutral
    assert s2.codes[1, names.index("mouthSmile_L")] > 0 and s2.codes[1, names.index("jawOpen")] == 0
    assert s2.codes[2, names.index("eyeBlink_R")] == 1.0
    assert s10.maps_mm.shape == (1, 8, 8) and np.all(s10.codes == 0)


def test_iter_facescape_ages_as_mapping_and_missing_age(tmp_path, caplog):
    root, _ = make_root(tmp_path)
    with pytest.raises(InputFileError, match=r"have no age in the given ages: 2, 10"):
        iter_facescape(root, {1: 24.0}, code_names(), size=8)  # raised on the call, before any map is read
    with caplog.at_level(logging.WARNING):
        subjects = list(iter_facescape(root, {1: 24.0}, code_names(), size=8, skip_missing_age=True))
    assert [s.subject for s in subjects] == [1]
    assert "leaving out 2" in caplog.text


# --- errors --------------------------------------------------------------------------------------------------------


def test_folder_errors(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        scan_facescape(tmp_path / "missing")
    (tmp_path / "empty" / "models").mkdir(parents=True)
    with pytest.raises(InputFileError, match="no subject folders"):
        scan_facescape(tmp_path / "empty")
    write_png(tmp_path / "one" / "dpmap" / "1_neutral.png", np.full((4, 4), ZERO, np.uint16))
    with pytest.raises(InputFileError, match="one subject's folder: pass its parent"):
        scan_facescape(tmp_path / "one")
    (tmp_path / "bare" / "5" / "dpmap").mkdir(parents=True)
    with pytest.raises(InputFileError, match="no displacement maps"):
        scan_facescape(tmp_path / "bare")
    write_png(tmp_path / "dup" / "4" / "dpmap" / "2_smile.png", np.full((4, 4), ZERO, np.uint16))
    write_png(tmp_path / "dup" / "4" / "dpmap" / "02_smile_copy.png", np.full((4, 4), ZERO, np.uint16))
    with pytest.raises(InputFileError, match="two maps for expression 2"):
        scan_facescape(tmp_path / "dup")


def test_non_16bit_grey_png_is_refused(tmp_path):
    p8 = write_png(tmp_path / "1_neutral.png", np.full((8, 8), 128, np.uint8))
    with pytest.raises(InputFileError, match="8-bit greyscale PNG, but FaceScape displacement maps are 16-bit"):
        load_facescape_map(p8, size=4)
    p16c = write_png(tmp_path / "2_smile.png", np.full((8, 8, 3), ZERO, np.uint16))
    with pytest.raises(InputFileError, match="16-bit RGB PNG"):
        load_facescape_map(p16c, size=4)


def test_truncated_or_corrupt_png(tmp_path):
    p = write_png(tmp_path / "1_neutral.png", ramp_px(64))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])  # header intact, pixel data cut off
    with pytest.raises(InputFileError, match="corrupt"):
        load_facescape_map(p, size=16)
    p.write_bytes(data[:12])
    with pytest.raises(InputFileError, match="not a PNG or is truncated/corrupt"):
        load_facescape_map(p, size=16)
    p.write_bytes(b"GIF89a" + bytes(40))
    with pytest.raises(InputFileError, match="not a PNG"):
        load_facescape_map(p, size=16)
    with pytest.raises(InputFileError, match="does not exist"):
        load_facescape_map(tmp_path / "20_brow_lower.png")


@pytest.mark.parametrize(
    "crop",
    [(0, 0, 1), (0.5, 0, 0.5, 1), (0, 0.6, 1, 0.4), (-0.1, 0, 1, 1), (0, 0, 1, 1.2), (0, 0, float("nan"), 1), "abcd"],
)
def test_bad_crop_box(tmp_path, crop):
    p = write_png(tmp_path / "1.png", np.full((8, 8), ZERO, np.uint16))
    with pytest.raises(ShapeError, match="bad crop box"):
        load_facescape_map(p, size=4, crop=crop)
    with pytest.raises(ShapeError, match="bad crop box"):
        iter_facescape(tmp_path / "anywhere", {}, code_names(), crop=crop)  # checked before the folders


def test_bad_size(tmp_path):
    p = write_png(tmp_path / "1.png", np.full((8, 8), ZERO, np.uint16))
    for size in (0, -3, 2.5, True):
        with pytest.raises(ShapeError, match="size must be a positive integer"):
            load_facescape_map(p, size=size)


def test_file_names_match_the_expression_table():
    assert len(FACESCAPE_FILE_NAMES) == len(EXPRESSION_NAMES) == 20
    differ = [(a, b) for a, b in zip(FACESCAPE_FILE_NAMES, EXPRESSION_NAMES, strict=True) if a != b]
    assert differ == [("eye_closed", "eyes_closed")]


def test_import_facescape_into_a_corpus(tmp_path):
    """FaceScape -> the corpus format: the same storage, split and Dataset as the synthetic corpus."""
    from sdvae_addon.corpus.facescape_import import import_facescape
    from sdvae_addon.corpus.store import Corpus

    rng = np.random.default_rng(0)
    root = tmp_path / "tu"
    for subject in (3, 7):
        base = rng.normal(0, 0.1, (64, 64))
        for k in (1, 2, 19):
            px = np.clip(ZERO + (base + rng.normal(0, 0.01, base.shape)) / SCALE_MM * ZERO, 0, 65535)
            write_png(root / str(subject) / "dpmap" / f"{k}_{FACESCAPE_FILE_NAMES[k - 1]}.png", px.astype(np.uint16))
    info = tmp_path / "info_list_v1.txt"
    info.write_text("3 m 25\n7 f 61\n")
    report = import_facescape(root, info, tmp_path / "corpus", code_names(), size=32)
    assert (report.subjects, report.maps, report.skipped_expressions) == (2, 6, 34)
    corpus = Corpus(tmp_path / "corpus")
    assert len(corpus) == 6 and corpus.size == 32 and corpus.meta["uv_layout"] == "facescape"
    assert sorted(set(corpus.identity.tolist())) == [3, 7]
    np.testing.assert_allclose(sorted(set(corpus.age.tolist())), [25.0, 61.0])
    assert sorted(set(corpus.expression.tolist())) == [0, 1, 18]
    m = corpus.map(0)
    assert abs(float(m.mean())) < 0.01 and 0.03 < float(m.std()) < 0.15  # high-passed relief, in mm
