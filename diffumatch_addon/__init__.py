# SPDX-License-Identifier: GPL-3.0-or-later
"""DiffuMatch Blender extension: dense correspondence between two meshes.

A thin layer over the engine (the bundled ``engine/diffumatch`` package), which runs
in its own Python interpreter: the add-on exports the evaluated meshes, starts the
engine with an argument list, follows its JSON-lines progress and writes the results
back as new layers / objects. Scripts: :func:`match` (see ``api.py``); headless runs:
``batch.py``.
"""
from . import operators, panel, preferences
from .api import DiffuMatchError, match

_modules = (preferences, operators, panel)

__all__ = ["DiffuMatchError", "match", "register", "unregister"]


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
