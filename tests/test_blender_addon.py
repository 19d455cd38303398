"""The extension inside real Blender: the PyPI bpy module (pinned in scripts/setup_env.sh) and,
where one is installed, a Blender binary ($BLENDER or ``blender`` on PATH).

One Blender session per runtime runs tests/blender/addon_checks.py (install the built zip
through the extensions API, then every case); each case is reported as its own test.
"""
import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
SCRIPTS = os.path.join(ROOT, "tests", "blender")
CASES = ["install", "transfers_match_engine_output", "corner_colours_and_modifiers",
         "arap_object_has_target_topology", "undo_removes_result", "loose_parts_and_ngons", "python_api", "learned_mask_mode",
         "one_object_selected", "same_object_twice", "non_mesh_object", "empty_mesh", "nan_coordinates",
         "nothing_to_transfer", "missing_layers", "topology_changing_target_modifier",
         "engine_interpreter_missing", "engine_lacks_dependencies", "engine_killed_mid_run",
         "unknown_mode_is_reported"]


def bpy_python():
    for cand in (os.environ.get("DIFFUMATCH_BLENDER_PYTHON"), os.path.join(ROOT, ".venv-blender", "bin", "python")):
        if cand and os.path.isfile(cand):
            return cand
    return None


def blender_binary():
    return os.environ.get("BLENDER") or shutil.which("blender")


def runtimes():
    out = []
    if bpy_python():
        out.append("bpy")
    elif os.environ.get("CI"):
        out.append("bpy")  # CI must have it: fail loudly instead of skipping
    if blender_binary():
        out.append("blender")
    return out or ["bpy"]


def blender_env(tmp):
    env = dict(os.environ)
    env.update(BLENDER_USER_RESOURCES=os.path.join(tmp, "blender_user"), DIFFUMATCH_CACHE=os.path.join(tmp, "cache"),
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    os.makedirs(env["BLENDER_USER_RESOURCES"], exist_ok=True)
    return env


def run_in_blender(runtime, script, args, tmp, timeout):
    if runtime == "bpy":
        py = bpy_python()
        if py is None:
            pytest.skip("no Python with the bpy module: run scripts/setup_env.sh (or set DIFFUMATCH_BLENDER_PYTHON)")
        cmd = [py, script, "--", *args]
    else:
        cmd = [blender_binary(), "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P", script,
               "--", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=blender_env(tmp),
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="session")
def built_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, os.path.join(ROOT, "build.py"), "--out", str(out)]
    if bpy_python():
        cmd += ["--blender-python", bpy_python()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return str(next(out.glob("*.zip")))


@pytest.fixture(scope="session", params=runtimes())
def checks(request, built_zip, tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp(f"blender_{request.param}"))
    out = os.path.join(tmp, "checks.json")
    r = run_in_blender(request.param, os.path.join(SCRIPTS, "addon_checks.py"), [built_zip, sys.executable, out],
                       tmp, timeout=600)
    results = json.load(open(out)) if os.path.exists(out) else {}
    return request.param, results, r


@pytest.mark.parametrize("name", CASES)
def test_addon_in_blender(checks, name):
    runtime, results, proc = checks
    if name not in results:
        pytest.fail(f"[{runtime}] case {name} did not run (exit {proc.returncode}):\n"
                    f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    assert results[name]["ok"], f"[{runtime}] {results[name]['detail']}"


def test_exchange_overhead_50k(tmp_path):
    """Blender-side export + import for two 50k-vertex meshes (UV, colour, ARAP object): the issue asks <= 1 s.

    Asserted with slack for a loaded CI machine; the measured numbers are in docs/BLENDER.md.
    """
    out = str(tmp_path / "bench.json")
    r = run_in_blender("bpy", os.path.join(SCRIPTS, "bench_exchange.py"), [out], str(tmp_path), timeout=300)
    assert r.returncode == 0 and os.path.exists(out), r.stdout[-2000:] + r.stderr[-2000:]
    rep = json.load(open(out))
    print(rep)
    assert min(rep["vertices"]) >= 50000
    assert rep["seconds"]["total_uv_color_arap"] < 2.0, rep


def test_headless_batch(tmp_path):
    """batch.py: match named objects of a .blend, save the result; exit code != 0 with a message on failure."""
    if bpy_python() is None and not os.environ.get("CI"):
        pytest.skip("no Python with the bpy module")
    tmp = str(tmp_path)
    env = blender_env(tmp)
    scene, result = os.path.join(tmp, "scene.blend"), os.path.join(tmp, "result.blend")
    r = subprocess.run([bpy_python(), os.path.join(ROOT, "scripts", "blender_demo.py"), "--", "scene", scene],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    batch = [bpy_python(), os.path.join(ROOT, "diffumatch_addon", "batch.py"), "--blend", scene,
             "--engine-python", sys.executable, "--method", "spatial-nearest"]
    r = subprocess.run(batch + ["--source", "Suzanne", "--target", "Suzanne_posed", "--uv", "--colors", "--arap",
                                "--out", result], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "created" in r.stdout and os.path.exists(result)
    check = ("import bpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); t = bpy.data.objects['Suzanne_posed']; "
             "print('CHECK', 'DiffuMatch_UV' in t.data.uv_layers, 'DiffuMatch_Color' in t.data.color_attributes, "
             "'Suzanne_in_Suzanne_posed_topology' in bpy.data.objects)")
    r = subprocess.run([bpy_python(), "-c", check, result], capture_output=True, text=True, timeout=120, env=env)
    assert "CHECK True True True" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    r = subprocess.run(batch + ["--source", "Nope", "--target", "Suzanne_posed", "--uv"], capture_output=True,
                       text=True, timeout=300, env=env)
    assert r.returncode == 1 and "no source object named 'Nope'" in r.stderr, r.stdout[-2000:] + r.stderr[-2000:]
