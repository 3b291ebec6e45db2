"""Dependencies in Blender: the zip bundles onnxruntime's wheels for Linux x64, Windows x64 and macOS arm64 (and
nothing else onnxruntime needs), and torch is a soft dependency the preferences install on request.

No network is needed once wheels/ holds the pinned wheels; with it empty and PyPI unreachable the zip tests skip.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import subprocess
import sys
import tomllib
import types
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import wheels  # noqa: E402  (tools/wheels.py)

ORT_VERSION = dict(wheels.PINNED)["onnxruntime"]
ST_VERSION = dict(wheels.PINNED)["safetensors"]
EXPECTED = {
    "linux-x64": f"onnxruntime-{ORT_VERSION}-cp311-cp311-manylinux_2_28_x86_64.whl",
    "windows-x64": f"onnxruntime-{ORT_VERSION}-cp311-cp311-win_amd64.whl",
    "macos-arm64": f"onnxruntime-{ORT_VERSION}-cp311-cp311-macosx_14_0_arm64.whl",
}
EXPECTED_ST = {  # abi3 wheels: one per platform serves every Python >= 3.8
    "linux-x64": f"safetensors-{ST_VERSION}-cp38-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
    "windows-x64": f"safetensors-{ST_VERSION}-cp38-abi3-win_amd64.whl",
    "macos-arm64": f"safetensors-{ST_VERSION}-cp38-abi3-macosx_11_0_arm64.whl",
}
ALL_WHEELS = sorted([*EXPECTED.values(), *EXPECTED_ST.values()])


def _requirement(name: str) -> str:
    m = re.search(rf"(?m)^{name}==(\S+)", (ROOT / "requirements.txt").read_text())
    return m.group(1)


@pytest.fixture(scope="module")
def wheel_files() -> list[Path]:
    try:
        return wheels.ensure_wheels()
    except wheels.WheelsMissingError as e:
        pytest.skip(f"wheels/ lacks the pinned wheels and PyPI is unreachable: {e}")


@pytest.fixture(scope="module")
def built_zip(wheel_files, tmp_path_factory) -> Path:
    import build_extension

    return build_extension.build(tmp_path_factory.mktemp("dist-wheels"))


def _load_dependencies(fake_bpy: types.ModuleType, monkeypatch, name: str = "sdvae_test_dependencies"):
    """bridge/dependencies.py as a stand-alone module importing `fake_bpy` (or the real bpy) as `bpy`."""
    monkeypatch.setitem(sys.modules, "bpy", fake_bpy)
    spec = importlib.util.spec_from_file_location(name, ROOT / "bridge" / "dependencies.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def fake_deps(tmp_path, monkeypatch):
    class Operator:
        @classmethod
        def poll_message_set(cls, message):
            cls.poll_message = message

    def extension_path_user(package, path="", create=False):
        p = tmp_path / "user" / "sdvae" / path
        if create:
            p.mkdir(parents=True, exist_ok=True)
        return str(p)

    fake = types.ModuleType("bpy")
    fake.types = types.SimpleNamespace(Operator=Operator)
    fake.utils = types.SimpleNamespace(extension_path_user=extension_path_user)
    fake.app = types.SimpleNamespace(online_access=False)
    return _load_dependencies(fake, monkeypatch), tmp_path / "user" / "sdvae" / "site-packages"


# --- tools/wheels.py -----------------------------------------------------------------------------------------------


def test_pins_agree_with_requirements(fake_deps):
    deps, _ = fake_deps
    # numpy is Blender's own
    assert wheels.PINNED == (("onnxruntime", _requirement("onnxruntime")), ("safetensors", _requirement("safetensors")))
    assert deps.ONNXRUNTIME_VERSION == ORT_VERSION
    assert deps.TORCH_VERSION == _requirement("torch")
    assert set(wheels.PLATFORMS.values()) == set(EXPECTED)


def test_ensure_wheels_skips_what_is_there(tmp_path, monkeypatch):
    for name in ALL_WHEELS:
        with zipfile.ZipFile(tmp_path / name, "w") as z:
            z.writestr("x", "")
    monkeypatch.setattr(wheels, "_run_pip", lambda cmd: pytest.fail(f"ran pip: {cmd}"))
    assert [p.name for p in wheels.ensure_wheels(tmp_path)] == ALL_WHEELS


def test_ensure_wheels_offline_says_what_to_run(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(wheels, "_run_pip", lambda cmd: ran.append(cmd) or (1, "ERROR: Network is unreachable"))
    with pytest.raises(wheels.WheelsMissingError) as e:
        wheels.ensure_wheels(tmp_path)
    message = str(e.value)
    assert "python tools/wheels.py" in message and "Network is unreachable" in message
    assert "pip download --only-binary=:all: --no-deps --python-version 3.11 --platform" in message
    (cmd,) = ran  # stops at the first failure
    assert cmd[cmd.index("--platform") + 1] in wheels.PLATFORMS and cmd[-1] == f"onnxruntime=={ORT_VERSION}"


# --- the built zip -------------------------------------------------------------------------------------------------


def test_zip_bundles_onnxruntime_for_three_platforms(built_zip, wheel_files):
    assert sorted(p.name for p in wheel_files) == ALL_WHEELS
    z = zipfile.ZipFile(built_zip)
    bundled = sorted(n for n in z.namelist() if n.endswith(".whl"))
    assert bundled == [f"wheels/{n}" for n in ALL_WHEELS]  # no numpy, no unused requirements
    manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert sorted(manifest["wheels"]) == [f"./wheels/{n}" for n in ALL_WHEELS]
    assert sorted(manifest["platforms"]) == sorted(EXPECTED)
    assert "network" in manifest["permissions"]
    committed = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "wheels" not in committed and "platforms" not in committed
    assert {k: v for k, v in manifest.items() if k not in ("wheels", "platforms")} == committed


def test_blender_accepts_the_wheels_for_each_platform(built_zip, tmp_path):
    """Blender's own rules: every wheel's platform is in `platforms`, Python 3.11, and this system picks one."""
    import bpy  # noqa: F401  (puts bl_pkg on sys.path)
    from bl_pkg.bl_extension_ops import _extensions_wheel_filter_for_this_system
    from bl_pkg.cli.blender_ext import blender_platforms_from_wheel_platform, python_versions_from_wheels

    manifest = tomllib.loads(zipfile.ZipFile(built_zip).read("blender_manifest.toml").decode())
    for w in manifest["wheels"]:
        assert set(blender_platforms_from_wheel_platform(Path(w).stem.split("-")[-1])) <= set(manifest["platforms"])
    assert python_versions_from_wheels(manifest["wheels"]) == {(3, 11)}
    if sys.platform == "linux" and os.uname().machine == "x86_64":
        picked = sorted(_extensions_wheel_filter_for_this_system(manifest["wheels"]))
        assert picked == sorted(f"./wheels/{d['linux-x64']}" for d in (EXPECTED, EXPECTED_ST))


def test_dev_build_without_wheels(tmp_path):
    import build_extension

    z = zipfile.ZipFile(build_extension.build(tmp_path, wheels=False))
    assert not [n for n in z.namelist() if n.endswith(".whl") or n.startswith("wheels/")]
    assert z.read("blender_manifest.toml") == (ROOT / "blender_manifest.toml").read_bytes()


@pytest.mark.skipif(sys.platform != "linux" or os.uname().machine != "x86_64", reason="runs the Linux x64 wheel")
def test_bundled_wheel_decodes_with_numpy_alone(built_zip, tmp_path):
    """The bundled wheel, unpacked as Blender does, runs the shipped decoder in an interpreter that sees only it,
    numpy and the extension: nothing else onnxruntime declares (flatbuffers, packaging, protobuf) is imported."""
    onnx = ROOT / "sdvae_addon" / "checkpoints" / "default.decoder.onnx"
    if not onnx.exists():
        pytest.skip(f"{onnx} not built")
    import numpy

    site = tmp_path / "site"
    with zipfile.ZipFile(built_zip) as z, zipfile.ZipFile(z.open(f"wheels/{EXPECTED['linux-x64']}")) as w:
        w.extractall(site)
    only_numpy = tmp_path / "numpy_only"
    only_numpy.mkdir()
    np_dir = Path(numpy.__file__).parent
    for d in (np_dir, np_dir.with_name("numpy.libs")):
        if d.exists():
            (only_numpy / d.name).symlink_to(d)
    code = f"""
import sys
sys.path[:0] = [{str(site)!r}, {str(only_numpy)!r}, {str(ROOT)!r}]
import numpy as np
from sdvae_addon.model.onnx_decode import OrtDecoder
d = OrtDecoder({str(onnx)!r}, threads=1)
m = d.decode(np.zeros((1, d.latent), np.float32), np.zeros((1, d.expressions), np.float32), np.zeros(1, np.float32))
import onnxruntime
print(onnxruntime.__version__, onnxruntime.__file__.startswith({str(site)!r}), m.shape)
print(sorted({{k.split(".")[0] for k in sys.modules}} & {{"flatbuffers", "packaging", "google", "torch", "sympy"}}))
"""
    out = subprocess.run([sys.executable, "-S", "-s", "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == [f"{ORT_VERSION} True (1, 256, 256)", "[]"], out.stdout


# --- bridge/dependencies.py ----------------------------------------------------------------------------------------


def test_torch_install_command(fake_deps):
    deps, site = fake_deps
    assert deps.torch_install_command() == [
        sys.executable, "-m", "pip", "install", "--target", str(site),
        "torch==2.13.0", "--index-url", "https://download.pytorch.org/whl/cpu",
    ]  # fmt: skip
    assert site.is_dir()
    assert "fitting and training" in deps.torch_missing_message()
    assert "torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" in deps.torch_missing_message()


def test_status_reads_versions_without_importing(fake_deps, monkeypatch):
    deps, site = fake_deps
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    info = deps.status()
    assert "torch" not in sys.modules  # read from metadata, not imported
    assert not site.exists()  # status() creates nothing
    for name, needed_for in (("onnxruntime", "generating and animating"), ("torch", "fitting and training")):
        assert info[name]["version"] == importlib.metadata.version(name)
        assert needed_for in info[name]["needed_for"] and info[name]["install"]
        assert Path(info[name]["location"], name).is_dir()
    assert info["site_dir"] == str(site) and info["online_access"] is False
    assert deps._installed("surely_no_such_module_sdvae") == (None, None)


def test_ensure_site_on_path(fake_deps, monkeypatch):
    deps, site = fake_deps
    monkeypatch.setattr(sys, "path", list(sys.path))
    assert deps.ensure_site_on_path() is None and str(site) not in sys.path
    site.mkdir(parents=True)
    assert deps.ensure_site_on_path() == str(site) and sys.path[0] == str(site)
    deps.ensure_site_on_path()
    assert sys.path.count(str(site)) == 1


class _Layout:
    """Records what draw_dependencies puts on the layout."""

    def __init__(self, lines):
        self.lines = lines

    def box(self):
        return self

    def column(self, align=False):
        return self

    def label(self, text="", icon="NONE"):
        self.lines.append(("label", text, icon))

    def operator(self, idname, text="", icon="NONE"):
        self.lines.append(("operator", idname, text))


def test_draw_dependencies(fake_deps, monkeypatch):
    deps, _ = fake_deps
    lines = []
    deps.draw_dependencies(_Layout(lines))
    texts = " | ".join(str(x) for line in lines for x in line)
    assert f"onnxruntime {importlib.metadata.version('onnxruntime')}: generating and animating" in texts
    assert "torch" in texts and "sdvae.install_torch" not in texts and "tested with" not in texts
    real = deps._installed
    monkeypatch.setattr(deps, "_installed", lambda m: (None, None) if m == "torch" else real(m))
    lines.clear()
    deps.draw_dependencies(_Layout(lines))
    assert ("label", "torch not installed: needed for fitting and training", "ERROR") in lines
    assert ("operator", "sdvae.install_torch", "Install torch 2.13.0 (CPU)") in lines
    assert ("label", "Allow online access in Preferences > System to install torch", "INFO") in lines
    assert any(t.startswith("Or run: ") and "--target" in t for _, t, _ in lines)


def test_install_operator_in_blender(tmp_path, monkeypatch):
    """Registered in Blender: greyed out with the reason while online access is off; runs pip in a subprocess and
    reports a failure as an error (bpy.ops turns the report into RuntimeError) instead of raising from execute."""
    import bpy

    # In the full run the enabled extension has registered its own sdvae.install_torch: step it aside for this
    # test's copy (whose site_dir and pip command are patched) and put it back afterwards.
    registered = getattr(bpy.types, "SDVAE_OT_install_torch", None)
    if registered is not None:
        bpy.utils.unregister_class(registered)
    deps = _load_dependencies(bpy, monkeypatch, "sdvae_test_dependencies_bpy")
    monkeypatch.setattr(deps, "site_dir", lambda create=True: str(tmp_path))
    system = bpy.context.preferences.system
    online = system.use_online_access
    bpy.utils.register_class(deps.SDVAE_OT_install_torch)
    try:
        system.use_online_access = False
        assert not bpy.ops.sdvae.install_torch.poll()
        with pytest.raises(RuntimeError, match="Allow online access in Preferences > System to install torch"):
            bpy.ops.sdvae.install_torch()
        system.use_online_access = True
        assert bpy.app.online_access and bpy.ops.sdvae.install_torch.poll()
        fail = [sys.executable, "-c", "import sys; print('no matching torch'); sys.exit(3)"]
        monkeypatch.setattr(deps, "torch_install_command", lambda: fail)
        with pytest.raises(RuntimeError, match=r"pip exit 3.*no matching torch"):
            bpy.ops.sdvae.install_torch()
        monkeypatch.setattr(deps, "torch_install_command", lambda: [sys.executable, "-c", "print('ok')"])
        assert bpy.ops.sdvae.install_torch() == {"FINISHED"}  # the venv's torch is importable
        assert bpy.ops.sdvae.install_torch.poll()  # not left "running"
    finally:
        system.use_online_access = online
        bpy.utils.unregister_class(deps.SDVAE_OT_install_torch)
        if registered is not None:
            bpy.utils.register_class(registered)
