"""`bench frame`: frame stepping with live details against details off, and slider latency, measured in Blender.

The measurement needs bpy, which the core never imports: this runs `scripts/bench_frame.py` (a checkout's) in a
child process with the same interpreter and returns its JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ..errors import MissingDependencyError

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_frame.py"


def run_script(script: Path, *args: str) -> dict:
    """Run a checkout's benchmark script with this interpreter and return the JSON it prints last."""
    if not script.is_file():
        raise MissingDependencyError(f"{script} not found: this benchmark runs from a checkout of the repository")
    out = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise MissingDependencyError(f"{script.name} failed (exit {out.returncode}):\n{out.stderr[-1500:]}")
    text = out.stdout
    return json.loads(text[text.index("{") : text.rindex("}") + 1])


def run(repeat: int = 3) -> dict:
    return run_script(SCRIPT, "--json", "--repeat", str(min(max(1, repeat), 5)))
