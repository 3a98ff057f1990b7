# SPDX-License-Identifier: GPL-3.0-or-later
"""Check that the picked objects can be used together, before any heavy work."""

import bpy


def input_problems(settings):
    """Return a list of human-readable problems with the picked objects (empty when usable)."""
    picked = {
        "Source": settings.source,
        "Posed Source": settings.posed_source,
        "Target": settings.target,
    }
    problems = [f"{role} is not set" for role, obj in picked.items() if obj is None]
    present = {role: obj for role, obj in picked.items() if obj is not None}
    for role, obj in present.items():
        if obj.type != 'MESH':
            problems.append(f"{role} '{obj.name}' is a {obj.type.lower()}, not a mesh")
    meshes = {role: obj for role, obj in present.items() if obj.type == 'MESH'}
    counts = {role: len(obj.data.vertices) for role, obj in meshes.items()}
    if len(set(counts.values())) > 1:
        listing = ", ".join(f"{role} '{meshes[role].name}' has {n}" for role, n in counts.items())
        problems.append(f"vertex counts differ: {listing}")
    return problems


class CST_OT_check_inputs(bpy.types.Operator):
    """Check that Source, Posed Source and Target share one topology"""

    bl_idname = "shape_transfer.check_inputs"
    bl_label = "Check Inputs"
    # Reads only: no undo step needed.
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        if getattr(context.scene, "shape_transfer", None) is None:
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
        self.report({'INFO'}, f"Inputs match: {count} vertices each")
        return {'FINISHED'}


classes = (CST_OT_check_inputs,)
