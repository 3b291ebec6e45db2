"""Performance files: Live Link Face CSV, plain CSV and JSON read into expression tracks of the ICT face model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sdvae_addon.animation.performance import (
    Performance,
    arkit_to_model_name,
    read_coefficients,
    read_live_link_csv,
    read_performance,
)
from sdvae_addon.errors import InputFileError

NAMES = tuple(
    """browDown_L browDown_R browInnerUp_L browInnerUp_R browOuterUp_L browOuterUp_R cheekPuff_L cheekPuff_R
    cheekSquint_L cheekSquint_R eyeBlink_L eyeBlink_R eyeLookDown_L eyeLookDown_R eyeLookIn_L eyeLookIn_R
    eyeLookOut_L eyeLookOut_R eyeLookUp_L eyeLookUp_R eyeSquint_L eyeSquint_R eyeWide_L eyeWide_R jawForward
    jawLeft jawOpen jawRight mouthClose mouthDimple_L mouthDimple_R mouthFrown_L mouthFrown_R mouthFunnel mouthLeft
    mouthLowerDown_L mouthLowerDown_R mouthPress_L mouthPress_R mouthPucker mouthRight mouthRollLower mouthRollUpper
    mouthShrugLower mouthShrugUpper mouthSmile_L mouthSmile_R mouthStretch_L mouthStretch_R mouthUpperUp_L
    mouthUpperUp_R noseSneer_L noseSneer_R""".split()
)

# Live Link Face's column order (ARKit mode): 52 blendshapes, then head and eye rotations.
ARKIT = """EyeBlinkLeft EyeLookDownLeft EyeLookInLeft EyeLookOutLeft EyeLookUpLeft EyeSquintLeft EyeWideLeft
EyeBlinkRight EyeLookDownRight EyeLookInRight EyeLookOutRight EyeLookUpRight EyeSquintRight EyeWideRight
JawForward JawRight JawLeft JawOpen MouthClose MouthFunnel MouthPucker MouthRight MouthLeft MouthSmileLeft
MouthSmileRight MouthFrownLeft MouthFrownRight MouthDimpleLeft MouthDimpleRight MouthStretchLeft MouthStretchRight
MouthRollLower MouthRollUpper MouthShrugLower MouthShrugUpper MouthPressLeft MouthPressRight MouthLowerDownLeft
MouthLowerDownRight MouthUpperUpLeft MouthUpperUpRight BrowDownLeft BrowDownRight BrowInnerUp BrowOuterUpLeft
BrowOuterUpRight CheekPuff CheekSquintLeft CheekSquintRight NoseSneerLeft NoseSneerRight TongueOut""".split()
ROTATIONS = "HeadYaw HeadPitch HeadRoll LeftEyeYaw LeftEyePitch LeftEyeRoll RightEyeYaw RightEyePitch RightEyeRoll"
COLUMNS = ARKIT + ROTATIONS.split()


def cell(row: int, col: str) -> float:
    """A value unique to each (row, column), so a column mixed up with another fails the assertions."""
    return round(0.1 * row + 0.001 * COLUMNS.index(col), 4)


def live_link_text(timecodes: list[str], newline: str = "\n") -> str:
    lines = [",".join(["Timecode", "BlendShapeCount", *COLUMNS])]
    for r, tc in enumerate(timecodes):
        lines.append(",".join([tc, "61", *(f"{cell(r, c):.4f}" for c in COLUMNS)]))
    return newline.join(lines) + newline


TIMECODES_60 = ["10:24:33:57.000", "10:24:33:58.500", "10:24:33:59.000", "10:24:34:00.000"]


@pytest.fixture
def live_link(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(live_link_text(TIMECODES_60))
    return path


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text)
    return path


# --- names ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("EyeBlinkLeft", ["eyeBlink_L"]),
        ("MouthSmileRight", ["mouthSmile_R"]),
        ("MouthLowerDownLeft", ["mouthLowerDown_L"]),
        ("JawOpen", ["jawOpen"]),
        ("JawLeft", ["jawLeft"]),  # "Left" is part of the name, not a side
        ("MouthRight", ["mouthRight"]),
        ("CheekPuff", ["cheekPuff_L", "cheekPuff_R"]),
        ("BrowInnerUp", ["browInnerUp_L", "browInnerUp_R"]),
        ("eyeBlink_L", ["eyeBlink_L"]),
        ("eyeBlinkLeft", ["eyeBlink_L"]),
        (" noseSneerRight ", ["noseSneer_R"]),
        ("TongueOut", []),
        ("HeadYaw", []),
        ("LeftEyeYaw", []),
        ("", []),
    ],
)
def test_arkit_to_model_name(source, expected):
    assert arkit_to_model_name(source, NAMES) == expected


def test_unsplit_model_name_maps_to_itself():
    assert arkit_to_model_name("CheekPuff", ("cheekPuff", "jawOpen")) == ["cheekPuff"]
    assert arkit_to_model_name("EyeBlinkLeft", ("eyeBlinkLeft",)) == ["eyeBlinkLeft"]


def test_every_arkit_blendshape_but_tongue_reaches_the_ict_model():
    targets = [t for a in ARKIT for t in arkit_to_model_name(a, NAMES)]
    assert sorted(targets) == sorted(NAMES)  # 51 columns -> 53 expressions, each once


# --- Live Link Face -------------------------------------------------------------------------------------------


def test_live_link_mapping_times_and_fps(live_link):
    perf = read_live_link_csv(live_link, NAMES)
    assert perf.names == NAMES
    assert perf.fps == 60.0
    assert perf.source == str(live_link)
    np.testing.assert_allclose(perf.times_s, [0.0, 1.5 / 60, 2 / 60, 3 / 60], atol=1e-9)
    assert perf.values.dtype == np.float32 and perf.values.shape == (4, 53)
    col = {n: perf.values[:, i] for i, n in enumerate(perf.names)}
    for arkit, model in [("EyeBlinkLeft", "eyeBlink_L"), ("MouthSmileRight", "mouthSmile_R"), ("JawLeft", "jawLeft")]:
        np.testing.assert_allclose(col[model], [cell(r, arkit) for r in range(4)], atol=1e-6)
    for side in ("cheekPuff_L", "cheekPuff_R"):
        np.testing.assert_allclose(col[side], [cell(r, "CheekPuff") for r in range(4)], atol=1e-6)
    np.testing.assert_allclose(col["browInnerUp_R"], [cell(r, "BrowInnerUp") for r in range(4)], atol=1e-6)
    assert perf.ignored == ("TongueOut", *ROTATIONS.split())


def test_keyframes_at_scene_rate(live_link):
    perf = read_live_link_csv(live_link, NAMES)
    frames, values = perf.keyframes(24.0)
    np.testing.assert_allclose(frames, [1.0, 1.6, 1.8, 2.2], atol=1e-9)
    assert values is perf.values
    frames, _ = perf.keyframes(30.0, start_frame=101)
    np.testing.assert_allclose(frames, [101.0, 101.75, 102.0, 102.5], atol=1e-9)
    with pytest.raises(ValueError, match="scene_fps"):
        perf.keyframes(0.0)


def test_performance_arrays_are_read_only(live_link):
    perf = read_live_link_csv(live_link, NAMES)
    with pytest.raises(ValueError):
        perf.values[0, 0] = 1.0


def test_sub_frame_fraction_and_given_fps(tmp_path):
    path = write(tmp_path, "a.csv", live_link_text(["10:24:33:12.345", "10:24:34:00.000"]))
    perf = read_live_link_csv(path, NAMES, fps=60)
    np.testing.assert_allclose(perf.times_s, [0.0, 1.0 - 12.345 / 60], atol=1e-9)
    assert perf.fps == 60.0


def test_inferred_fps_rounds_up_to_a_standard_rate(tmp_path):
    # Frames up to 27 seen: at least 28 fps, so 30; at 30 the last row is 1 s + 2/30 after the first.
    path = write(tmp_path, "a.csv", live_link_text(["01:00:00:26", "01:00:00:27", "01:00:01:00"]))
    perf = read_live_link_csv(path, NAMES)
    assert perf.fps == 30.0
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 30, 4 / 30], atol=1e-9)


def test_rows_are_sorted_by_time(tmp_path):
    path = write(tmp_path, "a.csv", live_link_text(["10:00:00:02", "10:00:00:00", "10:00:00:01"]))
    perf = read_live_link_csv(path, NAMES, fps=60)
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 60, 2 / 60], atol=1e-9)
    blink = perf.values[:, perf.names.index("eyeBlink_L")]
    np.testing.assert_allclose(blink, [cell(1, "EyeBlinkLeft"), cell(2, "EyeBlinkLeft"), cell(0, "EyeBlinkLeft")])


def test_midnight_crossing(tmp_path):
    tcs = ["23:59:59:58", "23:59:59:59", "00:00:00:00", "00:00:00:01"]
    perf = read_live_link_csv(write(tmp_path, "a.csv", live_link_text(tcs)), NAMES)
    assert perf.fps == 60.0
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 60, 2 / 60, 3 / 60], atol=1e-9)
    blink = perf.values[:, perf.names.index("eyeBlink_L")]
    np.testing.assert_allclose(blink, [cell(r, "EyeBlinkLeft") for r in range(4)], atol=1e-6)


def test_crlf_bom_and_blank_lines(tmp_path):
    text = live_link_text(TIMECODES_60, newline="\r\n").replace("\r\n10:24:33:59", "\r\n\r\n  \r\n10:24:33:59")
    path = tmp_path / "win.csv"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    perf = read_live_link_csv(path, NAMES)
    np.testing.assert_allclose(perf.times_s, [0.0, 1.5 / 60, 2 / 60, 3 / 60], atol=1e-9)
    np.testing.assert_allclose(
        perf.values[:, perf.names.index("eyeBlink_L")], [cell(r, "EyeBlinkLeft") for r in range(4)]
    )
    assert perf.ignored[-1] == "RightEyeRoll"


def test_live_link_errors(tmp_path):
    with pytest.raises(InputFileError, match=r"not found: .*nope\.csv; check the path"):
        read_live_link_csv(tmp_path / "nope.csv", NAMES)
    with pytest.raises(InputFileError, match="no Timecode column"):
        read_live_link_csv(write(tmp_path, "a.csv", "Time,EyeBlinkLeft\n0,0.5\n"), NAMES)
    bad = live_link_text(["10:24:33:01", "10:24:33"])
    with pytest.raises(InputFileError, match=r"row 3: timecode '10:24:33' is malformed; expected HH:MM:SS:FF\.fff"):
        read_live_link_csv(write(tmp_path, "b.csv", bad), NAMES)
    bad = live_link_text(["10:24:33:01", "10:24:33:02"]).replace(",61,0.1000,", ",61,abc,")
    with pytest.raises(InputFileError, match=r"row 3, column 'EyeBlinkLeft': 'abc' is not a number"):
        read_live_link_csv(write(tmp_path, "c.csv", bad), NAMES)
    bad = live_link_text(["10:24:33:01"]).replace(",61,0.0000,", ",61,nan,")
    with pytest.raises(InputFileError, match=r"row 2, column 'EyeBlinkLeft': nan is not a finite number"):
        read_live_link_csv(write(tmp_path, "d.csv", bad), NAMES)
    with pytest.raises(InputFileError, match="no column maps to an expression.*TongueOut, HeadYaw"):
        read_live_link_csv(
            write(tmp_path, "e.csv", "Timecode,BlendShapeCount,TongueOut,HeadYaw\n10:00:00:01,2,0,0\n"), NAMES
        )
    with pytest.raises(InputFileError, match="frame 59 is not below the given rate 30 fps"):
        read_live_link_csv(write(tmp_path, "f.csv", live_link_text(TIMECODES_60)), NAMES, fps=30)
    with pytest.raises(InputFileError, match="row 2 has 3 fields but the header has 4"):
        read_live_link_csv(
            write(tmp_path, "g.csv", "Timecode,BlendShapeCount,JawOpen,HeadYaw\n10:00:00:01,2,0\n"), NAMES
        )


# --- plain CSV and JSON ---------------------------------------------------------------------------------------


def test_plain_csv_frames(tmp_path):
    path = write(
        tmp_path,
        "c.csv",
        "frame,eyeBlink_L,EyeBlinkRight,CheekPuff,foo\n10,0.1,0.2,1.5,9\n13,0.4,0.5,-0.5,9\n11,0.7,0.8,0.9,9\n",
    )
    perf = read_coefficients(path, NAMES)
    assert perf.names == ("cheekPuff_L", "cheekPuff_R", "eyeBlink_L", "eyeBlink_R")
    assert perf.ignored == ("foo",)
    assert perf.fps == 30.0
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 30, 3 / 30], atol=1e-9)
    expected = [[1.5, 1.5, 0.1, 0.2], [0.9, 0.9, 0.7, 0.8], [-0.5, -0.5, 0.4, 0.5]]  # not clamped
    np.testing.assert_allclose(perf.values, expected, atol=1e-6)
    perf = read_coefficients(path, NAMES, fps=24)
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 24, 3 / 24], atol=1e-9)
    frames, _ = perf.keyframes(24.0, start_frame=10)
    np.testing.assert_allclose(frames, [10.0, 11.0, 13.0], atol=1e-9)


def test_plain_csv_seconds(tmp_path):
    path = write(tmp_path, "t.csv", "time,jawOpen,MouthLeft\n0.5,0.1,0.2\n0.6,0.3,0.4\n0.7,0.5,0.6\n")
    perf = read_coefficients(path, NAMES)
    assert perf.names == ("jawOpen", "mouthLeft")
    np.testing.assert_allclose(perf.times_s, [0.0, 0.1, 0.2], atol=1e-9)
    assert perf.fps == pytest.approx(10.0)
    np.testing.assert_allclose(perf.values[:, 1], [0.2, 0.4, 0.6], atol=1e-6)


def test_plain_csv_errors(tmp_path):
    with pytest.raises(InputFileError, match="first column is 'when'; expected 'frame'"):
        read_coefficients(write(tmp_path, "a.csv", "when,jawOpen\n1,0.5\n"), NAMES)
    with pytest.raises(InputFileError, match=r"row 3, column 'jawOpen': inf is not a finite number"):
        read_coefficients(write(tmp_path, "b.csv", "frame,jawOpen\n1,0.5\n2,inf\n"), NAMES)
    with pytest.raises(InputFileError, match="'eyeBlink_L' and 'EyeBlinkLeft' both give expression 'eyeBlink_L'"):
        read_coefficients(write(tmp_path, "c.csv", "frame,eyeBlink_L,EyeBlinkLeft\n1,0,0\n"), NAMES)
    with pytest.raises(InputFileError, match="header but no data rows"):
        read_coefficients(write(tmp_path, "d.csv", "frame,jawOpen\n"), NAMES)
    with pytest.raises(InputFileError, match="unsupported coefficient file type '.txt'"):
        read_coefficients(write(tmp_path, "e.txt", "frame,jawOpen\n1,0\n"), NAMES)
    with pytest.raises(InputFileError, match="Live Link Face CSV"):
        read_coefficients(write(tmp_path, "f.csv", live_link_text(TIMECODES_60)), NAMES)


def test_json_table_form(tmp_path):
    data = {
        "fps": 24,
        "names": ["EyeBlinkLeft", "jawOpen", "HeadYaw"],
        "frames": [1, 3, 2],
        "values": [[0.1, 0.2, 5], [0.5, 0.6, 5], [0.3, 0.4, 5]],
    }
    path = write(tmp_path, "p.json", json.dumps(data))
    perf = read_coefficients(path, NAMES)
    assert perf.names == ("eyeBlink_L", "jawOpen") and perf.ignored == ("HeadYaw",)
    assert perf.fps == 24.0
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 24, 2 / 24], atol=1e-9)
    np.testing.assert_allclose(perf.values, [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]], atol=1e-6)
    assert read_coefficients(path, NAMES, fps=48).times_s[2] == pytest.approx(2 / 48)


def test_json_records_form(tmp_path):
    frames = [{"frame": 1, "eyeBlink_L": 0.5, "CheekPuff": 0.25}, {"frame": 2, "eyeBlink_L": 0.75, "CheekPuff": 1.0}]
    perf = read_coefficients(write(tmp_path, "p.json", json.dumps({"frames": frames})), NAMES)
    assert perf.names == ("cheekPuff_L", "cheekPuff_R", "eyeBlink_L")
    assert perf.fps == 30.0
    np.testing.assert_allclose(perf.times_s, [0.0, 1 / 30], atol=1e-9)
    np.testing.assert_allclose(perf.values, [[0.25, 0.25, 0.5], [1.0, 1.0, 0.75]], atol=1e-6)


def test_json_errors(tmp_path):
    with pytest.raises(InputFileError, match="not valid JSON"):
        read_coefficients(write(tmp_path, "a.json", "{"), NAMES)
    with pytest.raises(InputFileError, match='non-empty "frames" list'):
        read_coefficients(write(tmp_path, "b.json", '{"fps": 30}'), NAMES)
    with pytest.raises(InputFileError, match=r'"values" must hold one row per frame \(2 frames\), got 1'):
        read_coefficients(write(tmp_path, "c.json", '{"names": ["jawOpen"], "frames": [1, 2], "values": [[0]]}'), NAMES)
    with pytest.raises(InputFileError, match=r"frames\[1\] lacks jawOpen"):
        read_coefficients(write(tmp_path, "d.json", '{"frames": [{"frame": 1, "jawOpen": 0}, {"frame": 2}]}'), NAMES)
    with pytest.raises(InputFileError, match=r"frames\[0\] 'jawOpen' is 'x'; expected a number"):
        read_coefficients(write(tmp_path, "e.json", '{"frames": [{"frame": 1, "jawOpen": "x"}]}'), NAMES)
    with pytest.raises(InputFileError, match="'jawOpen' is nan; expected a finite number"):
        read_coefficients(write(tmp_path, "f.json", '{"frames": [{"frame": 1, "jawOpen": NaN}]}'), NAMES)
    with pytest.raises(InputFileError, match='"fps" must be a positive number'):
        read_coefficients(write(tmp_path, "g.json", '{"fps": 0, "frames": [{"frame": 1, "jawOpen": 0}]}'), NAMES)


def test_read_performance_dispatch(tmp_path, live_link):
    assert read_performance(live_link, NAMES).fps == 60.0
    plain = read_performance(write(tmp_path, "c.csv", "frame,jawOpen\n1,0.5\n3,0.25\n"), NAMES, fps=24)
    np.testing.assert_allclose(plain.times_s, [0.0, 2 / 24])
    as_json = read_performance(write(tmp_path, "p.txt", '{"frames": [{"frame": 5, "jawOpen": 0.5}]}'), NAMES)
    assert isinstance(as_json, Performance) and as_json.names == ("jawOpen",) and as_json.times_s.tolist() == [0.0]
