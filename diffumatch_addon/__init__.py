# SPDX-License-Identifier: GPL-3.0-or-later
"""DiffuMatch Blender add-on: registration only.

The add-on is a thin layer over the engine (``diffumatch`` package), which runs
in its own Python interpreter; see README.md. The Match Selected operator and the
transfer write-back come with the add-on issue; this module registers the
preferences (where the engine interpreter lives) and the sidebar panel.
"""
from . import preferences, panel

_modules = (preferences, panel)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
