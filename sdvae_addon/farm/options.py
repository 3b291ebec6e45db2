"""The batch export's configuration and its command-line arguments, shared by `python -m sdvae_addon export
--blend ...` and `blender -b FILE --python scripts/farm_export.py -- ...` (one parser, never two)."""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path

from ..errors import ExportError, SdvaeError
from .frames import FrameRange, parse_frames

WHAT = ("maps", "normals", "wrinkle-set", "mesh", "render")
MESH_FORMATS = ("obj", "abc", "usd")
DEFAULT_WHAT = ("maps", "normals")


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    blend: Path | None  # None: the file Blender has open (blender -b FILE)
    out: Path
    frames: FrameRange | None = None  # None: the scene's frame range
    what: tuple[str, ...] = DEFAULT_WHAT
    mesh_format: str = "obj"
    normal_convention: str = "OPENGL"
    scene: str | None = None
    extension_zip: Path | None = None
    summary: Path | None = None
    force: bool = False
    print_json: bool = False

    def summary_path(self, frames: FrameRange) -> Path:
        return self.summary or self.out / "summaries" / f"export_{frames.label}.json"


def _frames(text: str) -> FrameRange:
    try:
        return parse_frames(text)
    except SdvaeError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _what(text: str) -> tuple[str, ...]:
    items = tuple(dict.fromkeys(w.strip() for w in text.split(",") if w.strip()))
    bad = [w for w in items if w not in WHAT]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"--what {text!r}: choose a comma-separated list of {', '.join(WHAT)}")
    return items


def add_arguments(p: argparse.ArgumentParser, blend_required: bool) -> None:
    """The batch export's flags (the `export --blend` mode of the CLI, and scripts/farm_export.py)."""
    g = p.add_argument_group("batch export of a .blend (render farms)")
    g.add_argument(
        "--blend", type=Path, required=blend_required, metavar="FILE", help="the saved .blend with SDVAE faces"
    )
    g.add_argument(
        "--frames", type=_frames, metavar="A-B", help="frames to export, inclusive (default: the scene's range)"
    )
    g.add_argument(
        "--what",
        type=_what,
        default=DEFAULT_WHAT,
        metavar="LIST",
        help="comma-separated outputs: maps (EXR, mm, per face and frame), normals (tangent-space PNG), "
        "wrinkle-set (neutral + group and age deltas, once), mesh (the detailed mesh with modifiers applied), "
        "render (the scene's camera and render settings); default maps,normals",
    )
    g.add_argument(
        "--mesh-format",
        choices=MESH_FORMATS,
        default="obj",
        help="obj: one file per frame; abc/usd: one cache for the frames of this run (default obj)",
    )
    g.add_argument("--normal-convention", choices=("OPENGL", "DIRECTX"), default="OPENGL", help="normal map green axis")
    g.add_argument("--scene", help="scene to export (default: the file's active scene)")
    g.add_argument(
        "--zip",
        type=Path,
        dest="extension_zip",
        metavar="ZIP",
        help="extension zip to install when the extension "
        "is not installed (default: $SDVAE_EXTENSION_ZIP, then dist/sdvae-<version>.zip of the checkout)",
    )
    g.add_argument("--summary", type=Path, metavar="FILE", help="summary JSON (default OUT/summaries/export_A-B.json)")
    g.add_argument("--json", dest="print_json", action="store_true", help="print the summary JSON on stdout")


def config_from_args(args) -> ExportConfig:
    if args.out is None:
        raise ExportError("the batch export needs --out DIR: the folder the frames' outputs go to")
    return ExportConfig(
        blend=args.blend,
        out=Path(args.out),
        frames=args.frames,
        what=tuple(args.what),
        mesh_format=args.mesh_format,
        normal_convention=args.normal_convention,
        scene=args.scene,
        extension_zip=args.extension_zip,
        summary=args.summary,
        force=bool(args.force),
        print_json=bool(args.print_json),
    )


def to_argv(cfg: ExportConfig) -> list[str]:
    """The arguments of scripts/farm_export.py that rebuild `cfg`."""
    argv = ["--out", str(cfg.out), "--what", ",".join(cfg.what), "--mesh-format", cfg.mesh_format]
    argv += ["--normal-convention", cfg.normal_convention]
    for flag, value in (
        ("--blend", cfg.blend),
        ("--frames", cfg.frames),
        ("--scene", cfg.scene),
        ("--zip", cfg.extension_zip),
        ("--summary", cfg.summary),
    ):
        if value is not None:
            argv += [flag, str(value)]
    argv += ["--force"] if cfg.force else []
    argv += ["--json"] if cfg.print_json else []
    return argv


def prepare_output(out: Path) -> Path:
    """Create the output folder (with its parents: farm outputs are new trees) and prove it is writable.

    Raises:
        ExportError: it is a file, cannot be created or cannot be written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file: give a folder for the outputs")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".sdvae-write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ExportError(
            f"cannot write into the output folder {out} ({e.strerror or e}): choose a writable --out, or fix its "
            "permissions"
        ) from None
    return out
