# SPDX-License-Identifier: GPL-3.0-or-later
"""Start and watch the engine process (no bpy here: testable with plain Python).

The engine runs as ``<python> -u -m diffumatch.service JOB.json`` with an argument list
(never a shell), the bundled engine first on PYTHONPATH. Two reader threads turn its
stdout (JSON lines) into events and keep the tail of its stderr for error reports.
"""
from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import threading
import time

ADDON_DIR = os.path.dirname(os.path.abspath(__file__))

#: Live engine processes (tests and the add-on's unregister() use this).
ACTIVE: "set[EngineProcess]" = set()


class EngineError(Exception):
    """The engine could not run or failed; the message is for the user."""


def bundled_engine_dir() -> str:
    """The folder that holds the ``diffumatch`` package shipped with the add-on."""
    for cand in (os.path.join(ADDON_DIR, "engine"), os.path.join(os.path.dirname(ADDON_DIR), "engine")):
        if os.path.isfile(os.path.join(cand, "diffumatch", "service.py")):
            return cand
    raise EngineError(f"the bundled engine is missing (looked for engine/diffumatch next to {ADDON_DIR}); "
                      "reinstall the extension")


def venv_python(venv_dir: str) -> str:
    if os.name == "nt":
        return os.path.join(venv_dir, "Scripts", "python.exe")
    return os.path.join(venv_dir, "bin", "python")


def _script_interpreter(script: str) -> str | None:
    """The interpreter named in a console script's shebang (``#!/path/python``)."""
    try:
        with open(script, "rb") as fh:
            first = fh.readline(400).decode("utf-8", "replace").strip()
    except OSError:
        return None
    if first.startswith("#!"):
        exe = first[2:].strip().split()[0] if first[2:].strip() else ""
        if os.path.isabs(exe) and os.path.isfile(exe):
            return exe
    return None


def engine_python_candidates(configured: str = "", managed_venv: str = "") -> list[tuple[str, str]]:
    """(path, where it came from), in the order they are tried."""
    out = []
    if configured:
        out.append((configured, "the add-on preferences"))
    env = os.environ.get("DIFFUMATCH_ENGINE_PYTHON")
    if env:
        out.append((env, "$DIFFUMATCH_ENGINE_PYTHON"))
    if managed_venv:
        out.append((venv_python(managed_venv), "the engine environment created by the add-on"))
    script = shutil.which("diffumatch")
    if script:
        exe = _script_interpreter(script)
        if exe:
            out.append((exe, f"the installed 'diffumatch' command ({script})"))
    for name in ("python3", "python"):
        exe = shutil.which(name)
        if exe:
            out.append((exe, f"'{name}' on PATH"))
            break
    return out


def find_engine_python(configured: str = "", managed_venv: str = "") -> tuple[str, str]:
    """The interpreter to run: the configured one (which must exist), else the first that exists."""
    if configured:
        if not os.path.isfile(configured):
            raise EngineError(f"the engine Python set in the preferences does not exist: {configured}")
        return configured, "the add-on preferences"
    for path, origin in engine_python_candidates("", managed_venv):
        if os.path.isfile(path):
            return path, origin
    raise EngineError("no engine Python found: set one in Preferences > Add-ons > DiffuMatch, "
                      "or press 'Create Engine Environment' there")


def engine_env(engine_dir: str, extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONHOME", None)  # Blender's own Python home must not leak into another interpreter
    env["PYTHONPATH"] = engine_dir + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("PYTHONIOENCODING", "utf-8")
    if extra:
        env.update(extra)
    return env


class EngineProcess:
    """One run of the engine service on a job file."""

    def __init__(self, python: str, job_path: str, engine_dir: str | None = None, env: dict | None = None):
        self.python = python
        self.job_path = job_path
        self.engine_dir = engine_dir or bundled_engine_dir()
        self.env_extra = env or {}
        self.proc: subprocess.Popen | None = None
        self.events: "queue.Queue[dict]" = queue.Queue()
        self.stderr_tail: list[str] = []
        self.last_error: dict | None = None
        self.final: dict | None = None
        self.stage = "Starting engine"
        self.fraction = 0.0
        self.cancelled = False
        self._threads: list[threading.Thread] = []

    # -------------------------------------------------------------- lifecycle

    def start(self) -> "EngineProcess":
        args = [self.python, "-u", "-m", "diffumatch.service", self.job_path]
        kwargs = {}
        if os.name == "nt":
            kwargs["creationflags"] = getattr(subprocess, "CREATE_NO_WINDOW", 0)
        else:
            kwargs["start_new_session"] = True  # Ctrl-C in Blender's terminal doesn't hit it twice
        try:
            self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, cwd=os.path.dirname(self.job_path),
                                         env=engine_env(self.engine_dir, self.env_extra), **kwargs)
        except OSError as exc:
            raise EngineError(f"cannot start the engine Python {self.python}: {exc.strerror or exc}") from exc
        ACTIVE.add(self)
        for target, stream in ((self._read_stdout, self.proc.stdout), (self._read_stderr, self.proc.stderr)):
            t = threading.Thread(target=target, args=(stream,), daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _read_stdout(self, stream):
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").strip()
            if not line:
                continue
            try:
                msg = json.loads(line)
                if not isinstance(msg, dict):
                    raise ValueError
            except ValueError:
                msg = {"log": line}
            self.events.put(msg)
        stream.close()

    def _read_stderr(self, stream):
        for raw in iter(stream.readline, b""):
            self.stderr_tail.append(raw.decode("utf-8", "replace").rstrip())
            del self.stderr_tail[:-40]
        stream.close()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def poll(self) -> list[dict]:
        """New events since the last call (updates stage / fraction / final / last_error)."""
        out = []
        while True:
            try:
                msg = self.events.get_nowait()
            except queue.Empty:
                break
            if "fraction" in msg:
                try:
                    self.fraction = float(msg["fraction"])
                except (TypeError, ValueError):
                    pass
            if "stage" in msg:
                self.stage = str(msg["stage"])
            if "error" in msg:
                self.last_error = msg
            if msg.get("stage") == "done":
                self.final = msg
            out.append(msg)
        return out

    def finished(self) -> bool:
        """True once the process has exited and its output has been read."""
        if self.proc is None or self.proc.poll() is None:
            return False
        for t in self._threads:
            t.join(timeout=2.0)
        self.poll()
        ACTIVE.discard(self)
        return True

    def cancel(self, grace: float = 3.0) -> None:
        """Stop the engine: SIGTERM, then SIGKILL after ``grace`` seconds."""
        self.cancelled = True
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                self.proc.terminate()
                self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=grace)
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=1.0)
        ACTIVE.discard(self)

    def wait(self, on_event=None, interval: float = 0.05) -> None:
        """Block until the engine exits, passing each event to ``on_event`` (background mode)."""
        try:
            while not self.finished():
                for msg in self.poll():
                    if on_event:
                        on_event(msg)
                time.sleep(interval)
            for msg in self.poll():
                if on_event:
                    on_event(msg)
        except BaseException:  # KeyboardInterrupt in Blender's terminal: the engine goes too
            self.cancel()
            raise

    # -------------------------------------------------------------- outcome

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode if self.proc else None

    def succeeded(self) -> bool:
        return self.returncode == 0 and self.final is not None

    def error_message(self) -> str:
        """What went wrong, in a sentence (call after :meth:`finished`)."""
        if self.cancelled:
            return "cancelled; the scene is unchanged"
        rc = self.returncode
        if self.last_error and self.last_error.get("error"):
            msg = str(self.last_error["error"])
            if self.last_error.get("kind") == "internal":
                msg = f"engine failed: {msg}"
            return msg
        if rc is not None and rc < 0:
            return f"the engine process was killed (signal {-rc}) before it finished"
        missing = [ln for ln in self.stderr_tail if "No module named" in ln]
        if missing:  # the engine could not even import its own package
            mod = missing[-1].split("No module named", 1)[1].strip(" '\"")
            return (f"the engine Python ({self.python}) lacks the module '{mod}': install the engine's "
                    "requirements into it, or press 'Create Engine Environment' in the add-on preferences")
        tail = " | ".join(line for line in self.stderr_tail[-6:] if line.strip())
        if rc == 0:
            return "the engine exited without a result" + (f": {tail}" if tail else "")
        return f"the engine exited with code {rc}" + (f": {tail}" if tail else "")


def terminate_all() -> None:
    for job in list(ACTIVE):
        job.cancel(grace=1.0)


def probe(python: str, engine_dir: str | None = None, timeout: float = 60.0) -> tuple[bool, str]:
    """Check that ``python`` can run the engine: (ok, a one-line report)."""
    code = ("import sys, importlib\n"
            "mods = ('numpy', 'scipy', 'torch', 'robust_laplacian')\n"
            "bad = []\n"
            "ver = {}\n"
            "for m in mods:\n"
            "    try:\n"
            "        ver[m] = getattr(importlib.import_module(m), '__version__', '?')\n"
            "    except Exception as e:\n"
            "        bad.append(m + ' (' + str(e) + ')')\n"
            "print(('MISSING ' + '; '.join(bad)) if bad else ('OK Python ' + sys.version.split()[0] + ', ' + "
            "', '.join(k + ' ' + str(v) for k, v in ver.items())))\n")
    try:
        r = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=timeout,
                           env=engine_env(engine_dir or bundled_engine_dir()), stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"cannot run {python}: {exc}"
    out = (r.stdout.strip().splitlines() or [""])[-1]
    if r.returncode == 0 and out.startswith("OK"):
        return True, out[3:]
    return False, out[len("MISSING "):] if out.startswith("MISSING") else (r.stderr.strip()[-300:] or out)


def pip_requirements(engine_dir: str | None = None) -> list[str]:
    """The engine's runtime requirements, from its bundled pyproject.toml."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Blender 4.2+ ships Python >= 3.11
        return ["torch", "numpy", "scipy", "robust-laplacian", "potpourri3d"]
    path = os.path.join(engine_dir or bundled_engine_dir(), "pyproject.toml")
    with open(path, "rb") as fh:
        deps = tomllib.load(fh)["project"]["dependencies"]
    return [d for d in deps if not d.lower().startswith(("matplotlib", "tqdm"))]
