# SPDX-License-Identifier: GPL-3.0-or-later
"""The main sidebar panel: which objects take part in a transfer."""

import bpy

from ..operators.check_inputs import CST_OT_check_inputs, input_problems


class CST_PT_main(bpy.types.Panel):
    bl_label = "Contact Shape Transfer"
    bl_idname = "CST_PT_main"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Shape Transfer"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.shape_transfer
        column = layout.column(align=True)
        column.prop(settings, "source")
        column.prop(settings, "posed_source")
        column.prop(settings, "target")
        problems = input_problems(settings)
        if problems:
            for problem in problems:
                layout.label(text=problem, icon='ERROR')
        else:
            layout.label(text=f"{len(settings.source.data.vertices)} vertices each", icon='CHECKMARK')
        layout.operator(CST_OT_check_inputs.bl_idname)


classes = (CST_PT_main,)
