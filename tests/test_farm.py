"""The farm export's bpy-free parts: frame ranges and chunks (against Open Job Description's iterator), the .blend
header check, the manifest, the output folder check, the CLI's two exports, and the job bundle."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sdvae_addon.errors import ExportError, InputFileError
from sdvae_addon.farm import blendfile, manifest, options
from sdvae_addon.farm.frames import FrameRange, chunks, parse_frames

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "farm" / "openjd" / "sdvae-export" / "template.yaml"


def test_parse_frames():
    assert parse_frames("1-48") == FrameRange(1, 48) and len(parse_frames("1-48")) == 48
    assert parse_frames("12") == FrameRange(12, 12)
    assert parse_frames("-5-3") == FrameRange(-5, 3) and list(parse_frames("-1-1")) == [-1, 0, 1]
    assert parse_frames(" 7 - 9 ").label == "0007-0009"
    with pytest.raises(ExportError, match="starts after it ends.*e.g. 5-10"):
        parse_frames("10-5")
    for bad in ("", "a-b", "1-", "1:48", "1-48:2", "1.5-3"):
        with pytest.raises(ExportError, match="not of the form A-B"):
            parse_frames(bad)
    with pytest.raises(ExportError, match="over 1000000"):
        parse_frames("1-2000000")


def _openjd_chunks(frames: str, size: int) -> list[str]:
    import yaml
    from openjd.model import StepParameterSpaceIterator, create_job, decode_job_template, preprocess_job_parameters

    t = decode_job_template(template=yaml.safe_load(TEMPLATE.read_text()), supported_extensions=["TASK_CHUNKING"])
    values = {"BlenderFile": "/farm/scene.blend", "Frames": frames, "ChunkSize": str(size), "SdvaeRoot": "/farm"}
    params = preprocess_job_parameters(
        job_template=t, job_parameter_values=values, job_template_dir=TEMPLATE.parent, current_working_dir=ROOT
    )
    job = create_job(job_template=t, job_parameter_values=params)
    return [ps["Frame"].value for ps in StepParameterSpaceIterator(space=job.steps[0].parameterSpace)]


@pytest.mark.parametrize("frames,size", [("1-48", 16), ("1-7", 3), ("1-6", 2), ("10-10", 4), ("-3-17", 5)])
def test_chunks_are_openjds(frames, size):
    """The bundle's CHUNK[INT] frame parameter lists exactly the core's chunks, each a valid --frames value."""
    pytest.importorskip("openjd.model")
    listed = _openjd_chunks(frames, size)
    ours = chunks(parse_frames(frames), size)
    assert [parse_frames(c) for c in listed] == ours
    assert sum(len(c) for c in ours) == len(parse_frames(frames)) and max(len(c) for c in ours) <= size
    if frames == "1-7":
        assert listed == ["1-3", "4-5", "6-7"]


def test_openjd_check_validates_the_bundle():
    pytest.importorskip("openjd.cli", reason="openjd-cli not installed")
    openjd = [sys.executable, "-m", "openjd"]  # also in .venv45, which sees .venv's packages
    out = subprocess.run([*openjd, "check", str(TEMPLATE)], capture_output=True, text=True)
    assert out.returncode == 0 and "passes validation" in out.stdout, out.stdout + out.stderr


def _legacy_header(version: str) -> bytes:
    return b"BLENDER-v" + version.encode() + b"REND" + bytes(20)


def test_blend_header(tmp_path):
    p = tmp_path / "a.blend"
    p.write_bytes(_legacy_header("405"))
    assert blendfile.read_header(p) == blendfile.BlendHeader("none", (4, 5))
    p.write_bytes(b"BLENDER17-01v0500" + bytes(20))
    assert blendfile.read_header(p) == blendfile.BlendHeader("none", (5, 0))
    p.write_bytes(blendfile.ZSTD_MAGIC + bytes(20))
    assert blendfile.read_header(p).compression == "zstd"
    p.write_bytes(b"PK\x03\x04 not a blend")
    with pytest.raises(InputFileError, match=r"not a \.blend file \(starts with b'PK"):
        blendfile.read_header(p)
    p.write_bytes(b"")
    with pytest.raises(InputFileError, match="empty"):
        blendfile.read_header(p)
    with pytest.raises(InputFileError, match="does not exist"):
        blendfile.read_header(tmp_path / "missing.blend")
    with pytest.raises(InputFileError, match="is a folder"):
        blendfile.read_header(tmp_path)
    blendfile.check_version(p, (4, 5), (4, 5, 18))
    blendfile.check_version(p, (4, 5), (5, 0, 1))
    with pytest.raises(InputFileError, match=r"saved by Blender 5\.1, newer than this Blender 5\.0\.1"):
        blendfile.check_version(p, (5, 1), (5, 0, 1))


def test_manifest_verifies_and_detects_changes(tmp_path):
    out = tmp_path / "out"
    (out / "maps").mkdir(parents=True)
    a, b = out / "maps" / "f_0001.exr", out / "maps" / "f_0001_normal.png"
    a.write_bytes(b"exr bytes")
    b.write_bytes(b"png bytes")
    m = manifest.Manifest(out)
    inputs = manifest.inputs_hash(blend_sha256="x" * 64, kind="maps", exr=True)
    assert inputs == manifest.inputs_hash(exr=True, kind="maps", blend_sha256="x" * 64)  # order-free
    assert not m.verified("maps", "0001", inputs)
    rec = m.write("maps", "0001", inputs, [a, b], frame=1)
    assert rec["outputs"] == {
        "maps/f_0001.exr": manifest.sha256_file(a),
        "maps/f_0001_normal.png": manifest.sha256_file(b),
    }
    import hashlib

    assert rec["outputs"]["maps/f_0001.exr"] == hashlib.sha256(b"exr bytes").hexdigest()
    assert m.verified("maps", "0001", inputs)
    assert not m.verified("maps", "0001", manifest.inputs_hash(blend_sha256="y" * 64, kind="maps", exr=True))
    b.write_bytes(b"png bytez")  # same size, other content
    assert not m.verified("maps", "0001", inputs)
    b.write_bytes(b"png bytes")
    a.unlink()
    assert not m.verified("maps", "0001", inputs)
    (out / "manifest" / "maps_0001.json").write_text("{truncated")
    assert m.load("maps", "0001") is None
    a.write_bytes(b"exr bytes")
    m.write("maps", "0001", inputs, [a, b])
    m.write("maps", "0002", inputs, [b])
    merged = json.loads(m.merge().read_text())
    assert [r["key"] for r in merged["records"]] == ["0001", "0002"] and len(merged["files"]) == 2
    with pytest.raises(ExportError, match="outside the output folder"):
        m.write("maps", "0003", inputs, [tmp_path / "elsewhere.exr"])


def test_stale_temporaries_are_removed(tmp_path):
    final = tmp_path / "f_0001.exr"
    (tmp_path / ".f_0001.exr.abc123.exr").write_bytes(b"half")
    (tmp_path / ".f_0002.exr.abc123.exr").write_bytes(b"another frame's, still being written")
    assert manifest.remove_stale_temps([final]) == 1
    assert [p.name for p in tmp_path.iterdir()] == [".f_0002.exr.abc123.exr"]


def test_output_folder_checks(tmp_path):
    assert options.prepare_output(tmp_path / "a" / "b").is_dir()  # farm outputs are new trees
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ExportError, match="is a file"):
        options.prepare_output(f)
    with pytest.raises(ExportError, match="cannot write into the output folder .*choose a writable --out"):
        options.prepare_output(f / "sub")
    assert sorted(tmp_path.iterdir()) == [tmp_path / "a", f]  # the probe file is gone


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "sdvae_addon", *args], capture_output=True, text=True, cwd=ROOT)


def test_cli_tells_the_two_exports_apart(tmp_path):
    r = _cli("export", "--run", "runs/x", "--blend", "x.blend", "--out", str(tmp_path))
    assert r.returncode == 2 and "--run (a checkpoint) or --blend (a scene's frames), not both" in r.stderr
    r = _cli("export", "--run", "runs/x", "--frames", "1-4")
    assert r.returncode == 2 and "--frames belong(s) to the batch export" in r.stderr
    r = _cli("export")
    assert r.returncode == 2 and "export needs --run RUN" in r.stderr
    r = _cli("export", "--blend", "x.blend", "--frames", "9-1", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "starts after it ends" in r.stderr
    r = _cli("export", "--blend", "x.blend", "--what", "maps,pictures", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "choose a comma-separated list of maps, normals" in r.stderr
    r = _cli("export", "--blend", "x.blend")
    assert r.returncode == 2 and "needs --out DIR" in r.stderr
    assert not (tmp_path / "o").exists()


def test_export_config_round_trips_through_the_script_arguments(tmp_path):
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--out")
    ap.add_argument("--force", action="store_true")
    options.add_arguments(ap, blend_required=False)
    argv = ["--blend", "s.blend", "--frames", "3-9", "--out", str(tmp_path), "--what", "mesh,maps,mesh"]
    cfg = options.config_from_args(ap.parse_args(argv + ["--mesh-format", "abc", "--force", "--json"]))
    assert cfg.what == ("mesh", "maps") and cfg.frames == FrameRange(3, 9) and cfg.force and cfg.print_json
    assert options.config_from_args(ap.parse_args(options.to_argv(cfg))) == cfg
    assert cfg.summary_path(cfg.frames) == tmp_path / "summaries" / "export_0003-0009.json"


def test_flamenco_job_type_compiles_chunks():
    """The Flamenco job type's Node tests (tests/flamenco, a stand-in of Flamenco's `author` API)."""
    import shutil

    node = shutil.which("node")
    if node is None:
        pytest.skip("node not installed")
    r = subprocess.run([node, "--test", str(ROOT / "tests" / "flamenco")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "# fail 0" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    assert "# pass 4" in r.stdout
