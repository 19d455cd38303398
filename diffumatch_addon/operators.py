# SPDX-License-Identifier: GPL-3.0-or-later
"""Match Selected: selected (source) -> active (target), as Blender's Data Transfer does.

invoke() runs the engine in the background (modal, progress, Esc cancels); execute()
runs it synchronously (background mode ``-b``, scripts, the redo panel). Nothing in the
scene changes until the engine has finished successfully; then all results are written
in one go (one undo step), and a failure while writing undoes what was written.
"""
from __future__ import annotations

import json
import os
import time

import bpy

from . import exchange, runner
from .exchange import InputError

MODES = [("fast", "Fast", "Axiomatic zero-shot matching (resolvent mask): no learned weights, seconds per pair"),
         ("learned", "Fast, Learned Mask", "The quick mode with the mask distilled from the learned prior "
          "(Advanced: People and Animals, or People); seconds per pair"),
         ("full", "Full", "Full DiffuMatch with the learned spectral prior (slower, more robust)")]
#: the engine's shipped priors (diffumatch.prior.weights.SHIPPED_PRIORS)
PRIORS = [("people-animals", "People and Animals",
           "Learned from people and procedural four-legged animals: for characters and animals alike"),
          ("people", "People", "Learned from people alone (the earlier default)")]
DEVICE_ITEMS = [("DEFAULT", "Default", "The device set in the add-on preferences"),
                ("cpu", "CPU", ""), ("cuda", "CUDA", ""), ("mps", "Apple GPU", "")]


def orientation_notes(final: dict) -> list:
    """Short notes on what the engine's alignment and mirror check did (its 'done' message)."""
    notes = []
    if final.get("rotation_deg", 0.0) >= 1.0:
        notes.append(f"source turned {final['rotation_deg']:.0f} deg")
    if final.get("align_race_changed"):
        notes.append("runner-up orientation won")
    if final.get("align_turned"):
        notes.append("half-turn swap corrected")
    if final.get("mirror_fixed"):
        notes.append("mirrored map corrected")
    elif final.get("mirrored"):
        notes.append("map may be mirrored")
    return notes


class State:
    """What the panel shows about the running / last match (module-level, not saved)."""

    running = False
    stage = ""
    fraction = 0.0
    message = ""
    message_icon = "INFO"
    created: list = []
    last_job_dir = None  # kept only with $DIFFUMATCH_KEEP_JOB (debugging, tests)


def _tag_redraw():
    wm = bpy.context.window_manager
    for win in wm.windows if wm else ():
        for area in win.screen.areas:
            if area.type in ("VIEW_3D", "PREFERENCES"):
                area.tag_redraw()


class MatchJob:
    """One match from export to results; the operator drives it (modal or blocking)."""

    def __init__(self, op, context):
        self.op = op
        self.dir = None
        self.engine = None
        self.source, self.target = self.resolve_objects(op, context)
        self.names = (self.source.name, self.target.name)
        self.plan = self.make_plan(op, self.source, self.target, context)

    # ------------------------------------------------------------ validation

    @staticmethod
    def resolve_objects(op, context):
        if op.source or op.target:
            objs = []
            for role, name in (("source", op.source), ("target", op.target)):
                obj = bpy.data.objects.get(name) if name else None
                if obj is None:
                    raise InputError(f"no {role} object named '{name}'" if name else f"no {role} object given")
                objs.append(obj)
            source, target = objs
        else:
            selected = list(context.selected_objects)
            target = context.active_object
            if len(selected) < 2:
                raise InputError(f"select two mesh objects: the source, then the target (active); "
                                 f"{len(selected)} {'is' if len(selected) == 1 else 'are'} selected")
            if target is None or target not in selected:
                raise InputError("the target must be the active object: Ctrl-click it last")
            if len(selected) > 2:
                raise InputError(f"select exactly two mesh objects (source, then the active target); "
                                 f"{len(selected)} are selected")
            source = next(o for o in selected if o != target)
        if source == target:
            raise InputError(f"the source and the target are the same object '{source.name}'")
        for role, obj in (("source", source), ("target", target)):
            if obj.type != "MESH":
                raise InputError(f"the {role} '{obj.name}' is a {obj.type.lower()}, not a mesh")
        return source, target

    @staticmethod
    def make_plan(op, source, target, context) -> dict:
        sm = source.data
        plan = {"uv": None, "color": None, "color_domain": None, "vertex_groups": [], "arap": op.arap}
        if op.transfer_uv:
            name = op.uv_map or (sm.uv_layers.active.name if sm.uv_layers.active else "")
            if not sm.uv_layers:
                raise InputError(f"the source '{source.name}' has no UV map to transfer")
            if name not in sm.uv_layers:
                raise InputError(f"the source '{source.name}' has no UV map '{name}'")
            plan["uv"] = name
        if op.transfer_color:
            ca = sm.color_attributes
            name = op.color_attribute or (ca.active_color.name if ca.active_color else (ca[0].name if ca else ""))
            if not len(ca):
                raise InputError(f"the source '{source.name}' has no colour attribute to transfer")
            attr = ca.get(name)
            if attr is None:
                raise InputError(f"the source '{source.name}' has no colour attribute '{name}'")
            plan["color"], plan["color_domain"] = name, attr.domain
        if op.transfer_vertex_groups:
            if not source.vertex_groups:
                raise InputError(f"the source '{source.name}' has no vertex groups to transfer")
            plan["vertex_groups"] = [g.name for g in source.vertex_groups]
        plan["writes_target"] = bool(plan["uv"] or plan["color"] or plan["vertex_groups"])
        if not plan["writes_target"] and not plan["arap"]:
            raise InputError("nothing to do: tick UV Map, Colour, Vertex Groups or Reconstruct (ARAP)")
        depsgraph = context.evaluated_depsgraph_get()
        obj_eval, mesh = exchange.evaluated_mesh(target, depsgraph)
        try:
            evaluated = exchange.topology_counts(mesh)
        finally:
            obj_eval.to_mesh_clear()
        plan["target_topology"] = evaluated
        if plan["writes_target"] and evaluated != exchange.topology_counts(target.data):
            raise InputError(f"the target '{target.name}' has modifiers that change its topology "
                             f"({evaluated[0]} vertices evaluated, {len(target.data.vertices)} in its mesh): "
                             "apply them or turn them off to transfer onto it")
        return plan

    # ------------------------------------------------------------ export / run

    def start(self, context) -> None:
        op, plan = self.op, self.plan
        from .preferences import addon_prefs, resolve_engine_python

        python, _origin = resolve_engine_python(context)
        prefs = addon_prefs(context)
        t0 = time.perf_counter()
        depsgraph = context.evaluated_depsgraph_get()
        self.dir = exchange.new_job_dir()
        try:
            src = exchange.mesh_arrays(self.source, depsgraph, label="source", uv=plan["uv"], color=plan["color"],
                                       vertex_groups=plan["vertex_groups"])
            tgt = exchange.mesh_arrays(self.target, depsgraph, label="target")
            exchange.save_npz(os.path.join(self.dir, "source.npz"), src)
            exchange.save_npz(os.path.join(self.dir, "target.npz"), tgt)
            device = op.device if op.device != "DEFAULT" else (prefs.device if prefs else "cpu")
            cache = bpy.path.abspath(prefs.cache_dir) if prefs and prefs.cache_dir else ""
            job = {"format": 1, "source": "source.npz", "target": "target.npz", "output": "result.npz",
                   "source_name": self.source.name, "target_name": self.target.name,
                   "mode": op.method or op.mode, "seed": op.seed, "device": device, "cache_dir": cache,
                   "iterations": op.iterations, "align": op.align.lower(),
                   "align_full": op.align_full.lower(), "prior": op.prior,
                   "transfer": {"uv": bool(plan["uv"]), "color": plan["color_domain"],
                                "vertex_groups": plan["vertex_groups"]},
                   "arap": {"enabled": bool(plan["arap"]), "iterations": op.arap_iterations}}
            job_path = os.path.join(self.dir, "job.json")
            with open(job_path, "w", encoding="utf-8") as fh:
                json.dump(job, fh, indent=1)
            self.export_seconds = time.perf_counter() - t0
            self.engine = runner.EngineProcess(python, job_path).start()
        except BaseException:
            self.cleanup()
            raise

    def cleanup(self):
        if self.engine is not None and self.engine.running:
            self.engine.cancel()
        if self.dir and os.environ.get("DIFFUMATCH_KEEP_JOB"):
            State.last_job_dir = self.dir
        exchange.remove_job_dir(self.dir)
        self.dir = None

    # ------------------------------------------------------------ results

    def apply(self, context) -> list[str]:
        """Write the engine's results (all or nothing). Returns what was created."""
        t0 = time.perf_counter()
        source, target = bpy.data.objects.get(self.names[0]), bpy.data.objects.get(self.names[1])
        if source is None or target is None or target.type != "MESH":
            raise RuntimeError("the source or target was deleted or renamed while matching; nothing was changed")
        depsgraph = context.evaluated_depsgraph_get()
        obj_eval, mesh = exchange.evaluated_mesh(target, depsgraph)
        try:
            if exchange.topology_counts(mesh) != self.plan["target_topology"]:
                raise RuntimeError(f"the target '{target.name}' changed while matching; nothing was changed")
        finally:
            obj_eval.to_mesh_clear()
        res = exchange.load_results(os.path.join(self.dir, "result.npz"))
        plan = self.plan
        w = exchange.Writer()
        try:
            objects = [target] if plan["writes_target"] else []
            if plan["arap"]:
                recon = w.reconstruction(source, target, depsgraph, res["arap_verts"])
                for g in target.vertex_groups:  # the copied weights keep their groups' names
                    recon.vertex_groups.new(name=g.name)
                objects.append(recon)
            for obj in objects:
                if plan["uv"]:
                    w.uv(obj.data, res["uv"])
                if plan["color"]:
                    w.color(obj.data, res["color"], plan["color_domain"])
                if plan["vertex_groups"]:
                    w.vertex_groups(obj, res["vg_weights"], plan["vertex_groups"])
                obj.data.update()
        except BaseException:
            w.rollback()
            raise
        self.import_seconds = time.perf_counter() - t0
        return w.created


def _settings_props() -> dict:
    """Property definitions shared by the operator and the panel's scene settings."""
    ann = {}
    ann["mode"] = bpy.props.EnumProperty(name="Mode", items=MODES, default="fast")
    ann["transfer_uv"] = bpy.props.BoolProperty(name="UV Map", default=True,
                                                description="Transfer a UV map into a new map 'DiffuMatch_UV'")
    ann["uv_map"] = bpy.props.StringProperty(name="Source UV Map", description="Empty: the source's active UV map")
    ann["transfer_color"] = bpy.props.BoolProperty(
        name="Colour", default=False, description="Transfer a colour attribute into a new one 'DiffuMatch_Color'")
    ann["color_attribute"] = bpy.props.StringProperty(name="Source Colour",
                                                      description="Empty: the source's active colour attribute")
    ann["transfer_vertex_groups"] = bpy.props.BoolProperty(
        name="Vertex Groups", default=False,
        description="Transfer all vertex groups (same names; a suffix where the target has one already)")
    ann["arap"] = bpy.props.BoolProperty(
        name="Reconstruct (ARAP)", default=False,
        description="Add an object '<source>_in_<target>_topology': the target's mesh deformed into the source's shape")
    ann["arap_iterations"] = bpy.props.IntProperty(name="ARAP Iterations", default=20, min=1, max=500)
    ann["iterations"] = bpy.props.IntProperty(
        name="Full-Mode Steps", default=50, min=1, max=2000,
        description="Optimisation steps of the Full mode (the map settles by about 25 on benchmark pairs)")
    ann["align"] = bpy.props.EnumProperty(
        name="Align Orientation", default="AUTO",
        items=[("AUTO", "Auto", "Estimate a rigid rotation of the source first, for meshes that are not oriented "
                                "alike (in Full mode by short trial runs: slower)"),
               ("REFINE", "Refine", "Keep the objects' world orientation and only refine it by small turns: for "
                                    "meshes that already face roughly the same way; it never turns the source "
                                    "front to back"),
               ("NONE", "None", "Trust the objects' world orientation")])
    ann["align_full"] = bpy.props.EnumProperty(
        name="Full-Mode Alignment", default="FAST",
        description="How Auto alignment picks the rotation in Full mode",
        items=[("PROBES", "Trial Runs", "Short trial runs of the optimiser from each likely rotation, the close "
                                        "ones run to the end: about 3x one match"),
               ("FAST", "Fast Mode's", "The Learned Mask mode's alignment, then one optimisation from its "
                                       "rotation: about 1.6x one match; of the three the best on the rotated "
                                       "SCAPE people in unrelated poses, a little behind Both on FAUST and TOSCA"),
               ("POOLED", "Both", "The trial runs, then the Learned Mask mode's alignment; where the two "
                                  "disagree, its rotation is run to the end too and the match that reaches more "
                                  "of the source is kept: about 3x one match, the most accurate of the three "
                                  "on the rotated FAUST and TOSCA pairs measured")])
    ann["prior"] = bpy.props.EnumProperty(name="Learned Prior", items=PRIORS, default="people-animals",
                                          description="The learned prior of the Learned Mask and Full modes")
    ann["seed"] = bpy.props.IntProperty(name="Seed", default=0, min=0, description="Seed of the random features")
    ann["device"] = bpy.props.EnumProperty(name="Device", items=DEVICE_ITEMS, default="DEFAULT")
    return ann


SETTING_NAMES = ("mode", "transfer_uv", "uv_map", "transfer_color", "color_attribute", "transfer_vertex_groups",
                 "arap", "arap_iterations", "iterations", "align", "align_full", "prior", "seed", "device")


class DIFFUMATCH_PG_settings(bpy.types.PropertyGroup):
    __annotations__ = _settings_props()


class DIFFUMATCH_OT_match_selected(bpy.types.Operator):
    """Match the selected mesh (source) to the active one (target) and transfer data onto the target"""
    bl_idname = "diffumatch.match_selected"
    bl_label = "Match Selected"
    bl_options = {"REGISTER", "UNDO"}

    __annotations__ = {
        **_settings_props(),
        "source": bpy.props.StringProperty(name="Source", description="Source object (empty: the selected one)"),
        "target": bpy.props.StringProperty(name="Target", description="Target object (empty: the active one)"),
        "method": bpy.props.StringProperty(name="Engine Method", options={"HIDDEN"},
                                           description="An engine method name overriding Mode (scripts, tests)"),
    }

    _timer = None
    _job = None

    @classmethod
    def poll(cls, context):
        if State.running:
            cls.poll_message_set("a match is already running (Esc cancels it)")
            return False
        if context.mode != "OBJECT":
            cls.poll_message_set("switch to Object Mode")
            return False
        return True

    def draw(self, context):  # the redo panel
        layout = self.layout
        layout.use_property_split = True
        for name in SETTING_NAMES:
            layout.prop(self, name)

    # ------------------------------------------------------------ helpers

    def _fail(self, msg: str):
        State.running = False
        State.message, State.message_icon = msg, "ERROR"
        self.report({"ERROR"}, f"DiffuMatch: {msg}")
        _tag_redraw()
        return {"CANCELLED"}

    def _prepare(self, context):
        State.created = []
        try:
            job = MatchJob(self, context)
            job.start(context)
        except (InputError, runner.EngineError) as exc:
            return None, self._fail(str(exc))
        except OSError as exc:
            return None, self._fail(f"cannot write the job files: {exc}")
        State.running, State.stage, State.fraction = True, "Starting engine", 0.0
        State.message, State.message_icon = f"Matching {job.names[0]} -> {job.names[1]}", "TIME"
        return job, None

    def _finish(self, context, job):
        """The engine has exited: apply its results or report why not."""
        try:
            eng = job.engine
            if not eng.succeeded():
                return self._fail(eng.error_message())
            try:
                created = job.apply(context)
            except Exception as exc:
                return self._fail(f"could not write the results: {exc}")
            State.running, State.fraction, State.stage = False, 1.0, "Done"
            State.created = created
            secs = eng.final.get("seconds", 0)
            notes = "".join(f", {n}" for n in orientation_notes(eng.final))
            State.message = f"{job.names[0]} -> {job.names[1]}: {secs:.1f} s{notes}"
            State.message_icon = "CHECKMARK"
            self.report({"INFO"}, f"DiffuMatch: created {', '.join(created)} "
                                  f"({eng.final.get('method', '')}, {secs:.1f} s{notes})")
            _tag_redraw()
            return {"FINISHED"}
        finally:
            job.cleanup()

    # ------------------------------------------------------------ synchronous

    def execute(self, context):
        job, failed = self._prepare(context)
        if failed:
            return failed
        last = [-1.0, ""]

        def show(msg):
            if "fraction" in msg and (msg.get("stage") != last[1] or msg["fraction"] - last[0] >= 0.1):
                last[:] = [float(msg["fraction"]), msg.get("stage", "")]
                print(f"DiffuMatch: {100 * last[0]:3.0f}% {last[1]}", flush=True)

        try:
            job.engine.wait(show)
        except KeyboardInterrupt:
            job.cleanup()
            return self._fail("cancelled; the scene is unchanged")
        return self._finish(context, job)

    # ------------------------------------------------------------ modal

    def invoke(self, context, event):
        if bpy.app.background:  # no event loop: timers never tick
            return self.execute(context)
        job, failed = self._prepare(context)
        if failed:
            return failed
        self._job = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        self._status(context)
        return {"RUNNING_MODAL"}

    def _status(self, context, text=None):
        if context.workspace:
            context.workspace.status_text_set(text)
        _tag_redraw()

    def _end_modal(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._status(context, None)

    def modal(self, context, event):
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            self._end_modal(context)
            job.cleanup()
            job.engine.cancelled = True
            return self._fail("cancelled; the scene is unchanged")
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        eng = job.engine
        eng.poll()
        State.stage, State.fraction = eng.stage, eng.fraction
        context.window_manager.progress_update(int(100 * eng.fraction))
        self._status(context, f"DiffuMatch: {100 * eng.fraction:.0f}%  {eng.stage}   (Esc to cancel)")
        if eng.finished():
            self._end_modal(context)
            return self._finish(context, job)
        return {"PASS_THROUGH"}

    def cancel(self, context):  # Blender closes the window / file while running
        if self._job is not None:
            self._job.cleanup()
        State.running = False


classes = (DIFFUMATCH_PG_settings, DIFFUMATCH_OT_match_selected)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.diffumatch = bpy.props.PointerProperty(type=DIFFUMATCH_PG_settings)


def unregister():
    runner.terminate_all()
    State.running = False
    del bpy.types.Scene.diffumatch
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
