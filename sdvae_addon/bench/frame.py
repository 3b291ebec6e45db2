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


def run(repeat: int = 3) -> dict:
    if not SCRIPT.is_file():
        raise MissingDependencyError(f"{SCRIPT} not found: `bench frame` runs from a checkout of the repository")
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--json", "--repeat", str(min(max(1, repeat), 5))],
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        raise MissingDependencyError(f"bench_frame.py failed (exit {out.returncode}):\n{out.stderr[-1500:]}")
    text = out.stdout
    return json.loads(text[text.index("{") : text.rindex("}") + 1])
