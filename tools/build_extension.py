"""Validate the manifest and build the extension zip with Blender's own extension CLI (through the bpy module).

    python tools/build_extension.py [--output-dir dist]

Prints the path of the zip. Tests, tools and dev files are excluded by `[build] paths_exclude_pattern`.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def extension_cli():
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="sdvae-build-"))
    import importlib

    import bpy  # noqa: F401  (puts Blender's bundled add-ons, bl_pkg among them, on sys.path)

    return importlib.import_module("bl_pkg.bl_extension_cli")


def export_default_onnx() -> None:
    """The shipped ONNX decoder is derived from the default checkpoint at build time (not kept in git), so Blender
    decodes through onnxruntime without torch."""
    ckpt = ROOT / "sdvae_addon" / "checkpoints" / "default.safetensors"
    onnx = ckpt.with_name("default.decoder.onnx")
    if not ckpt.exists() or (onnx.exists() and onnx.stat().st_mtime >= ckpt.stat().st_mtime):
        return
    sys.path.insert(0, str(ROOT))
    from sdvae_addon.model import checkpoint
    from sdvae_addon.model.onnx_decode import export_onnx

    export_onnx(checkpoint.load(ckpt).model, onnx, part="decoder")


def build(output_dir: Path) -> Path:
    export_default_onnx()
    cli = extension_cli()
    output_dir.mkdir(parents=True, exist_ok=True)
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if zip_path.exists():
        zip_path.unlink()
    if cli.cli_extension_handler(["validate", str(ROOT)]) not in (0, None):
        raise SystemExit("manifest validation failed (see above)")
    rc = cli.cli_extension_handler(["build", "--source-dir", str(ROOT), "--output-dir", str(output_dir)])
    if rc not in (0, None) or not zip_path.exists():
        raise SystemExit(f"extension build failed (rc={rc})")
    return zip_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    args = ap.parse_args(argv)
    print(build(args.output_dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
