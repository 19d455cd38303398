# SPDX-License-Identifier: GPL-3.0-or-later
"""Scripting API: one call per match, synchronous, raising on failure.

    import bpy, addon_utils
    dm = addon_utils.enable("bl_ext.user_default.diffumatch")
    dm.match(bpy.data.objects["Source"], bpy.data.objects["Target"], uv=True, arap=True)
"""
from __future__ import annotations

import bpy


class DiffuMatchError(RuntimeError):
    """The match did not happen; the scene is unchanged. The message says why."""


def match(source, target, *, mode: str = "fast", uv=True, color=False, vertex_groups: bool = False,
          arap: bool = False, arap_iterations: int = 20, iterations: int = 50, align: str = "auto", seed: int = 0,
          device: str = "DEFAULT", method: str = "", prior: str = "people-animals",
          align_full: str = "fast") -> list[str]:
    """Match ``source`` to ``target`` (objects or names) and write the results onto ``target``.

    Args:
        uv / color: True (the source's active layer), a layer name, or False.
        vertex_groups: transfer all of the source's vertex groups.
        arap: also create ``<source>_in_<target>_topology``.
        mode: "fast", "learned" (the fast mode with the learned mask) or "full"; ``method``
            overrides it with an engine method name.
        iterations: optimisation steps of the full mode.
        align: "auto" (estimate a rigid rotation of the source first), "refine" (only refine the
            objects' world orientation by small turns) or "none".
        align_full: how "auto" aligns in the full mode: "fast" (the default: the learned-mask
            fast mode's alignment, then one optimisation), "probes" (trial runs of the
            optimiser) or "pooled" (both; where they disagree, a whole run from each rotation,
            the one that reaches more of the source kept; about twice as slow).
        prior: the learned prior of the "learned" and "full" modes: "people-animals" (default) or "people".
    Returns:
        What was created (e.g. ``["UV map 'DiffuMatch_UV'"]``).
    Raises:
        DiffuMatchError: bad input, missing engine, engine failure.
    """
    from .operators import State

    def name(x):
        return x if isinstance(x, str) else x.name

    kwargs = dict(source=name(source), target=name(target), mode=mode, transfer_uv=bool(uv),
                  uv_map=uv if isinstance(uv, str) else "", transfer_color=bool(color),
                  color_attribute=color if isinstance(color, str) else "", transfer_vertex_groups=vertex_groups,
                  arap=arap, arap_iterations=arap_iterations, iterations=iterations, align=align.upper(), seed=seed,
                  align_full=align_full.upper(), device=device, method=method, prior=prior)
    try:
        result = bpy.ops.diffumatch.match_selected("EXEC_DEFAULT", **kwargs)
    except RuntimeError as exc:  # the operator's ERROR report
        raise DiffuMatchError(str(exc).removeprefix("Error: ").strip()) from None
    if "FINISHED" not in result:
        raise DiffuMatchError(State.message or "the match did not finish")
    return list(State.created)
