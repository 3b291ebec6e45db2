"""`python -m sdvae_addon export --blend ...`: the core never imports bpy, so the export runs
`scripts/farm_export.py` (a checkout's) in a child process of the same interpreter, its output passed through."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
from pathlib import Path

from ..errors import MissingDependencyError
from .options import ExportConfig, to_argv

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "farm_export.py"


def command(cfg: ExportConfig, debug: bool = False) -> list[str]:
    return [sys.executable, str(SCRIPT), *to_argv(cfg), *(["--debug"] if debug else [])]


def run(cfg: ExportConfig, debug: bool = False) -> int:
    """Run the export; returns its exit code (0 done, 1 a frame failed, 2 bad input, 130 interrupted)."""
    if not SCRIPT.is_file():
        raise MissingDependencyError(f"{SCRIPT} not found: `export --blend` runs from a checkout of the repository")
    if importlib.util.find_spec("bpy") is None:
        raise MissingDependencyError(
            f"{sys.executable} has no bpy module: install the pinned `bpy` (requirements.txt; Blender 4.5 LTS: "
            "bpy==4.5.18) or, with a Blender binary, run blender -b FILE --python scripts/farm_export.py -- ARGS"
        )
    proc = subprocess.Popen(command(cfg, debug))
    # A farm cancelling the task signals this process: pass SIGTERM on, so the export stops as after Ctrl-C.
    previous = signal.signal(signal.SIGTERM, lambda *_: proc.terminate())
    try:
        return proc.wait()
    except KeyboardInterrupt:  # Ctrl-C reached the child too (same process group)
        return proc.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
