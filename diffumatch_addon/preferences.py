# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the engine's Python interpreter and the cache folder."""
import bpy


class DIFFUMATCH_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    engine_python: bpy.props.StringProperty(
        name="Engine Python", subtype="FILE_PATH",
        description="Python interpreter with the diffumatch engine installed (torch, numpy, scipy)")
    cache_dir: bpy.props.StringProperty(
        name="Cache folder", subtype="DIR_PATH",
        description="Where prepared shapes are cached (empty: ~/.cache/diffumatch)")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "engine_python")
        col.prop(self, "cache_dir")


def register():
    bpy.utils.register_class(DIFFUMATCH_AP_preferences)


def unregister():
    bpy.utils.unregister_class(DIFFUMATCH_AP_preferences)
