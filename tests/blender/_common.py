# SPDX-License-Identifier: GPL-3.0-or-later
"""Helpers for scripts that run inside Blender (the PyPI bpy module or ``blender -b -P``)."""
import atexit
import os
import sys

import bpy

MODULE = "bl_ext.user_default.diffumatch"


def script_args() -> list:
    """Arguments after ``--`` (blender -P) or after the script (python script.py)."""
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def install_zip(path: str):
    """Install and enable the built extension through Blender's extensions API; returns the module."""
    import addon_utils
    import importlib

    if not os.environ.get("BLENDER_USER_RESOURCES"):
        raise SystemExit("set BLENDER_USER_RESOURCES to a temporary folder before installing")
    bpy.ops.extensions.package_install_files(filepath=path, repo="user_default", enable_on_install=True)
    # the operator reports FINISHED even when it installed nothing: check the result
    if not hasattr(bpy.ops.diffumatch, "match_selected") or MODULE not in bpy.context.preferences.addons:
        raise SystemExit(f"installing {path} did not register the add-on")
    try:
        bpy.ops.diffumatch.match_selected.get_rna_type()
    except KeyError:
        raise SystemExit(f"installing {path} did not register diffumatch.match_selected")
    atexit.register(lambda: addon_utils.disable(MODULE))  # bpy 4.2/4.5 hang on exit otherwise
    return importlib.import_module(MODULE)


def prefs():
    return bpy.context.preferences.addons[MODULE].preferences


def clear_scene():
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    for m in list(bpy.data.meshes):
        bpy.data.meshes.remove(m)
    for c in list(bpy.data.curves):
        bpy.data.curves.remove(c)


def select(source, target):
    bpy.context.view_layer.update()
    for o in bpy.context.view_layer.objects:
        if o is not None:
            o.select_set(False)
    for o in (source, target):
        if o is not None:
            o.select_set(True)
    bpy.context.view_layer.objects.active = target


def snapshot():
    """Everything a failed match must leave alone."""
    import numpy as np

    out = {"objects": sorted(bpy.data.objects.keys()), "meshes": sorted(bpy.data.meshes.keys())}
    for o in bpy.data.objects:
        entry = {"type": o.type, "groups": [g.name for g in o.vertex_groups]}
        if o.type == "MESH":
            m = o.data
            co = np.zeros(len(m.vertices) * 3)
            m.vertices.foreach_get("co", co)
            entry.update(uv=[u.name for u in m.uv_layers], attrs=sorted(a.name for a in m.attributes),
                         n=(len(m.vertices), len(m.loops), len(m.polygons)),
                         co=float(np.nan_to_num(co, nan=1234.5).sum()))
        out[o.name] = entry
    return out
