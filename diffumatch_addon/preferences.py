# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the engine's Python, the cache folder, the device; engine set-up buttons."""
import os
import subprocess
import sys
import threading

import bpy

from . import runner

DEVICES = [("cpu", "CPU", "Run the engine on the CPU"),
           ("cuda", "CUDA", "Run the engine on an NVIDIA GPU (needs a CUDA build of torch)"),
           ("mps", "Apple GPU", "Run the engine on Apple silicon (MPS)")]


def addon_prefs(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


def managed_venv_dir() -> str:
    """Where 'Create Engine Environment' puts the engine's virtual environment."""
    try:
        base = bpy.utils.extension_path_user(__package__, path="", create=True)
    except (ValueError, AttributeError, RuntimeError):  # loaded as a legacy add-on (tests, dev)
        base = os.path.join(bpy.utils.user_resource("CONFIG"), "diffumatch")
    return os.path.join(base, "engine-venv")


def resolve_engine_python(context=None) -> tuple[str, str]:
    """(interpreter, where it came from); raises runner.EngineError with a clear message."""
    prefs = addon_prefs(context)
    configured = bpy.path.abspath(prefs.engine_python) if prefs and prefs.engine_python else ""
    return runner.find_engine_python(configured, managed_venv_dir())


class _Setup:
    """State of the one background environment set-up (read by the UI, written by its thread)."""

    def __init__(self):
        self.thread = None
        self.lines = []
        self.status = ""
        self.ok = None
        self.proc = None

    @property
    def running(self):
        return self.thread is not None and self.thread.is_alive()


SETUP = _Setup()
CHECK = {"text": ""}


def _run_setup(venv_dir: str, packages: list, extra_args: list):
    s = SETUP
    steps = []
    py = runner.venv_python(venv_dir)
    if not os.path.isfile(py):
        steps.append(("Creating the virtual environment", [sys.executable, "-m", "venv", venv_dir]))
    if packages:
        steps.append(("Installing " + ", ".join(packages),
                      [py, "-m", "pip", "install", "--disable-pip-version-check", "--progress-bar", "off",
                       *extra_args, *packages]))
    try:
        for i, (title, args) in enumerate(steps):
            s.status = f"Step {i + 1}/{len(steps)}: {title}"
            s.lines.append("$ " + " ".join(args))
            env = dict(os.environ)
            env.pop("PYTHONHOME", None)
            env.pop("PYTHONPATH", None)
            s.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env, text=True, errors="replace")
            for line in s.proc.stdout:
                line = line.rstrip()
                if line:
                    s.lines.append(line)
                    del s.lines[:-200]
            rc = s.proc.wait()
            if rc != 0:
                s.ok = False
                s.status = f"Failed ({title}, exit code {rc}): {s.lines[-1] if s.lines else ''}"
                return
        ok, report = runner.probe(py) if packages else (os.path.isfile(py), py)
        s.ok = ok
        s.status = ("Engine environment ready: " if ok else "Environment created but the engine cannot run: ") + report
    except OSError as exc:
        s.ok = False
        s.status = f"Failed: {exc}"
    finally:
        s.proc = None


class DIFFUMATCH_OT_create_engine_env(bpy.types.Operator):
    """Create a Python environment for the engine and install its requirements with pip"""
    bl_idname = "diffumatch.create_engine_env"
    bl_label = "Create Engine Environment"

    packages: bpy.props.StringProperty(
        name="Packages", options={"SKIP_SAVE"},
        description="Space-separated requirements (empty: the engine's own list)")
    no_install: bpy.props.BoolProperty(options={"HIDDEN", "SKIP_SAVE"})
    _timer = None

    @classmethod
    def poll(cls, context):
        return not SETUP.running

    def _start(self, context):
        prefs = addon_prefs(context)
        if self.no_install:
            packages = []
        elif self.packages.strip():
            packages = self.packages.split()
        else:
            packages = runner.pip_requirements()
        extra = prefs.pip_arguments.split() if prefs and prefs.pip_arguments.strip() else []
        SETUP.lines, SETUP.ok, SETUP.status = [], None, "Starting"
        SETUP.thread = threading.Thread(target=_run_setup, args=(managed_venv_dir(), packages, extra), daemon=True)
        SETUP.thread.start()

    def _finish(self, context):
        py = runner.venv_python(managed_venv_dir())
        if SETUP.ok:
            prefs = addon_prefs(context)
            if prefs is not None and not prefs.engine_python:
                prefs.engine_python = py
            self.report({"INFO"}, SETUP.status)
            return {"FINISHED"}
        self.report({"ERROR"}, SETUP.status)
        return {"CANCELLED"}

    def execute(self, context):  # synchronous (background mode, scripts)
        self._start(context)
        SETUP.thread.join()
        return self._finish(context)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        self._start(context)
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "TIMER":
            for area in context.screen.areas if context.screen else ():
                area.tag_redraw()
            context.workspace.status_text_set(f"DiffuMatch: {SETUP.status}") if context.workspace else None
            if not SETUP.running:
                context.window_manager.event_timer_remove(self._timer)
                if context.workspace:
                    context.workspace.status_text_set(None)
                return self._finish(context)
        return {"PASS_THROUGH"}


class DIFFUMATCH_OT_check_engine(bpy.types.Operator):
    """Find the engine's Python and check that it can import the engine's requirements"""
    bl_idname = "diffumatch.check_engine"
    bl_label = "Check Engine"

    def execute(self, context):
        try:
            py, origin = resolve_engine_python(context)
        except runner.EngineError as exc:
            CHECK["text"] = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        ok, report = runner.probe(py)
        CHECK["text"] = f"{py} (from {origin}): {report}"
        self.report({"INFO"} if ok else {"ERROR"}, CHECK["text"])
        return {"FINISHED"} if ok else {"CANCELLED"}


class DIFFUMATCH_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    engine_python: bpy.props.StringProperty(
        name="Engine Python", subtype="FILE_PATH",
        description="Python interpreter with the engine's requirements (torch, numpy, scipy, robust-laplacian). "
                    "Empty: auto-detect ($DIFFUMATCH_ENGINE_PYTHON, the environment made here, 'diffumatch' "
                    "or python3 on PATH)")
    cache_dir: bpy.props.StringProperty(
        name="Cache Folder", subtype="DIR_PATH",
        description="Where prepared shapes are cached (empty: $DIFFUMATCH_CACHE or ~/.cache/diffumatch)")
    device: bpy.props.EnumProperty(name="Device", items=DEVICES, default="cpu",
                                   description="Default torch device of the engine")
    pip_arguments: bpy.props.StringProperty(
        name="Extra pip Arguments",
        description="Passed to pip when creating the engine environment (e.g. an --index-url for a CPU-only torch)")

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "engine_python")
        if not self.engine_python:
            try:
                py, origin = resolve_engine_python(context)
                col.label(text=f"Auto-detected: {py} ({origin})", icon="INFO")
            except runner.EngineError as exc:
                col.label(text=str(exc), icon="ERROR")
        row = col.row(align=True)
        row.operator(DIFFUMATCH_OT_check_engine.bl_idname, icon="CHECKMARK")
        row.operator(DIFFUMATCH_OT_create_engine_env.bl_idname, icon="CONSOLE")
        if CHECK["text"]:
            col.label(text=CHECK["text"])
        if SETUP.status:
            box = col.box()
            box.label(text=SETUP.status, icon="TIME" if SETUP.running else ("CHECKMARK" if SETUP.ok else "ERROR"))
            for line in SETUP.lines[-4:]:
                box.label(text=line[:160])
        col.prop(self, "pip_arguments")
        col.label(text=f"Environment folder: {managed_venv_dir()}")
        col.separator()
        col.prop(self, "cache_dir")
        col.prop(self, "device")


classes = (DIFFUMATCH_OT_create_engine_env, DIFFUMATCH_OT_check_engine, DIFFUMATCH_AP_preferences)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    if SETUP.proc is not None:
        try:
            SETUP.proc.terminate()
        except OSError:
            pass
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
