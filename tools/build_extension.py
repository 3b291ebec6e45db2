"""Validate the manifest and build the extension zip with Blender's own extension CLI (through the bpy module).

    python tools/build_extension.py [--output-dir dist] [--no-wheels] [--split-platforms]

By default the zip bundles the onnxruntime wheels for Linux x64, Windows x64 and macOS arm64 (fetched into the
git-ignored `wheels/` by tools/wheels.py) and declares those three `platforms`. The committed manifest lists no
wheels: every build runs on a staging copy of the files `[build] paths_exclude_pattern` keeps (never `wheels/`),
whose manifest gets the `wheels` and `platforms` lists. `--no-wheels` is a fast dev build with the committed
manifest as it is (every platform, no onnxruntime); `--split-platforms` writes one smaller zip per platform.
Prints each zip's path and size.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = "blender_manifest.toml"
if str(ROOT / "tools") not in sys.path:
    sys.path.insert(0, str(ROOT / "tools"))  # tools/wheels.py, when imported as a module (tests)


def extension_cli():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from sdvae_addon.paths import scratch_blender_user

    scratch_blender_user("sdvae-build-")  # removed at exit
    import importlib

    import bpy  # noqa: F401  (puts Blender's bundled add-ons, bl_pkg among them, on sys.path)

    return importlib.import_module("bl_pkg.bl_extension_cli")


def export_default_onnx() -> None:
    """The shipped ONNX decoder and encoder are derived from the default checkpoint at build time (not kept in git),
    so Blender generates, animates and encodes maps through onnxruntime without torch."""
    ckpt = ROOT / "sdvae_addon" / "checkpoints" / "default.safetensors"
    if not ckpt.exists():
        return
    sys.path.insert(0, str(ROOT))
    from sdvae_addon import runtime

    info = runtime.read_info(ckpt)
    for part in ("decoder", "encoder"):
        runtime.load_onnx(info, part)  # exports when missing or not from this checkpoint (by its SHA-256)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _stage(stage: Path, wheel_files: list[Path]) -> None:
    """Copy (hard-link where possible) what the build would take from ROOT into `stage`, with `wheel_files` under
    `stage/wheels/` and a manifest whose `wheels` and `platforms` list them (no wheels: the manifest unchanged)."""
    from bl_pkg.cli.blender_ext import PathPatternMatch  # the matcher Blender's build applies to these patterns

    from wheels import PLATFORMS

    manifest = tomllib.loads((ROOT / MANIFEST).read_text())
    if "wheels" in manifest or "platforms" in manifest:
        raise SystemExit(f"{ROOT / MANIFEST} must not list wheels or platforms: the build adds them")
    exclude = PathPatternMatch([*manifest.get("build", {}).get("paths_exclude_pattern", []), "/wheels/"])

    def ignore(folder: str, names: list[str]) -> set[str]:
        rel = os.path.relpath(folder, ROOT).replace(os.sep, "/")
        rel = "" if rel == "." else rel + "/"
        skip = set()
        for name in names:
            path = os.path.join(folder, name)
            is_dir = os.path.isdir(path) and not os.path.islink(path)
            if os.path.islink(path) or exclude.test_path(rel + name + ("/" if is_dir else "")):
                skip.add(name)
        return skip | ({MANIFEST} if not rel else set())

    shutil.copytree(ROOT, stage, ignore=ignore, copy_function=_link_or_copy)
    text = (ROOT / MANIFEST).read_text()
    if wheel_files:
        (stage / "wheels").mkdir()
        for w in wheel_files:
            _link_or_copy(str(w), str(stage / "wheels" / w.name))
        listed = ", ".join(f'"./wheels/{w.name}"' for w in wheel_files)
        platforms = ", ".join(f'"{p}"' for p in PLATFORMS.values())
        head, sep, tail = text.partition("\n[")  # top-level keys go before the first table
        text = (
            f"{head.rstrip()}\n\n# Added by tools/build_extension.py from tools/wheels.py: the bundled wheels and "
            f"their platforms.\nplatforms = [{platforms}]\nwheels = [{listed}]\n{sep}{tail}"
        )
    (stage / MANIFEST).write_text(text)


def _build(output_dir: Path, *, wheels: bool, split_platforms: bool) -> list[Path]:
    export_default_onnx()
    cli = extension_cli()
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    manifest = tomllib.loads((ROOT / MANIFEST).read_text())
    stem = f"{manifest['id']}-{manifest['version']}"
    if cli.cli_extension_handler(["validate", str(ROOT)]) not in (0, None):
        raise SystemExit("manifest validation failed (see above)")
    if split_platforms and not wheels:
        raise SystemExit("--split-platforms needs the bundled wheels (drop --no-wheels)")
    zips = [output_dir / f"{stem}.zip"]
    if wheels:
        from wheels import PLATFORMS, WheelsMissingError, ensure_wheels

        try:
            wheel_files = ensure_wheels()
        except WheelsMissingError as e:
            raise SystemExit(f"error: {e}") from None
        if split_platforms:  # Blender's CLI names them <id>-<version>-<platform, "_" for "-">.zip
            zips = [output_dir / f"{stem}-{p.replace('-', '_')}.zip" for p in PLATFORMS.values()]
    for z in zips:
        z.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory(prefix="sdvae-stage-") as tmp:
        source = Path(tmp) / manifest["id"]
        _stage(source, wheel_files if wheels else [])
        args = ["build", "--source-dir", str(source), "--output-dir", str(output_dir)]
        rc = cli.cli_extension_handler(args + (["--split-platforms"] if split_platforms else []))
    if rc not in (0, None) or not all(z.exists() for z in zips):
        raise SystemExit(f"extension build failed (rc={rc})")
    for z in zips:
        if cli.cli_extension_handler(["validate", str(z)]) not in (0, None):
            raise SystemExit(f"{z} does not validate (see above)")
    return zips


def build(output_dir: Path, *, wheels: bool = True) -> Path:
    """The extension zip in `output_dir` (bundling the onnxruntime wheels of every platform unless wheels=False)."""
    return _build(output_dir, wheels=wheels, split_platforms=False)[0]


def build_split(output_dir: Path) -> list[Path]:
    """One zip per platform, each bundling only its own onnxruntime wheel."""
    return _build(output_dir, wheels=True, split_platforms=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    ap.add_argument(
        "--wheels",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="bundle the onnxruntime wheels (default); --no-wheels: a fast dev build without them",
    )
    ap.add_argument("--split-platforms", action="store_true", help="one zip per platform, each with its own wheel")
    args = ap.parse_args(argv)
    zips = _build(args.output_dir, wheels=args.wheels, split_platforms=args.split_platforms)
    for z in zips:
        print(f"{z} ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
