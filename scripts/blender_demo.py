# SPDX-License-Identifier: GPL-3.0-or-later
"""Steps of the Blender demo (run inside Blender or with the PyPI bpy module; see blender_demo.sh).

    python blender_demo.py -- install ZIP              install + enable the built extension
    python blender_demo.py -- scene OUT.blend           licence-free inputs, generated on the fly
    python blender_demo.py -- render RESULT.blend OUT.png [SECONDS]   Workbench render of the result

The scene: Suzanne (subdivided; its UV map with a checker texture, a colour gradient)
and a posed, re-tessellated copy of it without UVs or colours. The matching itself is
done by the extension's own headless script (batch.py), as a user would run it.
"""
import math
import os
import sys

import bpy
import numpy as np

SOURCE, TARGET = "Suzanne", "Suzanne_posed"


def install(zip_path):
    if not os.environ.get("BLENDER_USER_RESOURCES"):
        raise SystemExit("set BLENDER_USER_RESOURCES to the folder to install into")
    bpy.ops.extensions.package_install_files(filepath=os.path.abspath(zip_path), repo="user_default",
                                             enable_on_install=True)
    if not hasattr(bpy.ops.diffumatch, "match_selected"):
        raise SystemExit(f"installing {zip_path} did not register the add-on")
    import addon_utils

    bpy.ops.wm.save_userpref()  # enabled in the saved preferences...
    addon_utils.disable("bl_ext.user_default.diffumatch", default_set=False)  # ...but unregistered before exit
    print("installed", zip_path)


def checker_material():
    img = bpy.data.images.new("Checker", 1024, 1024)
    img.generated_type = "COLOR_GRID"
    mat = bpy.data.materials.new("Checker")
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = img
    bsdf = nodes.get("Principled BSDF")
    mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nodes.active = tex
    return mat


def scene(out_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_monkey_add(size=2.0)
    src = bpy.context.active_object
    src.name = src.data.name = SOURCE
    sub = src.modifiers.new("Subdivision", "SUBSURF")
    sub.levels = 1
    bpy.ops.object.modifier_apply(modifier=sub.name)
    bpy.ops.object.shade_smooth()
    n = len(src.data.vertices)
    co = np.zeros(n * 3)
    src.data.vertices.foreach_get("co", co)
    co = co.reshape(n, 3)
    t = (co - co.min(0)) / np.ptp(co, 0)
    rgba = np.c_[t[:, 0], 0.3 + 0.6 * t[:, 2], 1.0 - t[:, 0], np.ones(n)].astype(np.float32)  # left-right, up
    col = src.data.color_attributes.new("Gradient", "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", rgba.ravel())
    src.data.materials.append(checker_material())

    # the target: re-tessellated (decimated), bent and moved; no UVs, no colours
    tgt = src.copy()
    tgt.data = src.data.copy()
    tgt.name = tgt.data.name = TARGET
    bpy.context.scene.collection.objects.link(tgt)
    for layer in list(tgt.data.uv_layers):
        tgt.data.uv_layers.remove(layer)
    tgt.data.color_attributes.remove(tgt.data.color_attributes["Gradient"])
    bpy.context.view_layer.objects.active = tgt
    dec = tgt.modifiers.new("Retessellate", "DECIMATE")
    dec.ratio = 0.55
    bend = tgt.modifiers.new("Pose", "SIMPLE_DEFORM")
    bend.deform_method, bend.deform_axis, bend.angle = "BEND", "Z", math.radians(50)
    for m in list(tgt.modifiers):
        bpy.ops.object.modifier_apply(modifier=m.name)
    tgt.location = (3.2, 0.0, 0.0)
    tgt.rotation_euler = (0.0, 0.0, math.radians(-25))
    for o in bpy.context.view_layer.objects:
        o.select_set(o in (src, tgt))
    bpy.context.view_layer.objects.active = tgt
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(out_path))
    print(f"scene: {SOURCE} ({len(src.data.vertices)} vertices), {TARGET} ({len(tgt.data.vertices)} vertices) "
          f"-> {out_path}")


def _render_pass(path, color_type):
    sc = bpy.context.scene
    sc.render.engine = "BLENDER_WORKBENCH"
    sh = sc.display.shading
    sh.light = "STUDIO"
    sh.color_type = color_type
    sc.render.filepath = path
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path)
    px = np.zeros(img.size[0] * img.size[1] * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)


def render(blend, out_png, seconds=""):
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend))
    src, tgt = bpy.data.objects[SOURCE], bpy.data.objects[TARGET]
    rec = bpy.data.objects.get(f"{SOURCE}_in_{TARGET}_topology")
    for o in (tgt, rec):
        if o is not None and "DiffuMatch_UV" in o.data.uv_layers:
            o.data.uv_layers.active = o.data.uv_layers["DiffuMatch_UV"]
            o.data.materials.clear()
            o.data.materials.append(src.data.materials[0])
        if o is not None and "DiffuMatch_Color" in o.data.color_attributes:
            o.data.color_attributes.active_color = o.data.color_attributes["DiffuMatch_Color"]
    if rec is not None:
        rec.location = (6.4, 0.0, 0.0)  # beside the others, for the picture only (not saved)
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y = 1200, 420
    cam_data = bpy.data.cameras.new("DemoCam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 10.5 if rec is not None else 7.5
    cam = bpy.data.objects.new("DemoCam", cam_data)
    sc.collection.objects.link(cam)
    cx = 3.2 if rec is not None else 1.6
    cam.location = (cx, -12.0, 2.5)
    cam.rotation_euler = (math.radians(78), 0.0, 0.0)
    sc.camera = cam
    if sc.world is None:
        sc.world = bpy.data.worlds.new("DemoWorld")
    sc.world.color = (0.55, 0.57, 0.6)
    tmp = os.path.splitext(out_png)[0]
    top = _render_pass(tmp + "_uv.png", "TEXTURE")
    bottom = _render_pass(tmp + "_color.png", "VERTEX")
    both = np.concatenate([bottom, top], axis=0)  # image rows go bottom-up
    h, w = both.shape[:2]
    img = bpy.data.images.new("DiffuMatchDemo", w, h)
    img.pixels.foreach_set(both.ravel())
    img.filepath_raw = os.path.abspath(out_png)
    img.file_format = "PNG"
    img.save()
    for p in (tmp + "_uv.png", tmp + "_color.png"):
        os.remove(p)
    print(f"render: {out_png} ({w}x{h}; top: UV checker via DiffuMatch_UV, bottom: DiffuMatch_Color"
          f"{'; right: ' + rec.name if rec else ''}) {seconds}")


if __name__ == "__main__":
    args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    {"install": install, "scene": scene, "render": render}[args[0]](*args[1:])
