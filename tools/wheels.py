"""The wheels bundled into the extension zip, fetched at build time into the git-ignored `wheels/` folder.

    python tools/wheels.py [--dest wheels]

Blender installs an extension's `wheels` on enable, so generating and animating (onnxruntime) work in a stock
Blender with nothing else installed. Wheels are never committed: `ensure_wheels` runs `pip download` once per
package and platform and skips what `wheels/` already holds, so rebuilds are offline and fast.
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WHEELS_DIR = ROOT / "wheels"

# Blender 5.0's Python.
PYTHON_VERSION = "3.11"

# pip's `--platform` tag -> Blender's platform name (the manifest's `platforms`). macOS: onnxruntime 1.32.0 ships
# arm64 wheels for macOS 14 and later only (none for 11-13).
PLATFORMS = {
    "manylinux_2_28_x86_64": "linux-x64",
    "win_amd64": "windows-x64",
    "macosx_14_0_arm64": "macos-arm64",
}

# Older tags that run on the same platform (abi3 packages such as safetensors build for manylinux 2.17, macOS 11).
_OLDER_TAGS = {
    "manylinux_2_28_x86_64": ("manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "macosx_14_0_arm64": ("macosx_11_0_arm64", "macosx_10_12_universal2"),
}

# The bundled (name, version) pins, the only place they live (requirements.txt pins the same for the venv).
# Only what `import onnxruntime; onnxruntime.InferenceSession(...).run(...)` needs: onnxruntime's declared
# requirements flatbuffers, packaging and protobuf are never imported on that path (checked in a clean interpreter
# holding only onnxruntime and numpy; tests/test_dependencies.py repeats it), and numpy ships with Blender.
PINNED = (("onnxruntime", "1.32.0"), ("safetensors", "0.6.2"))  # Blender ships numpy; nothing else is needed to decode


class WheelsMissingError(RuntimeError):
    """A pinned wheel is not in the wheels folder and pip could not download it."""


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


_SYSTEMS = {"macosx": "macos", "manylinux": "linux", "musllinux": "linux", "linux": "linux", "win": "windows"}
_MACHINES = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64", "arm64": "arm64"}


def blender_platforms(wheel_platform_tag: str) -> set[str]:
    """A wheel's platform tag (maybe compressed, `a.b`) -> the Blender platforms it runs on, as Blender's extension
    CLI maps them (`manylinux_2_28_x86_64` -> linux-x64, `win_amd64` -> windows-x64, `macosx_14_0_arm64` ->
    macos-arm64, `universal2` -> both macOS); {"any"} for a pure-Python wheel."""
    out = set()
    for tag in wheel_platform_tag.split("."):
        if tag == "any":
            out.add("any")
            continue
        system = _SYSTEMS.get(re.sub(r"\d+$", "", tag.partition("_")[0]), tag.partition("_")[0])
        machine = next((m for m in _MACHINES if tag.endswith("_" + m)), tag.rpartition("_")[2])
        for arch in ("x64", "arm64") if machine == "universal2" else (_MACHINES.get(machine, machine),):
            out.add(f"{system}-{arch}")
    return out


def find_wheel(dest: Path, name: str, version: str, platform_tag: str) -> Path | None:
    """The wheel in `dest` for name==version that runs on `platform_tag`'s Blender platform (a complete zip)."""
    want = PLATFORMS[platform_tag]
    found = []
    for p in sorted(dest.glob(f"{_normalise(name)}-{version}-*.whl")):
        plats = blender_platforms(p.stem.split("-")[-1])
        if (want in plats or "any" in plats) and zipfile.is_zipfile(p):
            found.append(p)
    return found[-1] if found else None


def download_command(dest: Path, name: str, version: str, platform_tag: str) -> list[str]:
    return [
        sys.executable, "-m", "pip", "download",
        "--only-binary=:all:", "--no-deps",
        "--python-version", PYTHON_VERSION,
        *[arg for tag in (platform_tag, *_OLDER_TAGS.get(platform_tag, ())) for arg in ("--platform", tag)],
        "--dest", str(dest),
        "--disable-pip-version-check", "--timeout", "30", "--retries", "2",
        f"{name}=={version}",
    ]  # fmt: skip


def _run_pip(cmd: list[str]) -> tuple[int, str]:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    return proc.returncode, proc.stdout + proc.stderr


def ensure_wheels(dest: Path = WHEELS_DIR) -> list[Path]:
    """Every pinned wheel for every platform in `dest`, downloading only the missing ones; returns them sorted
    (a pure-Python wheel once). Raises WheelsMissingError (with the command to run) when a download fails."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    wheels: set[Path] = set()
    for name, version in PINNED:
        for tag in PLATFORMS:
            path = find_wheel(dest, name, version, tag)
            if path is None:
                cmd = download_command(dest, name, version, tag)
                print(f"downloading {name}=={version} for {tag} into {dest}", file=sys.stderr)
                rc, output = _run_pip(cmd)
                path = find_wheel(dest, name, version, tag)
                if path is None:
                    tail = "\n".join(line for line in output.strip().splitlines()[-3:])
                    raise WheelsMissingError(
                        f"{name}=={version} for {tag} ({PLATFORMS[tag]}) is not in {dest} and pip could not "
                        f"download it (exit {rc}):\n{tail}\nConnect to PyPI and run `python tools/wheels.py` "
                        f"(or: {shlex.join(cmd)}), or build without bundled wheels: "
                        "`python tools/build_extension.py --no-wheels`"
                    )
            wheels.add(path)
    return sorted(wheels)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dest", type=Path, default=WHEELS_DIR)
    args = ap.parse_args(argv)
    try:
        paths = ensure_wheels(args.dest)
    except WheelsMissingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(f"{p}  {p.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
