# SPDX-License-Identifier: GPL-3.0-or-later
"""Headless matching: ``blender -b scene.blend -P batch.py -- --source A --target B --uv --out result.blend``.

Runs the same Match Selected operator as the UI, synchronously, on objects named on the
command line (default: the file's selection / active object), then saves the result.
Exits with a non-zero code and a one-line message on failure.

With the PyPI ``bpy`` module instead of a Blender binary: ``python batch.py --blend scene.blend ...``.
The add-on is taken from the enabled extensions, else the installed one is enabled, else
the folder this script lies in is loaded as the add-on.
"""
import argparse
import importlib
import os
import sys

import bpy


def parse(argv):
    p = argparse.ArgumentParser(prog="batch.py", description=__doc__.splitlines()[0])
    p.add_argument("--blend", help="open this .blend first (for the bpy module; blender takes it before -P)")
    p.add_argument("--source", help="source object (default: the selected, non-active object)")
    p.add_argument("--target", help="target object (default: the active object)")
    p.add_argument("--uv", nargs="?", const="", default=None, metavar="NAME",
                   help="transfer a UV map (default: the source's active one)")
    p.add_argument("--colors", "--color", nargs="?", const="", default=None, metavar="NAME", dest="colors",
                   help="transfer a colour attribute (default: the source's active one)")
    p.add_argument("--vertex-groups", action="store_true", help="transfer all vertex groups")
    p.add_argument("--arap", action="store_true", help="add <source>_in_<target>_topology")
    p.add_argument("--arap-iterations", type=int, default=20)
    p.add_argument("--mode", default="fast", choices=["fast", "learned", "full"])
    p.add_argument("--method", default="", help="an engine method name overriding --mode")
    p.add_argument("--iterations", type=int, default=50, help="optimisation steps of --mode full")
    p.add_argument("--prior", default="people-animals", choices=["people-animals", "people"],
                   help="the learned prior of --mode learned / full")
    p.add_argument("--align", default="auto", choices=["auto", "refine", "none"],
                   help="rigid pre-alignment of the source (default auto; refine: only small turns of the "
                        "objects' world orientation)")
    p.add_argument("--align-full", default="fast", choices=["fast", "probes", "pooled"],
                   help="how --align auto aligns in --mode full: the learned fast mode's alignment, then one "
                        "optimisation (fast, the default), trial runs of the optimiser (probes), or both, their "
                        "rotations raced (pooled, about twice as slow)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="DEFAULT", choices=["DEFAULT", "cpu", "cuda", "mps"])
    p.add_argument("--engine-python", help="the engine's interpreter (default: preferences / auto-detect)")
    p.add_argument("--out", help="save the result to this .blend (default: don't save)")
    return p.parse_args(argv)


def load_addon():
    """(module, cleanup) of the DiffuMatch add-on."""
    import addon_utils

    for addon in bpy.context.preferences.addons:
        if addon.module.rsplit(".", 1)[-1] == "diffumatch":
            return importlib.import_module(addon.module), lambda: None
    for mod in addon_utils.modules():
        if mod.__name__.startswith("bl_ext.") and mod.__name__.rsplit(".", 1)[-1] == "diffumatch":
            module = addon_utils.enable(mod.__name__, default_set=False)
            if module is not None:
                return module, lambda: addon_utils.disable(mod.__name__, default_set=False)
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.dirname(here))
    module = importlib.import_module(os.path.basename(here))
    module.register()
    return module, module.unregister


def main(argv) -> int:
    args = parse(argv)
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=args.blend)
    if args.engine_python:
        os.environ["DIFFUMATCH_ENGINE_PYTHON"] = args.engine_python
    dm, cleanup = load_addon()
    try:
        scene_objects = bpy.context.view_layer.objects
        target = args.target or (scene_objects.active.name if scene_objects.active else None)
        source = args.source
        if source is None:
            others = [o.name for o in bpy.context.selected_objects if o.name != target]
            source = others[0] if len(others) == 1 else None
        if not source or not target:
            print("diffumatch batch: error: name the objects with --source and --target", file=sys.stderr)
            return 2
        prefs_addon = next((a for a in bpy.context.preferences.addons if a.module == dm.__name__), None)
        if args.engine_python and prefs_addon is not None:
            prefs_addon.preferences.engine_python = args.engine_python
        uv = False if args.uv is None else (args.uv or True)
        colors = False if args.colors is None else (args.colors or True)
        try:
            created = dm.match(source, target, mode=args.mode, method=args.method, uv=uv, color=colors,
                               vertex_groups=args.vertex_groups, arap=args.arap,
                               arap_iterations=args.arap_iterations, iterations=args.iterations, align=args.align, seed=args.seed,
                               align_full=args.align_full, device=args.device, prior=args.prior)
        except dm.DiffuMatchError as exc:
            print(f"diffumatch batch: error: {exc}", file=sys.stderr)
            return 1
        print("diffumatch batch: created " + ", ".join(created))
        if args.out:
            bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.out))
            print(f"diffumatch batch: saved {args.out}")
        return 0
    finally:
        cleanup()  # nothing registered may outlive the script (bpy 4.2 hangs on exit otherwise)


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
