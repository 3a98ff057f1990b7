# SPDX-License-Identifier: GPL-3.0-or-later
"""Contact Shape Transfer: morph a posed source body into a target's shape,
keeping the source's contacts and avoiding interpenetration (Basset et al. 2019).

Layers: ``core`` (numpy/scipy solver, no bpy), ``properties`` (scene settings),
``operators`` (read Blender data, call core, write results), ``panels`` (UI).
This file only registers them, in order, and unregisters in reverse.
"""

from . import operators, panels, properties

_modules = (properties, operators, panels)


def register():
    for module in _modules:
        module.register()


def unregister():
    for module in reversed(_modules):
        module.unregister()
