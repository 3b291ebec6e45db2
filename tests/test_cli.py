"""`python -m sdvae_addon`: info --json reports the face model's counts; project errors exit 2 with one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "sdvae_addon", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=300,
    )


def test_info_json(ict_model):
    out = run("info", "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    f = info["ict_facekit"]
    assert f["found"] and f["how"] == "environment"
    assert (f["vertices"], f["identity_modes"], f["num_expressions"]) == (26719, 100, 53)
    assert f["expressions"] == list(ict_model.expression_names)
    assert info["packages"]["numpy"].startswith("1.")
    assert info["sdvae"] == __import__("tomllib").loads((ROOT / "blender_manifest.toml").read_text())["version"]


def test_info_without_model_reports_how_to_get_it(tmp_path):
    out = run("info", "--json", env={"SDVAE_ICT_FACEKIT": "", "SDVAE_CACHE_DIR": str(tmp_path)})
    assert out.returncode == 0
    f = json.loads(out.stdout)["ict_facekit"]
    assert not f["found"] and "fetch ict-facekit" in f["error"]


def test_project_error_exits_2_without_traceback(tmp_path):
    out = run(
        "fetch", "ict-facekit", "--from-file", str(tmp_path / "missing.tar.xz"), env={"SDVAE_CACHE_DIR": str(tmp_path)}
    )
    assert out.returncode == 2
    assert out.stderr.startswith("error: ") and "Traceback" not in out.stderr
    assert "file not found" in out.stderr


@pytest.mark.parametrize("args", [["--help"], ["fetch", "--help"], ["info", "--help"]])
def test_help(args):
    out = run(*args)
    assert out.returncode == 0 and "usage:" in out.stdout
