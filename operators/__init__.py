# SPDX-License-Identifier: GPL-3.0-or-later
"""Operators: thin wrappers that read Blender data, call ``core`` and report.

``mesh_io`` holds every Blender read and write (also used by the headless batch);
``common`` the input checks and error reporting the operators share.
"""

import bpy

from . import (check_inputs, contacts, demo_characters, energy_plot, fit, motion, report_colours,
               segmentation, source_topology, transfer)

_modules = (check_inputs, segmentation, contacts, transfer, energy_plot, report_colours, demo_characters,
            motion, fit, source_topology)

classes = tuple(cls for module in _modules for cls in module.classes)
register, unregister = bpy.utils.register_classes_factory(classes)
