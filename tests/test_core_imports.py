"""The core never imports bpy: every module under sdvae_addon/ imports with bpy made unimportable."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def core_modules() -> list[str]:
    mods = []
    for p in sorted((ROOT / "sdvae_addon").rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        if rel.name == "__main__":
            continue
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        mods.append(".".join(parts))
    return mods


def test_core_imports_without_bpy():
    mods = core_modules()
    assert len(mods) >= 12
    code = (
        "import sys, importlib\n"
        "sys.modules['bpy'] = None\n"
        f"mods = {mods!r}\n"
        "for m in mods: importlib.import_module(m)\n"
        "print(len(mods))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(len(mods))


def test_root_init_has_no_module_level_bpy():
    src = (ROOT / "__init__.py").read_text()
    top_level = [ln for ln in src.splitlines() if ln.startswith(("import ", "from "))]
    assert not any("bpy" in ln for ln in top_level), top_level
