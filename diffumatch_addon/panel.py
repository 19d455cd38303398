# SPDX-License-Identifier: GPL-3.0-or-later
"""The "DiffuMatch" tab of the 3D Viewport sidebar."""
import bpy


class DIFFUMATCH_PT_main(bpy.types.Panel):
    bl_label = "DiffuMatch"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DiffuMatch"

    def draw(self, context):
        layout = self.layout
        selected = [o for o in context.selected_objects if o.type == "MESH"]
        active = context.active_object
        col = layout.column()
        col.label(text=f"Target (active): {active.name if active else '-'}")
        sources = [o.name for o in selected if o is not active]
        col.label(text=f"Source (selected): {', '.join(sources) or '-'}")


def register():
    bpy.utils.register_class(DIFFUMATCH_PT_main)


def unregister():
    bpy.utils.unregister_class(DIFFUMATCH_PT_main)
