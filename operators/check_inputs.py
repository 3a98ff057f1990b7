# SPDX-License-Identifier: GPL-3.0-or-later
"""Check that the picked objects can be used together, before any heavy work."""

import bpy

from .common import input_problems, plural, settings_of

__all__ = ("CST_OT_check_inputs", "input_problems")


class CST_OT_check_inputs(bpy.types.Operator):
    """Check that Source, Posed Source and Target share one topology"""

    bl_idname = "shape_transfer.check_inputs"
    bl_label = "Check Inputs"
    # Reads only: no undo step needed.
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        if settings_of(context) is None:
            cls.poll_message_set("The add-on's scene settings are missing")
            return False
        return True

    def execute(self, context):
        settings = context.scene.shape_transfer
        problems = input_problems(settings)
        if problems:
            self.report({'ERROR'}, "; ".join(problems))
            return {'CANCELLED'}
        count = len(settings.source.data.vertices)
        self.report({'INFO'}, f"Inputs match: {plural(count, 'vertex', 'vertices')} each")
        return {'FINISHED'}


classes = (CST_OT_check_inputs,)
