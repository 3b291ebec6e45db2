"""Optional Python packages in Blender: onnxruntime (bundled as wheels: generating and animating), torch (fitting
and training) and mediapipe (automatic scan landmarks), the last two installed on request into the extension's own
user directory. Nothing here imports any of them."""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import shlex
import subprocess
import sys
import threading

import bpy

ADDON_PACKAGE = __package__.rpartition(".")[0]  # bl_ext.<repo>.sdvae, as bridge/properties.py derives it

# Keep in step with requirements.txt (and tools/wheels.py PINNED for onnxruntime); tests check they agree.
ONNXRUNTIME_VERSION = "1.32.0"
TORCH_VERSION = "2.13.0"
TORCH_INDEX_URL = "https://download.pytorch.org/whl/cpu"  # the CPU build: a plain `pip install torch` pulls CUDA
MEDIAPIPE_VERSION = "1.2.3"

NEEDED_FOR = {
    "onnxruntime": "generating and animating detail",
    "torch": "fitting and training",
    "mediapipe": "automatic scan landmarks (Fit to Scan without a landmarks file)",
}
OFFLINE_MESSAGE = "Allow online access in Preferences > System to install torch"


def site_dir(create: bool = True) -> str:
    """The extension's own site-packages (`<user>/extensions/.user/<repo>/sdvae/site-packages`), where torch goes."""
    return bpy.utils.extension_path_user(ADDON_PACKAGE, path="site-packages", create=create)


def ensure_site_on_path() -> str | None:
    """Put site_dir() first on sys.path when it exists (call in register()); returns it, or None when absent."""
    path = site_dir(create=False)
    if not os.path.isdir(path):
        return None
    if path not in sys.path:
        sys.path.insert(0, path)
        importlib.invalidate_caches()
    return path


def _installed(module: str) -> tuple[str | None, str | None]:
    """(version, folder holding it) of the importable top-level `module`, without importing it; (None, None) when
    it cannot be imported. The version is read from the dist-info beside what `import module` would load."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return None, None
    if spec.submodule_search_locations:  # a package: its folder's parent
        folder = os.path.dirname(os.path.abspath(list(spec.submodule_search_locations)[0]))
    else:
        folder = os.path.dirname(os.path.abspath(spec.origin or ""))
    for dist in importlib.metadata.distributions(name=module, path=[folder]):
        return dist.version, folder
    try:
        return importlib.metadata.version(module), folder
    except importlib.metadata.PackageNotFoundError:
        return "unknown version", folder


def _torch_command(target: str) -> list[str]:
    return [
        sys.executable, "-m", "pip", "install", "--target", target,
        f"torch=={TORCH_VERSION}", "--index-url", TORCH_INDEX_URL,
    ]  # fmt: skip


def _mediapipe_command(target: str) -> list[str]:
    import numpy

    # numpy pinned to Blender's own: mediapipe's unpinned numpy would otherwise land a numpy 2 beside it.
    return [
        sys.executable, "-m", "pip", "install", "--target", target,
        f"mediapipe=={MEDIAPIPE_VERSION}", f"numpy=={numpy.__version__}",
    ]  # fmt: skip


def mediapipe_install_command() -> list[str]:
    """pip installing the pinned mediapipe into site_dir() (created) with Blender's own Python."""
    return _mediapipe_command(site_dir())


def fitting_missing() -> list[str]:
    """What Fit to Scan lacks, one sentence each (empty: nothing); reads metadata, imports nothing."""
    out = []
    for name in ("torch", "mediapipe"):
        if _installed(name)[0] is None:
            out.append(f"{name} is not installed (needed for {NEEDED_FOR[name]}): Preferences > Add-ons > SDVAE")
    return out


def torch_install_command() -> list[str]:
    """pip installing the pinned CPU torch into site_dir() (created) with Blender's own Python."""
    return _torch_command(site_dir())


def torch_missing_message() -> str:
    """What to tell a user who needs torch (fitting, training) and lacks it."""
    return (
        f"torch is not installed; it is needed for {NEEDED_FOR['torch']}. Install torch {TORCH_VERSION} (CPU) with "
        f"Preferences > Add-ons > SDVAE Facial Detail > Install torch, or run: "
        f"{shlex.join(_torch_command(site_dir(create=False)))}"
    )


def status() -> dict:
    """What is importable now, importing nothing and creating nothing: {"onnxruntime": {...}, "torch": {...},
    "site_dir": str, "online_access": bool}; each package has "version" (None: not installed), "location" (the
    folder it loads from), "needed_for", "pinned" (the tested version) and "install" (how to get it)."""
    site = site_dir(create=False)
    out: dict = {}
    for name, pinned, install in (
        ("onnxruntime", ONNXRUNTIME_VERSION, "bundled in the extension zip: reinstall the extension from its zip"),
        ("torch", TORCH_VERSION, shlex.join(_torch_command(site))),
        ("mediapipe", MEDIAPIPE_VERSION, shlex.join(_mediapipe_command(site))),
    ):
        version, location = _installed(name)
        out[name] = {
            "version": version,
            "location": location,
            "needed_for": NEEDED_FOR[name],
            "pinned": pinned,
            "install": install,
        }
    out["site_dir"] = site
    out["online_access"] = bool(bpy.app.online_access)
    return out


def status_text(context, text: str | None) -> None:
    """Show `text` in the status bar (None clears it) and redraw, where there is a UI (the modal operators' line:
    pip installs here, Fit to Scan)."""
    workspace = getattr(context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(text)
    for area in getattr(context.screen, "areas", ()):
        area.tag_redraw()


def _popen(cmd: list[str]) -> subprocess.Popen:
    flags = getattr(subprocess, "CREATE_NO_WINDOW", 0)  # no console window popping up on Windows
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env, creationflags=flags
    )


class _PipInstall:
    """pip into site_dir() in a subprocess: blocking from scripts, modal from a button (Esc cancels). Each operator
    below sets `package` and `install_command`; a mixin, not a registered base class (Blender's RNA does not take
    subclasses of a registered operator)."""

    bl_options = {"REGISTER"}
    package = ""

    @classmethod
    def poll(cls, context):
        if not bpy.app.online_access:
            cls.poll_message_set(OFFLINE_MESSAGE)
            return False
        if cls._running:
            cls.poll_message_set(f"{cls.package} is being installed")
            return False
        return True

    def _start(self):
        self._cmd = type(self).install_command()
        self._lines: list[str] = []
        print("sdvae:", shlex.join(self._cmd))
        self._proc = _popen(self._cmd)
        type(self)._running = True

        def read():
            for line in self._proc.stdout:
                print("pip:", line.rstrip())
                self._lines.append(line.rstrip())

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()

    def _finish(self, context, rc: int) -> set[str]:
        type(self)._running = False
        self._reader.join(timeout=5)
        tail = " | ".join(line for line in self._lines[-4:] if line)
        if rc != 0:
            hint = " (Blender's Python has no pip: run it with -m ensurepip)" if "No module named pip" in tail else ""
            self.report(
                {"ERROR"},
                f"Installing {self.package} failed (pip exit {rc}){hint}: {tail[-400:]}. "
                f"Command: {shlex.join(self._cmd)}",
            )
            return {"CANCELLED"}
        ensure_site_on_path()
        importlib.invalidate_caches()
        version, location = _installed(self.package)
        if version is None:
            self.report(
                {"ERROR"}, f"pip finished but {self.package} is not importable from {site_dir()}: {tail[-300:]}"
            )
            return {"CANCELLED"}
        self.report(
            {"INFO"}, f"{self.package} {version} is installed ({location}): {NEEDED_FOR[self.package]} available"
        )
        return {"FINISHED"}

    def execute(self, context):  # blocking: scripts and background mode
        try:
            self._start()
        except OSError as e:
            type(self)._running = False
            self.report({"ERROR"}, f"Could not run pip ({e}): {shlex.join(type(self).install_command())}")
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 1)
        try:
            rc = self._proc.wait()
        finally:
            wm.progress_end()
        return self._finish(context, rc)

    def invoke(self, context, event):  # from the button: pip runs while Blender stays responsive; Esc cancels
        try:
            self._start()
        except OSError as e:
            type(self)._running = False
            self.report({"ERROR"}, f"Could not run pip ({e}): {shlex.join(type(self).install_command())}")
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        self._status(context, f"Installing {self.package}: starting pip (Esc cancels)")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._proc.terminate()
            self._proc.wait()
            self._stop(context)
            type(self)._running = False
            self.report({"WARNING"}, f"{self.package} installation cancelled")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        rc = self._proc.poll()
        if rc is None:
            last = self._lines[-1] if self._lines else "starting pip"
            self._status(context, f"Installing {self.package}: {last[:120]} (Esc cancels)")
            return {"RUNNING_MODAL"}
        self._stop(context)
        return self._finish(context, rc)

    def _stop(self, context):
        context.window_manager.event_timer_remove(self._timer)
        self._status(context, None)

    @staticmethod
    def _status(context, text):
        status_text(context, text)


class SDVAE_OT_install_torch(_PipInstall, bpy.types.Operator):
    bl_idname = "sdvae.install_torch"
    bl_label = "Install torch (CPU)"
    bl_description = (
        f"Download torch {TORCH_VERSION} (CPU build, a few hundred MB) with pip into this extension's own folder; "
        "fitting and training need it, generating does not"
    )
    _running = False  # one install at a time, across instances
    package = "torch"

    @staticmethod
    def install_command() -> list[str]:
        return torch_install_command()


class SDVAE_OT_install_mediapipe(_PipInstall, bpy.types.Operator):
    bl_idname = "sdvae.install_mediapipe"
    bl_label = "Install mediapipe"
    bl_description = (
        f"Download mediapipe {MEDIAPIPE_VERSION} with pip into this extension's own folder; automatic scan landmarks "
        "need it (Fit to Scan with a landmarks file does not)"
    )
    _running = False
    package = "mediapipe"

    @staticmethod
    def install_command() -> list[str]:
        return mediapipe_install_command()


def draw_dependencies(layout) -> None:
    """The preferences' dependency box: each package's version or "not installed", what it is for, and the torch
    install button (greyed out, with the reason, while online access is off)."""
    info = status()
    box = layout.box()
    box.label(text="Python packages", icon="SCRIPTPLUGINS")
    for name in ("onnxruntime", "torch", "mediapipe"):
        pkg = info[name]
        col = box.column(align=True)
        if pkg["version"]:
            col.label(text=f"{name} {pkg['version']}: {pkg['needed_for']}", icon="CHECKMARK")
        else:
            col.label(text=f"{name} not installed: needed for {pkg['needed_for']}", icon="ERROR")
            if name == "onnxruntime":
                col.label(text=f"Reinstall the extension from its release zip (it bundles onnxruntime {pkg['pinned']})")
    torch = info["torch"]
    if torch["version"] and torch["version"].split("+")[0] != TORCH_VERSION:  # "2.13.0+cpu" is the pinned one
        box.label(text=f"torch {torch['version']} found; this extension is tested with {TORCH_VERSION}", icon="INFO")
    if not torch["version"]:
        box.operator(SDVAE_OT_install_torch.bl_idname, text=f"Install torch {TORCH_VERSION} (CPU)", icon="IMPORT")
        if not info["online_access"]:
            box.label(text=OFFLINE_MESSAGE, icon="INFO")
        box.label(text=f"Or run: {torch['install']}")
    mediapipe = info["mediapipe"]
    if not mediapipe["version"]:
        box.operator(SDVAE_OT_install_mediapipe.bl_idname, text=f"Install mediapipe {MEDIAPIPE_VERSION}", icon="IMPORT")
        box.label(text=f"Or run: {mediapipe['install']}")
    box.label(text=f"Extension packages: {info['site_dir']}")
