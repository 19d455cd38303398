# SPDX-License-Identifier: GPL-3.0-or-later
"""Checks of the installed extension inside Blender, in background mode.

Run: BLENDER_USER_RESOURCES=<tmp> python addon_checks.py -- ZIP ENGINE_PYTHON OUT.json
(or ``blender -b --factory-startup -P addon_checks.py -- ...``). Installs the built zip
through Blender's extensions API, then runs every case and writes
{case: {"ok": bool, "detail": str}} to OUT.json. Cases use small primitives and the
engine's quick "spatial-nearest" method unless they test the real pipeline.
"""
import atexit
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback

import bpy
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as c  # noqa: E402

ZIP, ENGINE_PY, OUT = c.script_args()[:3]
os.environ["DIFFUMATCH_KEEP_JOB"] = "1"  # the checks compare Blender's layers with the engine's files
# The kept job folders go under one root of this run's own, removed at the end, and at exit
# too, should the script stop outside a case (a failed install).
JOB_ROOT = tempfile.mkdtemp(prefix="diffumatch-checks-")
tempfile.tempdir = JOB_ROOT
atexit.register(shutil.rmtree, JOB_ROOT, True)
RESULTS = {}
QUICK = "spatial-nearest"


def case(fn):
    name = fn.__name__
    t0 = time.perf_counter()
    try:
        detail = fn() or ""
        RESULTS[name] = {"ok": True, "detail": detail}
    except Exception as exc:
        RESULTS[name] = {"ok": False, "detail": f"{exc.__class__.__name__}: {exc}\n{traceback.format_exc()}"}
    RESULTS[name]["seconds"] = round(time.perf_counter() - t0, 2)
    print(f"[addon_checks] {name}: {'ok' if RESULTS[name]['ok'] else 'FAILED'} ({RESULTS[name]['seconds']} s)",
          flush=True)
    with open(OUT, "w") as fh:
        json.dump(RESULTS, fh, indent=1)
    return fn


def monkey(name, location=(0, 0, 0), rotation=(0, 0, 0), scale=1.0):
    bpy.ops.mesh.primitive_monkey_add(location=location, rotation=rotation, size=2 * scale)
    o = bpy.context.active_object
    o.name = o.data.name = name
    return o


def pair(subdivide_target=False):
    """Source Suzanne (UVs, a point colour, two vertex groups) and a moved, rotated target."""
    c.clear_scene()
    src = monkey("Src")
    n = len(src.data.vertices)
    co = np.zeros(n * 3)
    src.data.vertices.foreach_get("co", co)
    co = co.reshape(n, 3)
    col = src.data.color_attributes.new("Gradient", "FLOAT_COLOR", "POINT")
    rgba = np.c_[(co - co.min(0)) / np.ptp(co, 0), np.ones(n)].astype(np.float32)
    col.data.foreach_set("color", rgba.ravel())
    left = src.vertex_groups.new(name="Left")
    left.add([i for i in range(n) if co[i, 0] > 0], 1.0, "REPLACE")
    top = src.vertex_groups.new(name="Top")
    for i in range(n):
        top.add([i], float(np.clip(co[i, 2] + 0.5, 0, 1)), "REPLACE")
    tgt = monkey("Tgt", location=(3, 0, 0), rotation=(0, 0, 0.3))
    if subdivide_target:
        mod = tgt.modifiers.new("Sub", "SUBSURF")
        mod.levels = 1
        bpy.context.view_layer.objects.active = tgt
        bpy.ops.object.modifier_apply(modifier="Sub")
    c.select(src, tgt)
    return src, tgt


def last_job():
    from bl_ext.user_default.diffumatch import operators

    return operators.State.last_job_dir


def layer(mesh, kind, name):
    if kind == "uv":
        d = mesh.uv_layers[name].data
        out = np.zeros(len(mesh.loops) * 2, dtype=np.float32)
        d.foreach_get("uv", out)
        return out.reshape(-1, 2)
    a = mesh.color_attributes[name]
    out = np.zeros(len(a.data) * 4, dtype=np.float32)
    a.data.foreach_get("color", out)
    return out.reshape(-1, 4)


def expect_failure(fn, needle, *, before=None):
    """``fn`` must raise with ``needle`` in the message and leave the scene as it was."""
    before = before or c.snapshot()
    try:
        fn()
    except RuntimeError as exc:
        msg = str(exc)
    else:
        raise AssertionError("the operator succeeded but should have failed")
    if needle.lower() not in msg.lower():
        raise AssertionError(f"message {msg!r} lacks {needle!r}")
    after = c.snapshot()
    if after != before:
        raise AssertionError(f"scene changed: {json.dumps(before)[:400]} != {json.dumps(after)[:400]}")
    return msg


def run(**kw):
    kw.setdefault("method", QUICK)
    return bpy.ops.diffumatch.match_selected(**kw)


# ---------------------------------------------------------------------------------- cases

dm = None


@case
def install():
    global dm
    dm = c.install_zip(ZIP)
    c.prefs().engine_python = ENGINE_PY
    assert hasattr(dm, "match") and bpy.types.Scene.diffumatch
    return dm.__name__


@case
def transfers_match_engine_output():
    src, tgt = pair(subdivide_target=True)
    result = run(transfer_uv=True, transfer_color=True, transfer_vertex_groups=True)
    assert result == {"FINISHED"}, result
    res = np.load(os.path.join(last_job(), "result.npz"))
    uv = layer(tgt.data, "uv", "DiffuMatch_UV")
    col = layer(tgt.data, "color", "DiffuMatch_Color")
    assert tgt.data.color_attributes["DiffuMatch_Color"].domain == "POINT"
    np.testing.assert_allclose(uv, res["uv"], atol=1e-6)
    np.testing.assert_allclose(col, res["color"], atol=1e-6)
    assert [g.name for g in tgt.vertex_groups] == ["Left", "Top"]
    w = np.zeros((len(tgt.data.vertices), 2))
    for v in tgt.data.vertices:
        for g in v.groups:
            w[v.index, g.group] = g.weight
    np.testing.assert_allclose(w, res["vg_weights"], atol=1e-6)
    # the user's layers are untouched and the source is unchanged
    assert [u.name for u in tgt.data.uv_layers] == ["UVMap", "DiffuMatch_UV"]
    assert "DiffuMatch_UV" not in src.data.uv_layers
    # the engine saw the evaluated meshes in world space
    exp = np.load(os.path.join(last_job(), "target.npz"))
    co = np.zeros(len(tgt.data.vertices) * 3)
    tgt.data.vertices.foreach_get("co", co)
    mw = np.array(tgt.matrix_world)
    world = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
    np.testing.assert_allclose(exp["verts"], world, atol=1e-5)
    # a second run adds new layers instead of overwriting the first
    assert run(transfer_uv=True, transfer_color=True) == {"FINISHED"}
    assert [u.name for u in tgt.data.uv_layers] == ["UVMap", "DiffuMatch_UV", "DiffuMatch_UV.001"]
    assert "DiffuMatch_Color.001" in tgt.data.color_attributes
    return f"{len(uv)} corner UVs, {len(col)} colours, 2 groups"


@case
def corner_colours_and_modifiers():
    src, tgt = pair()
    ca = src.data.color_attributes.new("Corners", "BYTE_COLOR", "CORNER")
    vals = np.random.default_rng(0).random((len(src.data.loops), 4)).astype(np.float32)
    ca.data.foreach_set("color", vals.ravel())
    # a deforming modifier on the source (read evaluated) and a scaled target transform
    bend = src.modifiers.new("Bend", "SIMPLE_DEFORM")
    bend.deform_method, bend.angle = "BEND", 0.5
    tgt.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    assert run(transfer_uv=False, transfer_color=True, color_attribute="Corners") == {"FINISHED"}
    res = np.load(os.path.join(last_job(), "result.npz"))
    a = tgt.data.color_attributes["DiffuMatch_Color"]
    assert a.domain == "CORNER" and len(a.data) == len(tgt.data.loops)
    np.testing.assert_allclose(layer(tgt.data, "color", "DiffuMatch_Color"), res["color"], atol=1e-6)
    exp = np.load(os.path.join(last_job(), "source.npz"))
    dg = bpy.context.evaluated_depsgraph_get()
    ev = src.evaluated_get(dg)
    co = np.array([ev.matrix_world @ v.co for v in ev.data.vertices])
    np.testing.assert_allclose(exp["verts"], co, atol=1e-5)
    assert not np.allclose(exp["verts"], np.array([v.co for v in src.data.vertices]), atol=1e-3)
    return "corner colours, evaluated source"


@case
def arap_object_has_target_topology():
    src, tgt = pair(subdivide_target=True)
    before = set(bpy.data.objects.keys())
    assert run(transfer_uv=True, arap=True, arap_iterations=5) == {"FINISHED"}
    new = set(bpy.data.objects.keys()) - before
    assert new == {"Src_in_Tgt_topology"}, new
    rec = bpy.data.objects["Src_in_Tgt_topology"]
    m, t = rec.data, tgt.data
    assert (len(m.vertices), len(m.loops), len(m.polygons)) == (len(t.vertices), len(t.loops), len(t.polygons))
    cv_m, cv_t = np.zeros(len(m.loops), int), np.zeros(len(t.loops), int)
    m.loops.foreach_get("vertex_index", cv_m)
    t.loops.foreach_get("vertex_index", cv_t)
    assert (cv_m == cv_t).all()
    res = np.load(os.path.join(last_job(), "result.npz"))
    co = np.zeros(len(m.vertices) * 3)
    m.vertices.foreach_get("co", co)
    np.testing.assert_allclose(co.reshape(-1, 3) @ np.array(rec.matrix_world)[:3, :3].T, res["arap_verts"],
                               atol=1e-4)
    assert "DiffuMatch_UV" in m.uv_layers  # the copy carries the transfer too
    # it lands near the source (in world space), not on the target
    src_c = np.array([v.co for v in src.data.vertices]).mean(0)
    assert np.linalg.norm(co.reshape(-1, 3).mean(0) - src_c) < 0.5
    return f"{len(m.vertices)} vertices"


@case
def undo_removes_result():
    src, tgt = pair()
    bpy.ops.ed.undo_push(message="before match")
    assert run(transfer_uv=True, arap=True, arap_iterations=2) == {"FINISHED"}
    assert "DiffuMatch_UV" in bpy.data.objects["Tgt"].data.uv_layers
    # operators called from Python push no undo step of their own (a button press does):
    # push the step the UI would, then one undo must remove everything the match made
    bpy.ops.ed.undo_push(message="Match Selected")
    bpy.ops.ed.undo()
    tgt = bpy.data.objects["Tgt"]
    assert "DiffuMatch_UV" not in tgt.data.uv_layers, [u.name for u in tgt.data.uv_layers]
    assert "Src_in_Tgt_topology" not in bpy.data.objects
    return "one undo step removed the UV map and the ARAP object"


@case
def loose_parts_and_ngons():
    c.clear_scene()
    verts, faces = [], []

    def add_part(offset, n_ring=7):
        base = len(verts)
        ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
        for z in (0.0, 1.0):
            verts.extend([(np.cos(a) + offset, np.sin(a), z) for a in ang])
        faces.append(list(range(base, base + n_ring)))  # n-gon cap
        faces.append(list(range(base + 2 * n_ring - 1, base + n_ring - 1, -1)))
        for i in range(n_ring):
            j = (i + 1) % n_ring
            faces.append([base + i, base + j, base + n_ring + j, base + n_ring + i])

    add_part(0.0)
    add_part(3.0, 9)
    verts.append((10.0, 10.0, 10.0))  # a loose vertex
    objs = []
    for name, shift in (("PartsA", 0.0), ("PartsB", 0.2)):
        me = bpy.data.meshes.new(name)
        me.from_pydata([(x + shift, y, z) for x, y, z in verts], [], faces)
        me.uv_layers.new(name="UVMap")
        me.update()
        o = bpy.data.objects.new(name, me)
        bpy.context.scene.collection.objects.link(o)
        objs.append(o)
    c.select(*objs)
    assert run(transfer_uv=True, arap=True, arap_iterations=3) == {"FINISHED"}
    assert "DiffuMatch_UV" in objs[1].data.uv_layers
    assert run(method="ini-zoomout-resolvent", transfer_uv=True) == {"FINISHED"}
    return f"{len(faces)} polygons (4 n-gons), 2 parts + a loose vertex"


def _demo_objects():
    c.clear_scene()
    src, tgt = monkey("A"), monkey("B", location=(3, 0, 0), rotation=(0.2, 0, 0.4), scale=1.3)
    c.select(src, tgt)
    return src, tgt


@case
def python_api():
    src, tgt = _demo_objects()
    created = dm.match(src, tgt, uv="UVMap", method="ini-zoomout-resolvent")
    assert created == ["UV map 'DiffuMatch_UV' on 'B'"], created
    try:
        dm.match(src, src)
    except dm.DiffuMatchError as exc:
        assert "same object" in str(exc)
    else:
        raise AssertionError("matching an object to itself succeeded")
    return repr(created)


@case
def learned_mask_mode():
    # the panel's "Fast, Learned Mask" runs the engine's fast mode (the shipped prior's mask)
    src, tgt = pair()
    assert run(mode="learned", method="", transfer_uv=True, align="NONE", align_full="FAST") == {"FINISHED"}
    with open(os.path.join(last_job(), "job.json")) as fh:
        job = json.load(fh)
    assert job["mode"] == "learned" and job["align_full"] == "fast"  # passed on; only the full mode reads it
    assert run(mode="learned", method="", transfer_uv=True, align="NONE", align_full="POOLED") == {"FINISHED"}
    with open(os.path.join(last_job(), "job.json")) as fh:
        assert json.load(fh)["align_full"] == "pooled"
    assert "DiffuMatch_UV" in tgt.data.uv_layers
    return "ini-zoomout-diffmask"


# ---------------------------------------------------------------------- bad input cases


@case
def one_object_selected():
    src, tgt = pair()
    c.select(None, tgt)
    return expect_failure(lambda: run(), "select two mesh objects")


@case
def same_object_twice():
    src, tgt = pair()
    return expect_failure(lambda: run(source="Tgt", target="Tgt"), "same object")


@case
def non_mesh_object():
    src, tgt = pair()
    curve = bpy.data.curves.new("Crv", "CURVE")
    cobj = bpy.data.objects.new("Crv", curve)
    bpy.context.scene.collection.objects.link(cobj)
    c.select(cobj, tgt)
    msg = expect_failure(lambda: run(), "not a mesh")
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    c.select(src, empty)
    return msg + " | " + expect_failure(lambda: run(), "not a mesh")


@case
def empty_mesh():
    src, tgt = pair()
    me = bpy.data.meshes.new("Nothing")
    o = bpy.data.objects.new("Nothing", me)
    bpy.context.scene.collection.objects.link(o)
    c.select(src, o)
    return expect_failure(lambda: run(transfer_uv=False, arap=True), "empty mesh")


@case
def nan_coordinates():
    src, tgt = pair()
    src.data.vertices[3].co = (float("nan"), 0.0, 0.0)
    return expect_failure(lambda: run(), "NaN")


@case
def nothing_to_transfer():
    src, tgt = pair()
    return expect_failure(lambda: run(transfer_uv=False), "nothing to do")


@case
def missing_layers():
    src, tgt = pair()
    m1 = expect_failure(lambda: run(transfer_uv=True, uv_map="NoSuchMap"), "no UV map")
    src.vertex_groups.clear()
    return m1 + " | " + expect_failure(lambda: run(transfer_vertex_groups=True), "no vertex groups")


@case
def topology_changing_target_modifier():
    src, tgt = pair()
    tgt.modifiers.new("Sub", "SUBSURF")
    msg = expect_failure(lambda: run(transfer_uv=True), "change its topology")
    # the reconstruction alone is a new object, so it works on the evaluated target
    assert run(transfer_uv=False, arap=True, arap_iterations=2) == {"FINISHED"}
    rec = bpy.data.objects["Src_in_Tgt_topology"]
    assert len(rec.data.vertices) > len(tgt.data.vertices)
    return msg


@case
def engine_interpreter_missing():
    src, tgt = pair()
    c.prefs().engine_python = "/nonexistent/bin/python3"
    try:
        return expect_failure(lambda: run(), "does not exist")
    finally:
        c.prefs().engine_python = ENGINE_PY


@case
def engine_lacks_dependencies():
    src, tgt = pair()
    c.prefs().engine_python = sys.executable  # Blender's own Python: no torch / scipy here
    try:
        return expect_failure(lambda: run(), "lacks")
    finally:
        c.prefs().engine_python = ENGINE_PY


@case
def engine_killed_mid_run():
    from bl_ext.user_default.diffumatch import runner

    src, tgt = pair()
    killed = []

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline:
            for job in list(runner.ACTIVE):
                if job.fraction > 0 and job.pid:  # the engine has started working
                    os.kill(job.pid, signal.SIGKILL)
                    killed.append(job.pid)
                    return
            time.sleep(0.02)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    msg = expect_failure(lambda: run(method="ini-zoomout-resolvent"), "killed")
    t.join(5)
    assert killed, "the engine was never seen running"
    return msg


@case
def unknown_mode_is_reported():
    src, tgt = pair()
    return expect_failure(lambda: run(method="no-such-method"), "not available")


# ---------------------------------------------------------------------------------- done

print(json.dumps({k: v["ok"] for k, v in RESULTS.items()}))
with open(OUT, "w") as fh:
    json.dump(RESULTS, fh, indent=1)
tempfile.tempdir = None
shutil.rmtree(JOB_ROOT, ignore_errors=True)
