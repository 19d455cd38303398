# SPDX-License-Identifier: GPL-3.0-or-later
"""The "DiffuMatch" tab of the 3D Viewport sidebar (N)."""
import bpy

from .operators import SETTING_NAMES, DIFFUMATCH_OT_match_selected, State


def _pair(context):
    target = context.active_object
    sources = [o for o in context.selected_objects if o is not target]
    return (sources[0] if len(sources) == 1 else None), target, sources


def _layer_row(box, settings, toggle, prop, mesh, collection, label):
    """A toggle + layer picker row; the picker searches the source mesh's layers when there is one."""
    row = box.row(align=True)
    row.prop(settings, toggle, text="")
    if mesh is not None:
        row.prop_search(settings, prop, mesh, collection, text=label)
    else:
        row.prop(settings, prop, text=label)
    row.active = getattr(settings, toggle)


class DIFFUMATCH_PT_main(bpy.types.Panel):
    bl_label = "DiffuMatch"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DiffuMatch"

    def draw(self, context):
        layout = self.layout
        s = context.scene.diffumatch
        source, target, sources = _pair(context)

        col = layout.column(align=True)
        names = ", ".join(o.name for o in sources) or "-"
        col.label(text=f"Source: {names}", icon="MESH_DATA" if source and source.type == "MESH" else "DOT")
        col.label(text=f"Target: {target.name if target else '-'}", icon="MESH_DATA" if target else "DOT")

        layout.row().prop(s, "mode", expand=True)

        box = layout.box()
        box.label(text="Transfer to target")
        smesh = source.data if source is not None and source.type == "MESH" else None
        _layer_row(box, s, "transfer_uv", "uv_map", smesh, "uv_layers", "UV Map")
        _layer_row(box, s, "transfer_color", "color_attribute", smesh, "color_attributes", "Colour")
        box.prop(s, "transfer_vertex_groups")
        layout.prop(s, "arap")

        col = layout.column()
        col.scale_y = 1.4
        col.enabled = not State.running
        op = col.operator(DIFFUMATCH_OT_match_selected.bl_idname, icon="UV_SYNC_SELECT")
        for name in SETTING_NAMES:
            setattr(op, name, getattr(s, name))

        if State.running:
            layout.progress(factor=State.fraction, type="BAR",
                            text=f"{100 * State.fraction:.0f}%  {State.stage}")
            layout.label(text="Esc cancels", icon="CANCEL")
        elif State.message:
            layout.label(text=State.message, icon=State.message_icon)
            for line in State.created:
                layout.label(text=line, icon="ADD")


class DIFFUMATCH_PT_advanced(bpy.types.Panel):
    bl_label = "Advanced"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DiffuMatch"
    bl_parent_id = "DIFFUMATCH_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.diffumatch
        layout = self.layout
        layout.use_property_split = True
        layout.prop(s, "iterations")
        layout.prop(s, "prior")
        layout.prop(s, "align")
        row = layout.row()
        row.active = s.mode == "full" and s.align == "AUTO"  # the others never read it
        row.prop(s, "align_full")
        layout.prop(s, "arap_iterations")
        layout.prop(s, "seed")
        layout.prop(s, "device")


classes = (DIFFUMATCH_PT_main, DIFFUMATCH_PT_advanced)


def register():
    for c in classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
