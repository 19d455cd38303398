# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender <-> engine data exchange: export evaluated meshes as arrays, write results back.

Everything here moves arrays with ``foreach_get`` / ``foreach_set``; the only Python
loops are over vertex-group memberships (Blender has no bulk API for those). No
matching math lives here: the engine computes every value that is written.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

UV_NAME = "DiffuMatch_UV"
COLOR_NAME = "DiffuMatch_Color"


class InputError(Exception):
    """Bad input, found before anything was changed; the message is for the user."""


# ------------------------------------------------------------------ reading


def evaluated_mesh(obj, depsgraph):
    """(evaluated object, its temporary mesh); call ``obj_eval.to_mesh_clear()`` when done."""
    obj_eval = obj.evaluated_get(depsgraph)
    return obj_eval, obj_eval.to_mesh()


def topology_counts(mesh) -> tuple[int, int, int]:
    return len(mesh.vertices), len(mesh.loops), len(mesh.polygons)


def _get(seq, attr, n, dtype, width=1):
    arr = np.empty(n * width, dtype=dtype)
    if n:
        seq.foreach_get(attr, arr)
    return arr.reshape(n, width) if width > 1 else arr


def mesh_arrays(obj, depsgraph, *, label: str, uv: str | None = None, color: str | None = None,
                vertex_groups: list[str] | None = None) -> dict:
    """The arrays the engine reads (see diffumatch.service): evaluated mesh, world space.

    Args:
        uv / color: names of the layers to export with it (source only).
        vertex_groups: names of the object's vertex groups to export as dense weights.
    Raises:
        InputError: empty mesh, NaN coordinates, missing layer.
    """
    obj_eval, mesh = evaluated_mesh(obj, depsgraph)
    try:
        n_v, n_l, n_p = topology_counts(mesh)
        if n_v == 0:
            raise InputError(f"'{obj.name}' ({label}) is an empty mesh: it has no vertices")
        if n_p == 0:
            raise InputError(f"'{obj.name}' ({label}) has no faces (only vertices or edges)")
        co = _get(mesh.vertices, "co", n_v, np.float32, 3).astype(np.float64)
        mw = np.array(obj_eval.matrix_world, dtype=np.float64)
        verts = co @ mw[:3, :3].T + mw[:3, 3]
        if not np.isfinite(verts).all():
            bad = int(np.count_nonzero(~np.isfinite(verts).all(axis=1)))
            raise InputError(f"'{obj.name}' ({label}) has {bad} vertices with NaN or infinite coordinates")
        out = {
            "verts": verts,
            "loop_start": _get(mesh.polygons, "loop_start", n_p, np.int32),
            "loop_total": _get(mesh.polygons, "loop_total", n_p, np.int32),
            "corner_verts": _get(mesh.loops, "vertex_index", n_l, np.int32),
        }
        mesh.calc_loop_triangles()
        n_t = len(mesh.loop_triangles)
        out["tris"] = _get(mesh.loop_triangles, "vertices", n_t, np.int32, 3)
        out["tri_loops"] = _get(mesh.loop_triangles, "loops", n_t, np.int32, 3)
        out["tri_polys"] = _get(mesh.loop_triangles, "polygon_index", n_t, np.int32)
        if uv is not None:
            layer = mesh.uv_layers.get(uv)
            if layer is None:
                raise InputError(f"'{obj.name}' has no UV map '{uv}'")
            out["uv"] = _get(layer.data, "uv", n_l, np.float32, 2)
        if color is not None:
            attr = mesh.color_attributes.get(color)
            if attr is None:
                raise InputError(f"'{obj.name}' has no colour attribute '{color}'")
            n = n_v if attr.domain == "POINT" else n_l
            out["color"] = _get(attr.data, "color", n, np.float32, 4)
        if vertex_groups:
            out["vg_weights"] = vertex_group_weights(obj, mesh, vertex_groups)
        return out
    finally:
        obj_eval.to_mesh_clear()


def vertex_group_weights(obj, mesh, names: list[str]) -> np.ndarray:
    """(n, g) dense weights of the named groups on ``mesh`` (an evaluated mesh of ``obj``)."""
    col = {obj.vertex_groups[name].index: j for j, name in enumerate(names)}
    w = np.zeros((len(mesh.vertices), len(names)), dtype=np.float32)
    for v in mesh.vertices:
        for g in v.groups:
            j = col.get(g.group)
            if j is not None:
                w[v.index, j] = g.weight
    return w


def save_npz(path: str, arrays: dict) -> None:
    # uncompressed: writing 50k-vertex meshes must stay far below a second
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def load_results(path: str) -> dict:
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


# ------------------------------------------------------------------ writing


def unique_name(existing, base: str) -> str:
    """``base``, or ``base.001``, ``base.002``... whichever is not in ``existing``."""
    names = set(existing)
    if base not in names:
        return base
    i = 1
    while f"{base}.{i:03d}" in names:
        i += 1
    return f"{base}.{i:03d}"


class Writer:
    """Applies results to the scene and remembers what it made, so a failure undoes it all."""

    def __init__(self):
        self._undo = []
        self.created = []  # human-readable list for the report

    def rollback(self):
        for fn in reversed(self._undo):
            try:
                fn()
            except Exception:  # best effort: keep undoing the rest
                pass
        self._undo.clear()
        self.created.clear()

    def uv(self, mesh, values: np.ndarray, base: str = UV_NAME) -> str:
        _check_len(values, len(mesh.loops), "UV")
        name = unique_name([u.name for u in mesh.uv_layers], base)
        layer = mesh.uv_layers.new(name=name, do_init=False)
        if layer is None:
            raise RuntimeError(f"Blender refused a new UV map on '{mesh.name}' (at most 8 UV maps per mesh)")
        name = layer.name
        self._undo.append(lambda: mesh.uv_layers.remove(mesh.uv_layers[name]))
        layer.data.foreach_set("uv", np.ascontiguousarray(values, dtype=np.float32).ravel())
        self.created.append(f"UV map '{name}' on '{mesh.name}'")
        return name

    def color(self, mesh, values: np.ndarray, domain: str, base: str = COLOR_NAME) -> str:
        _check_len(values, len(mesh.vertices) if domain == "POINT" else len(mesh.loops), "colour")
        name = unique_name([a.name for a in mesh.attributes], base)
        attr = mesh.color_attributes.new(name=name, type="FLOAT_COLOR", domain=domain)
        name = attr.name
        self._undo.append(lambda: mesh.color_attributes.remove(mesh.color_attributes[name]))
        attr.data.foreach_set("color", np.ascontiguousarray(values, dtype=np.float32).ravel())
        self.created.append(f"colour attribute '{name}' on '{mesh.name}'")
        return name

    def vertex_groups(self, obj, weights: np.ndarray, names: list[str], threshold: float = 0.0) -> list[str]:
        """New groups on ``obj`` (the source's names; a suffix where the target already has one)."""
        _check_len(weights, len(obj.data.vertices), "vertex-group")
        made = []
        for j, base in enumerate(names):
            name = base if base not in obj.vertex_groups else unique_name([g.name for g in obj.vertex_groups],
                                                                           f"{base}_DiffuMatch")
            vg = obj.vertex_groups.new(name=name)
            name = vg.name
            self._undo.append(lambda n=name: obj.vertex_groups.remove(obj.vertex_groups[n]))
            w = weights[:, j]
            idx = np.flatnonzero(w > threshold)
            levels, inverse = np.unique(w[idx], return_inverse=True)
            if len(levels) * 4 < len(idx):  # masks, few distinct weights: one call per weight
                order = np.argsort(inverse, kind="stable")
                bounds = np.searchsorted(inverse[order], np.arange(len(levels) + 1))
                for k, level in enumerate(levels.tolist()):
                    vg.add(idx[order[bounds[k]:bounds[k + 1]]].tolist(), level, "REPLACE")
            else:
                for i, wi in zip(idx.tolist(), w[idx].tolist()):
                    vg.add((i,), wi, "REPLACE")
            made.append(name)
        if made:
            self.created.append(f"vertex groups {', '.join(made)} on '{obj.name}'")
        return made

    def reconstruction(self, source, target, depsgraph, verts_world: np.ndarray, collection=None):
        """New object ``<source>_in_<target>_topology``: the target's evaluated mesh on the source's shape."""
        tgt_eval = target.evaluated_get(depsgraph)
        mesh = bpy.data.meshes.new_from_object(tgt_eval, preserve_all_data_layers=True, depsgraph=depsgraph)
        self._undo.append(lambda: bpy.data.meshes.remove(mesh))
        _check_len(verts_world, len(mesh.vertices), "ARAP vertex")
        name = f"{source.name}_in_{target.name}_topology"
        mesh.name = name
        mesh.vertices.foreach_set("co", np.ascontiguousarray(verts_world, dtype=np.float32).ravel())
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        self._undo.append(lambda: bpy.data.objects.remove(obj))
        coll = collection or (target.users_collection[0] if target.users_collection else
                              bpy.context.scene.collection)
        coll.objects.link(obj)
        self.created.append(f"object '{obj.name}'")
        return obj


def _check_len(values, n, what):
    if values.shape[0] != n:
        raise RuntimeError(f"engine returned {values.shape[0]} {what} values for {n} elements; "
                           "the mesh changed while matching")


def new_job_dir() -> str:
    """A private (0700) temporary folder for one job."""
    import tempfile

    return tempfile.mkdtemp(prefix="diffumatch-")


def remove_job_dir(path: str | None) -> None:
    import shutil

    if path and os.path.isdir(path) and not os.environ.get("DIFFUMATCH_KEEP_JOB"):
        shutil.rmtree(path, ignore_errors=True)
