# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: thin wrappers that read Blender data, call ``core`` and report."""

import bpy

from . import check_inputs

_modules = (check_inputs,)

classes = tuple(cls for module in _modules for cls in module.classes)
register, unregister = bpy.utils.register_classes_factory(classes)
