# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender-side overhead of one match on 50k-vertex meshes: export (evaluated meshes -> npz files)
and import (results npz -> UV map, colour attribute, vertex groups, ARAP object), without the engine.

Run: python bench_exchange.py -- OUT.json [N_VERTS]   (PyPI bpy, or blender -b -P)
"""
import json
import os
import sys
import tempfile
import time

import bpy
import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, ROOT)
import diffumatch_addon  # noqa: E402  (the add-on package from the source tree)
from diffumatch_addon import exchange  # noqa: E402

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
OUT = args[0]
N = int(args[1]) if len(args) > 1 else 50000


def sphere(name, location):
    rings = int(round(np.sqrt(N / 1.25)))
    segs = int(round(N / rings))
    bpy.ops.mesh.primitive_uv_sphere_add(segments=segs, ring_count=rings + 1, location=location)
    o = bpy.context.active_object
    o.name = name
    return o


def main():
    diffumatch_addon.register()
    try:
        src, tgt = sphere("Src", (0, 0, 0)), sphere("Tgt", (3, 0, 0))
        n = len(src.data.vertices)
        col = src.data.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
        col.data.foreach_set("color", np.random.default_rng(0).random(n * 4).astype(np.float32))
        for g in range(2):
            vg = src.vertex_groups.new(name=f"G{g}")
            vg.add(list(range(g, n, 2)), 0.5, "REPLACE")
        dg = bpy.context.evaluated_depsgraph_get()
        tmp = tempfile.mkdtemp(prefix="dmbench-")
        timings = {}

        t0 = time.perf_counter()
        a = exchange.mesh_arrays(src, dg, label="source", uv="UVMap", color="Col")
        b = exchange.mesh_arrays(tgt, dg, label="target")
        exchange.save_npz(os.path.join(tmp, "source.npz"), a)
        exchange.save_npz(os.path.join(tmp, "target.npz"), b)
        timings["export_uv_color"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        exchange.mesh_arrays(src, dg, label="source", vertex_groups=["G0", "G1"])
        timings["export_vertex_groups_extra"] = time.perf_counter() - t0

        n_t, n_l = len(tgt.data.vertices), len(tgt.data.loops)
        rng = np.random.default_rng(1)
        np.savez(os.path.join(tmp, "result.npz"), p2p=np.arange(n_t), uv=rng.random((n_l, 2)).astype(np.float32),
                 color=rng.random((n_t, 4)).astype(np.float32), vg_weights=rng.random((n_t, 2)).astype(np.float32),
                 arap_verts=b["verts"] + 0.01)
        t0 = time.perf_counter()
        res = exchange.load_results(os.path.join(tmp, "result.npz"))
        w = exchange.Writer()
        rec = w.reconstruction(src, tgt, dg, res["arap_verts"])
        for o in (tgt, rec):
            w.uv(o.data, res["uv"])
            w.color(o.data, res["color"], "POINT")
            o.data.update()
        timings["import_uv_color_arap"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        w.vertex_groups(tgt, res["vg_weights"], ["G0", "G1"])
        timings["import_vertex_groups_extra"] = time.perf_counter() - t0
        timings = {k: round(v, 3) for k, v in timings.items()}
        timings["total_uv_color_arap"] = round(timings["export_uv_color"] + timings["import_uv_color_arap"], 3)
        report = {"vertices": [n, n_t], "loops": n_l, "bpy": bpy.app.version_string, "seconds": timings}
        print(json.dumps(report))
        with open(OUT, "w") as fh:
            json.dump(report, fh, indent=1)
    finally:
        diffumatch_addon.unregister()


main()
