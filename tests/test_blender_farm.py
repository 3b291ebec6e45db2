"""The batch export for render farms, through the installed extension: one process against Open Job Description
chunks (byte-identical outputs, each exactly once), idempotent reruns, a kill mid-frame and its resume, and bad
input (missing, corrupt, newer .blend, no faces, unwritable folder, a failing frame)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "farm" / "openjd" / "sdvae-export" / "template.yaml"
FRAMES = 6
WHAT = "maps,normals,mesh"


def _mod(addon, name: str):
    import importlib

    return importlib.import_module(f"{addon.__name__}.bridge.{name}")


def _env(extension_zip) -> dict:
    # The children share this session's scratch Blender folder, where the `addon` fixture installed the zip.
    return {**os.environ, "SDVAE_EXTENSION_ZIP": str(extension_zip)}


@pytest.fixture(scope="module")
def scene_blend(addon, tmp_path_factory) -> Path:
    """A face (Subdivision 0) with age 20 -> 70 and two shape keys keyed over frames 1-6, saved."""
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.sdvae.add_face(subdivision_level=0) == {"FINISHED"}
    ob = bpy.context.active_object
    assert bpy.ops.sdvae.generate(source="PRIOR", seed=5) == {"FINISHED"}
    rig = _mod(addon, "rig")
    rig.set_keyframes(ob, "sdvae.age_years", [1, FRAMES], [20.0, 70.0])
    keys = ob.data.shape_keys
    rig.set_keyframes(keys, 'key_blocks["mouthSmile_L"].value', [1, 3, FRAMES], [0.0, 1.0, 0.2])
    rig.set_keyframes(keys, 'key_blocks["browInnerUp_R"].value', [1, FRAMES], [1.0, 0.0])
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, FRAMES
    path = tmp_path_factory.mktemp("farm") / "scene.blend"
    bpy.context.preferences.filepaths.save_version = 0
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def _files(out: Path) -> dict[str, str]:
    """Every output file (manifest and summaries aside) -> SHA-256."""
    from sdvae_addon.farm.manifest import sha256_file

    return {
        p.relative_to(out).as_posix(): sha256_file(p)
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.parts[len(out.parts)] not in ("manifest", "summaries", "manifest.json")
    }


def _export(blend, out, extension_zip, *extra, frames=f"1-{FRAMES}"):
    cmd = [sys.executable, "-m", "sdvae_addon", "export", "--blend", str(blend), "--frames", frames]
    cmd += ["--out", str(out), "--what", WHAT, "--json", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=_env(extension_zip), timeout=600)


@pytest.fixture(scope="module")
def single(scene_blend, extension_zip, tmp_path_factory):
    """One process exporting frames 1-6: (output folder, files -> SHA-256, summary)."""
    out = tmp_path_factory.mktemp("single")
    r = _export(scene_blend, out, extension_zip)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    return out, _files(out), summary


def test_single_process_export(single, addon, scene_blend):
    from sdvae_addon.detail.mapio import read_map

    out, files, summary = single
    assert summary["ok"] and summary["frames_done"] == list(range(1, FRAMES + 1)) and summary["faces"] == ["SDVAE Face"]
    assert sorted(files) == sorted(
        [f"maps/SDVAE_Face_{f:04d}{s}" for f in range(1, FRAMES + 1) for s in (".exr", "_normal.png")]
        + [f"mesh/faces_{f:04d}.obj" for f in range(1, FRAMES + 1)]
    )
    assert json.loads((out / "summaries" / f"export_0001-{FRAMES:04d}.json").read_text()) == summary
    merged = json.loads((out / "manifest.json").read_text())
    assert merged["files"] == files  # the manifest holds every output's SHA-256
    # Each frame's EXR is that frame's exact map (decoded here, in this process), in mm.
    bpy.ops.wm.open_mainfile(filepath=str(scene_blend))
    ob = bpy.data.objects["SDVAE Face"]
    live = _mod(addon, "live")
    maps = []
    for f in (1, 3, FRAMES):
        bpy.context.scene.frame_set(f)
        want = live.compute_map(ob, bpy.context.evaluated_depsgraph_get())
        got = read_map(out / "maps" / f"SDVAE_Face_{f:04d}.exr")
        np.testing.assert_allclose(got, want, atol=1e-6)
        maps.append(got)
    assert np.abs(maps[0] - maps[2]).max() > 0.01  # the animation changes the details (age 20 -> 70)
    # The OBJ is the displaced mesh: its vertices are the evaluated ones (Blender's OBJ axes: x, z, -y).
    bpy.context.scene.frame_set(3)
    me = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    want = np.empty(3 * len(me.vertices), np.float32)
    me.vertices.foreach_get("co", want)
    ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh_clear()
    want = want.reshape(-1, 3)
    lines = (out / "mesh" / "faces_0003.obj").read_text().splitlines()
    v = np.array([ln.split()[1:4] for ln in lines if ln.startswith("v ")], np.float64)
    assert v.shape == want.shape
    np.testing.assert_allclose(v, np.stack([want[:, 0], want[:, 2], -want[:, 1]], 1), atol=2e-6)


def test_rerun_is_idempotent(single, scene_blend, extension_zip):
    out, files, _ = single
    stamps = {p: (out / p).stat().st_mtime_ns for p in files}
    r = _export(scene_blend, out, extension_zip)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["frames_skipped"] == list(range(1, FRAMES + 1)) and summary["files_written"] == 0
    assert {p: (out / p).stat().st_mtime_ns for p in files} == stamps and _files(out) == files


def test_openjd_run_in_three_chunks_equals_one_process(single, scene_blend, extension_zip, tmp_path):
    pytest.importorskip("openjd.cli", reason="openjd-cli not installed")
    openjd = [sys.executable, "-m", "openjd"]  # also in .venv45, which sees .venv's packages
    out = tmp_path / "openjd-out"
    params = {
        "BlenderFile": scene_blend,
        "OutputDir": out,
        "Frames": f"1-{FRAMES}",
        "ChunkSize": 2,
        "What": WHAT,
        "SdvaeRoot": ROOT,
        "Python": sys.executable,
    }
    cmd = [*openjd, "run", str(TEMPLATE)] + [a for k, v in params.items() for a in ("-p", f"{k}={v}")]
    r = subprocess.run(cmd, capture_output=True, text=True, env=_env(extension_zip), timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    assert "Chunks run: 3" in r.stdout, r.stdout[-2000:]
    assert _files(out) == single[1]  # every frame's outputs, each once, byte for byte those of one process
    summaries = sorted(p.name for p in (out / "summaries").iterdir())
    assert summaries == ["export_0001-0002.json", "export_0003-0004.json", "export_0005-0006.json"]


def test_kill_mid_export_then_resume(single, scene_blend, extension_zip, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "sdvae_addon", "export", "--blend", str(scene_blend), "--frames", f"1-{FRAMES}"]
    cmd += ["--out", str(out), "--what", WHAT]
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=_env(extension_zip),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while not (out / "manifest" / "maps_0002.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the export ended before it could be killed"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its Blender child, mid-frame 2 or 3
    proc.wait()
    reference = single[1]
    for rel, digest in _files(out).items():
        if not Path(rel).name.startswith("."):
            assert digest == reference[rel], f"{rel} is half-written"
    r = _export(scene_blend, out, extension_zip)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["frames_skipped"][:1] == [1] and summary["frames_done"][-1] == FRAMES
    assert _files(out) == reference  # no temporaries left, every output whole and equal


def test_sigterm_stops_cleanly_with_exit_130(single, scene_blend, extension_zip, tmp_path):
    """A farm cancelling the task (SIGTERM to the CLI): the export stops as after Ctrl-C, no temporary is left."""
    out = tmp_path / "cancelled"
    cmd = [sys.executable, "-m", "sdvae_addon", "export", "--blend", str(scene_blend), "--frames", f"1-{FRAMES}"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(out), "--what", WHAT], cwd=ROOT, env=_env(extension_zip), stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 300
    while not (out / "manifest" / "maps_0001.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the export ended before it could be stopped"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130 and "interrupted: rerun the same command to resume" in err, err[-2000:]
    files = _files(out)
    assert files and not [p for p in files if Path(p).name.startswith(".")]
    assert all(single[1][p] == d for p, d in files.items())


def test_bad_input_is_refused_before_anything_is_written(addon, scene_blend, tmp_path):
    import importlib

    farm = _mod(addon, "farm")  # the extension's own copy of the core: its error classes
    errors = importlib.import_module(f"{addon.__name__}.sdvae_addon.errors")
    ExportError, InputFileError = errors.ExportError, errors.InputFileError
    options, FrameRange = farm.options, farm.FrameRange
    run = farm.run

    def cfg(blend, out=tmp_path / "out", **kw):
        return options.ExportConfig(blend=Path(blend), out=Path(out), frames=FrameRange(1, 2), **kw)

    with pytest.raises(InputFileError, match="does not exist"):
        run(cfg(tmp_path / "missing.blend"))
    data = scene_blend.read_bytes()
    cut = tmp_path / "truncated.blend"
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputFileError, match="Blender cannot read .*truncated.blend.*corrupt or truncated"):
        run(cfg(cut))
    newer = tmp_path / "newer.blend"
    bpy.context.preferences.filepaths.use_file_compression = False
    bpy.ops.wm.open_mainfile(filepath=str(scene_blend))
    bpy.ops.wm.save_as_mainfile(filepath=str(newer), compress=False, copy=True)
    raw = bytearray(newer.read_bytes())
    head = bytes(raw[:17])
    at = 13 if head.startswith(b"BLENDER17") else 9  # 5.0: BLENDER17-01v0500; 4.5: BLENDER-v405
    raw[at : at + (4 if at == 13 else 3)] = b"0999" if at == 13 else b"999"
    newer.write_bytes(bytes(raw))
    with pytest.raises(InputFileError, match=r"saved by Blender 9\.99?, newer than this Blender"):
        run(cfg(newer))
    empty = tmp_path / "empty.blend"
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(empty))
    with pytest.raises(InputFileError, match="has no SDVAE face in scene"):
        run(cfg(empty))
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    with pytest.raises(ExportError, match="cannot write into the output folder"):
        run(cfg(scene_blend, out=blocker / "out"))
    with pytest.raises(InputFileError, match="no camera"):
        run(cfg(scene_blend, what=("render",)))
    assert not (tmp_path / "out").exists()


def test_a_failing_frame_exits_1_and_the_others_finish(scene_blend, extension_zip, tmp_path):
    out = tmp_path / "out"
    (out / "mesh" / "faces_0002.obj").mkdir(parents=True)  # frame 2's mesh cannot replace a folder
    r = _export(scene_blend, out, extension_zip, frames="1-3")
    assert r.returncode == 1, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert not summary["ok"] and summary["frames_done"] == [1, 3] and list(summary["frames_failed"]) == ["2"]
    assert "frame 2 FAILED" in r.stderr
    r2 = subprocess.run(
        [sys.executable, "scripts/farm_export.py", "--blend", str(tmp_path / "nope.blend"), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=_env(extension_zip),
    )
    assert r2.returncode == 2 and r2.stderr.strip().splitlines()[-1].startswith("error: .blend file")


def test_blender_b_style_run_of_the_script(single, scene_blend, extension_zip, tmp_path):
    """As `blender -b FILE --python scripts/farm_export.py -- ARGS`: the file is open before the script runs (no
    --blend), the arguments come after `--`; the script enables the extension and reopens the file with it."""
    out = tmp_path / "b"
    code = (
        "import sys, runpy, bpy\n"
        f"bpy.ops.wm.open_mainfile(filepath={str(scene_blend)!r})\n"
        f"sys.argv = ['blender', '-b', {str(scene_blend)!r}, '--python', 'scripts/farm_export.py', '--',"
        f" '--frames', '2-3', '--out', {str(out)!r}, '--what', 'maps,normals']\n"
        "runpy.run_path('scripts/farm_export.py', run_name='__main__')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=_env(extension_zip))
    assert r.returncode == 0, r.stderr[-3000:]
    want = {k: v for k, v in single[1].items() if k.startswith("maps/") and ("_0002" in k or "_0003" in k)}
    assert _files(out) == want and len(want) == 4


def test_render_alembic_usd_and_wrinkle_set(addon, scene_blend, tmp_path):
    """The other outputs, in this process: Cycles frames, one Alembic and one USD cache over the run's frames (the
    animated, displaced mesh: re-imported, frames differ), and the wrinkle-map set (neutral = the exact decoding)."""
    farm = _mod(addon, "farm")
    live = _mod(addon, "live")
    from sdvae_addon.detail.mapio import read_map

    bpy.ops.wm.open_mainfile(filepath=str(scene_blend))
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0.0, -0.6, 0.0), (1.5708, 0.0, 0.0)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.samples, scene.cycles.use_denoising = 1, False
    scene.render.resolution_x = scene.render.resolution_y = 32
    scene.render.image_settings.file_format = "PNG"
    blend = tmp_path / "staged.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out"
    cfg = farm.options.ExportConfig(
        blend=blend, out=out, frames=farm.FrameRange(2, 3), what=("render", "mesh", "wrinkle-set"), mesh_format="abc"
    )
    summary = farm.run(cfg)
    assert summary["ok"] and summary["frames_done"] == [2, 3], summary
    for f in (2, 3):
        img = bpy.data.images.load(str(out / "render" / f"frame_{f:04d}.png"))
        assert tuple(img.size) == (32, 32)
    usd = farm.run(farm.options.ExportConfig(**{**cfg.__dict__, "what": ("mesh",), "mesh_format": "usd"}))
    assert usd["ok"] and (out / "mesh" / "faces_0002-0003.usdc").stat().st_size > 1e6
    assert usd["units_done"] == ["mesh_0002-0003.usd"] and usd["frames_done"] == usd["frames_skipped"] == []
    again = farm.run(cfg)  # everything verifies: nothing is written
    assert again["files_written"] == 0 and again["frames_skipped"] == [2, 3]
    assert sorted(again["units_skipped"]) == ["mesh_0002-0003.abc", "wrinkle-set_all"]
    # The Alembic cache holds the displaced mesh of frames 2 and 3 (vertex count of the face, moving).
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.alembic_import(filepath=str(out / "mesh" / "faces_0002-0003.abc"), as_background_job=False)
    ob = next(o for o in bpy.data.objects if o.type == "MESH")
    co = []
    for f in (2, 3):
        bpy.context.scene.frame_set(f)
        me = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
        a = np.empty(3 * len(me.vertices), np.float32)
        me.vertices.foreach_get("co", a)
        co.append(a)
    assert len(co[0]) == 3 * 26719 and np.abs(co[0] - co[1]).max() > 1e-4
    # The wrinkle set's neutral map is the face generated at expression 0 at the file's current frame's age.
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    face = bpy.data.objects["SDVAE Face"]
    rt, z, _, age = live.state(face, bpy.context.evaluated_depsgraph_get())
    meta = json.loads((out / "wrinkle_set" / "SDVAE_Face" / "wrinkle_set.json").read_text())
    assert meta["age_neutral"] == pytest.approx(age) and len(meta["groups"]) == 16
    neutral = read_map(out / "wrinkle_set" / "SDVAE_Face" / "neutral.exr")
    np.testing.assert_allclose(neutral, rt.generate(z, np.zeros(len(rt.expression_names), np.float32), age), atol=1e-6)
    assert len(list((out / "wrinkle_set" / "SDVAE_Face").glob("*.exr"))) == 18  # neutral, 16 groups, age
