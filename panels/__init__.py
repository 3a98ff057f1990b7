# SPDX-License-Identifier: GPL-3.0-or-later
"""Sidebar panels (3D View › Sidebar › Shape Transfer). Drawing only."""

import bpy

from . import main_panel

_modules = (main_panel,)

classes = tuple(cls for module in _modules for cls in module.classes)
register, unregister = bpy.utils.register_classes_factory(classes)
