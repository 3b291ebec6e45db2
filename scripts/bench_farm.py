"""Benchmark of the farm export: frames per minute exporting 48 frames of an animated SDVAE face at Subdivision
level 2, one process (`python -m sdvae_addon export --blend ...`) against `openjd run` of the job bundle with two
workers (two concurrent `openjd run` sessions, each taking every other chunk of 12 frames). Prints JSON.

    python scripts/bench_farm.py [--what maps,normals,mesh] [--mesh-format abc] [--chunk 12] [--keep DIR]

Wall-clock times include each process's start, extension install and file load, as a farm task pays them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "farm" / "openjd" / "sdvae-export" / "template.yaml"
FRAMES = 48


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zip", type=Path, help="extension zip (default: build one without bundled wheels)")
    ap.add_argument("--level", type=int, default=2, help="Subdivision Surface level (default 2)")
    ap.add_argument("--what", default="maps,normals,mesh", help="export outputs (default maps,normals,mesh)")
    ap.add_argument("--mesh-format", default="abc", choices=("obj", "abc", "usd"), help="default abc")
    ap.add_argument("--chunk", type=int, default=12, help="frames per OpenJD task (default 12: 4 chunks)")
    ap.add_argument("--keep", type=Path, help="keep the scene and outputs in this folder (default: a temporary one)")
    return ap.parse_args(argv)


def log(msg: str) -> None:
    print(f"[bench farm] {msg}", file=sys.stderr, flush=True)


def make_scene(zip_path: Path, level: int, path: Path) -> int:
    """The bench_frame.py scene (age 20 -> 70, six shape keys over 48 frames) at `level`, saved; its vertices."""
    code = (
        "import sys, bpy; sys.path[:0] = [sys.argv[1], sys.argv[1] + '/scripts']\n"
        "bpy.ops.wm.read_factory_settings(use_empty=True)\n"
        "bpy.ops.extensions.package_install_files(filepath=sys.argv[2], repo='user_default', enable_on_install=True)\n"
        "import bench_frame\n"
        "ob = bench_frame.build_scene(bpy, int(sys.argv[3]))\n"
        "bpy.context.preferences.filepaths.save_version = 0\n"
        "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[4])\n"
        "dg = bpy.context.evaluated_depsgraph_get(); me = ob.evaluated_get(dg).to_mesh()\n"
        "print('VERTICES', len(me.vertices))\n"
    )
    env = {**os.environ}
    env.setdefault("BLENDER_USER_RESOURCES", str(path.parent / "blender-user"))
    out = subprocess.run(
        [sys.executable, "-c", code, str(ROOT), str(zip_path), str(level), str(path)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(f"could not build the scene:\n{out.stderr[-2000:]}")
    return int(next(ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("VERTICES")))


def one_process(blend: Path, out: Path, args, env) -> dict:
    cmd = [sys.executable, "-m", "sdvae_addon", "export", "--blend", str(blend), "--frames", f"1-{FRAMES}"]
    cmd += ["--out", str(out), "--what", args.what, "--mesh-format", args.mesh_format, "--json"]
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"the one-process export failed:\n{r.stderr[-3000:]}")
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    return {
        "seconds": round(seconds, 2),
        "frames_per_minute": round(FRAMES / seconds * 60, 2),
        "in_process_frames_per_minute": summary["frames_per_minute"],
    }


def openjd_two_workers(blend: Path, out: Path, args, env) -> dict:
    sys.path.insert(0, str(ROOT))
    from sdvae_addon.farm.frames import FrameRange, chunks

    openjd = [sys.executable, "-m", "openjd"]
    params = {
        "BlenderFile": blend,
        "OutputDir": out,
        "Frames": f"1-{FRAMES}",
        "ChunkSize": args.chunk,
        "What": args.what,
        "MeshFormat": args.mesh_format,
        "SdvaeRoot": ROOT,
        "Python": sys.executable,
    }
    base = [*openjd, "run", str(TEMPLATE)] + [a for k, v in params.items() for a in ("-p", f"{k}={v}")]
    parts = [str(c) for c in chunks(FrameRange(1, FRAMES), args.chunk)]
    workers = [parts[0::2], parts[1::2]]
    t = time.perf_counter()
    procs = [
        subprocess.Popen(
            base + ["--tasks", json.dumps([{"Frame": c} for c in w])],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for w in workers
    ]
    logs = [p.communicate()[0] for p in procs]
    seconds = time.perf_counter() - t
    for p, text in zip(procs, logs, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"an openjd worker failed:\n{text[-3000:]}")
    return {
        "seconds": round(seconds, 2),
        "frames_per_minute": round(FRAMES / seconds * 60, 2),
        "workers": 2,
        "chunks": parts,
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from sdvae_addon.paths import scratch_dir

    work = args.keep or scratch_dir("sdvae-bench-farm-")
    work.mkdir(parents=True, exist_ok=True)
    if args.zip is None:
        sys.path.insert(0, str(ROOT / "tools"))
        import build_extension

        args.zip = build_extension.build(work / "dist", wheels=False)
    env = {**os.environ, "SDVAE_EXTENSION_ZIP": str(args.zip)}
    env.pop("BLENDER_USER_RESOURCES", None)  # every export process installs into its own scratch folder
    blend = work / "bench.blend"
    log(f"building the scene (Subdivision {args.level}, {FRAMES} frames)")
    vertices = make_scene(args.zip, args.level, blend)
    log("one process")
    single = one_process(blend, work / "one", args, env)
    log(f"one process: {single}; OpenJD, two workers")
    farm = openjd_two_workers(blend, work / "openjd", args, env)
    same = all(
        (work / "one" / "maps" / p.name).read_bytes() == p.read_bytes() for p in (work / "openjd" / "maps").iterdir()
    )
    result = {
        "frames": FRAMES,
        "subdivision_level": args.level,
        "evaluated_vertices": vertices,
        "what": args.what,
        "mesh_format": args.mesh_format,
        "cpu_count": os.cpu_count(),
        "one_process": single,
        "openjd_two_workers": farm,
        "speedup": round(single["seconds"] / farm["seconds"], 3),
        "maps_identical": same,
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
