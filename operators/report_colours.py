# SPDX-License-Identifier: GPL-3.0-or-later
"""Show Problems: see on the result where the report's numbers come from.

Every result carries per-vertex attributes of what the report counts (written by
``solver.TransferJob``: depth inside another part, contact kept or lost) and the
colour attribute "Shape Transfer Check" drawn from them. One click makes it the
result's active colour attribute and sets every 3D View to Solid shading with
vertex colours; a second operator call with ``show`` off goes back to material
colours.
"""

from __future__ import annotations

import bpy

from . import mesh_io
from .common import plural, settings_of


class CST_OT_show_problems(bpy.types.Operator):
    """Colour the last result by what the report counts: red inside another part (full red at 10 mm deep), green kept contacts, orange lost contacts"""

    bl_idname = "shape_transfer.show_problems"
    bl_label = "Show Problems"
    bl_options = {'REGISTER', 'UNDO'}  # sets the result's active colour attribute and the selection

    show: bpy.props.BoolProperty(
        name="Show", default=True,
        description="On: the 3D Views show the check colours of the result; off: back to material colours")

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        obj = settings.report_result if settings is not None else None
        if obj is None or obj.type != 'MESH':
            cls.poll_message_set("Run a transfer first: its result carries the colours")
            return False
        if obj.data.color_attributes.get(mesh_io.CHECK_COLOURS) is None:
            cls.poll_message_set(f"'{obj.name}' has no '{mesh_io.CHECK_COLOURS}' colours: transfer again")
            return False
        return True

    def execute(self, context):
        obj = settings_of(context).report_result
        views = [area.spaces.active for window in context.window_manager.windows
                 for area in window.screen.areas if area.type == 'VIEW_3D']
        if not self.show:
            for space in views:
                space.shading.color_type = 'MATERIAL'
            self.report({'INFO'}, f"Material colours in {plural(len(views), '3D View')}")
            return {'FINISHED'}
        colours = obj.data.color_attributes
        colours.active_color = colours[mesh_io.CHECK_COLOURS]
        if context.view_layer.objects.get(obj.name) is not None:
            for other in context.view_layer.objects:
                other.select_set(other == obj)
            context.view_layer.objects.active = obj
        for space in views:
            space.shading.type = 'SOLID'
            space.shading.color_type = 'VERTEX'
        inside = obj.data.attributes.get(mesh_io.INSIDE_ATTRIBUTE)
        count = 0
        if inside is not None:
            import numpy as np

            values = np.empty(len(obj.data.vertices), dtype=np.float32)
            inside.data.foreach_get("value", values)
            count = int((values > 0).sum())
        where = (f"in {plural(len(views), '3D View')}" if views
                 else "(no 3D View open: it is the result's active colour attribute)")
        self.report({'INFO'}, f"'{obj.name}': {plural(count, 'vertex', 'vertices')} inside another part "
                              f"shown red {where}")
        return {'FINISHED'}


classes = (CST_OT_show_problems,)
