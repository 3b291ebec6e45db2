"""`bench farm`: frames per minute exporting 48 frames at Subdivision level 2, one process against `openjd run`
with two workers (needs bpy and openjd-cli): runs `scripts/bench_farm.py` (a checkout's) and returns its JSON."""

from __future__ import annotations

from pathlib import Path

from .frame import run_script

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_farm.py"


def run(repeat: int = 1) -> dict:
    return run_script(SCRIPT)  # one pass: each takes minutes (repeat is not used)
