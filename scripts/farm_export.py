"""Batch export of a saved .blend with SDVAE faces, frame by frame, for render farms.

    blender -b FILE.blend --python scripts/farm_export.py -- --frames 1-48 --out DIR [--what maps,normals,...]
    python scripts/farm_export.py --blend FILE.blend --frames 1-48 --out DIR ...          (the bpy module)
    python -m sdvae_addon export --blend FILE.blend --frames 1-48 --out DIR ...           (runs this script)

Per frame and face: maps/<face>_0001.exr (mm) and maps/<face>_0001_normal.png; mesh/faces_0001.obj (modifiers
applied) or one mesh/faces_0001-0048.abc|.usdc for the run; render/frame_0001.png (the scene's camera and
settings); wrinkle_set/<face>/ once. Work whose outputs verify against manifest/ (SHA-256, inputs' hashes) is
skipped: rerun the same command to resume after a kill. Exit: 0 all done, 1 a frame failed (see the summary JSON),
2 bad input (nothing written), 130 interrupted (SIGINT/SIGTERM; whole files only, resumable).

With a Blender binary the extension must be installed (or pass --zip); with the bpy module the zip is installed
into a throw-away Blender user folder unless BLENDER_USER_RESOURCES is set.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODULE = "bl_ext.user_default.sdvae"  # where a zip installed by this script goes


def build_parser() -> argparse.ArgumentParser:
    sys.path.insert(0, str(ROOT))
    from sdvae_addon.farm import options

    ap = argparse.ArgumentParser(
        prog="farm_export.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (created)")
    ap.add_argument("--force", action="store_true", help="redo work whose outputs already verify")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    options.add_arguments(ap, blend_required=False)
    return ap


_FARM: list = []  # the extension's bridge.farm once loaded


def _terminate(signum, frame):
    """Farm cancellation: before the export runs, stop now; during it, after the current frame (whole files only;
    an exception raised here could land in one of Blender's handlers, which swallow it)."""
    if _FARM:
        _FARM[0].request_stop()
    else:
        raise KeyboardInterrupt


def enable_extension(zip_path: Path | None) -> str:
    """Enable the installed extension (any repository: `bl_ext.<repo>.sdvae`), else install it from the zip into
    `user_default`; returns its module name."""
    import addon_utils
    import bpy

    from sdvae_addon.errors import MissingDependencyError

    installed = sorted(
        m.__name__ for m in addon_utils.modules() if m.__name__.startswith("bl_ext.") and m.__name__.endswith(".sdvae")
    )
    for name in sorted(installed, key=lambda n: not addon_utils.check(n)[1]):  # an enabled one first
        addon_utils.enable(name, default_set=True)
        if addon_utils.check(name)[1]:
            return name
    if zip_path is None:
        env = os.environ.get("SDVAE_EXTENSION_ZIP")
        version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
        zip_path = Path(env) if env else ROOT / "dist" / f"sdvae-{version}.zip"
    if not zip_path.is_file():
        raise MissingDependencyError(
            f"the SDVAE extension is not installed in this Blender and its zip {zip_path} does not exist: install "
            "the extension, pass --zip, or run `make build`"
        )
    if bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo="user_default", enable_on_install=True
    ) != {"FINISHED"}:
        raise MissingDependencyError(f"could not install the extension from {zip_path}")
    return MODULE


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:  # blender -b FILE --python farm_export.py -- ARGS
        argv = argv[argv.index("--") + 1 :]
    args = build_parser().parse_args(argv)
    from sdvae_addon.errors import SdvaeError
    from sdvae_addon.farm import options

    signal.signal(signal.SIGTERM, _terminate)
    caught: tuple = (SdvaeError,)  # + the installed extension's own copy of the class, once it is loaded
    try:
        cfg = options.config_from_args(args)
        if "bpy" not in sys.modules:  # the bpy module: never the user's Blender folder, unless they set one
            from sdvae_addon.paths import scratch_blender_user

            scratch_blender_user("sdvae-farm-")
        import bpy

        if cfg.blend is None and not bpy.data.filepath:
            raise SdvaeError("no .blend to export: give --blend FILE (or run blender -b FILE --python ...)")
        if cfg.blend is not None:  # refuse a missing, corrupt or newer file before installing anything
            from sdvae_addon.farm import blendfile

            blendfile.check_version(cfg.blend, blendfile.read_header(cfg.blend).version, bpy.app.version)
        module = enable_extension(cfg.extension_zip)
        import importlib

        caught = (SdvaeError, importlib.import_module(module + ".sdvae_addon.errors").SdvaeError)
        farm = importlib.import_module(module + ".bridge.farm")
        _FARM.append(farm)
        if cfg.blend is None:  # opened by blender -b before the extension was enabled: reopen with it
            cfg = options.ExportConfig(**{**cfg.__dict__, "blend": Path(bpy.data.filepath)})
        summary = farm.run(cfg)
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    except caught as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    if cfg.print_json:
        print(json.dumps(summary))
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.exit(code)
