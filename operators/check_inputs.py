# SPDX-License-Identifier: GPL-3.0-or-later
"""Check that the picked objects can be used together, before any heavy work."""

import bpy

from .common import input_problems, plural, settings_of

__all__ = ("CST_OT_check_inputs", "input_problems")


class CST_OT_check_inputs(bpy.types.Operator):
    """Check that Source and Posed Source share one topology (the same faces), that the Target shares it or has a template fit, and finite coordinates"""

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
        # Compare the faces themselves (the counts alone can match on different meshes),
        # then the coordinates (NaN, infinite or huge values are named with their vertex).
        from .common import compare_topology, topology_problems
        from .mesh_io import MeshInputError, rest_vertices

        problems = topology_problems(settings)
        for role, obj in (("Source", settings.source), ("Target", settings.target)):
            try:
                rest_vertices(obj)
            except MeshInputError as error:
                problems.append(f"{role} {error}")
        if problems:
            self.report({'ERROR'}, "; ".join(problems))
            return {'CANCELLED'}
        source = settings.source
        from .source_topology import applies, template_of

        template = template_of(settings)
        if template is not None and applies(settings, context.scene):   # both of other topologies
            def count(obj):
                return plural(len(obj.data.vertices), 'vertex', 'vertices')

            self.report({'INFO'}, f"Inputs match: Source '{source.name}' and its Posed Source ({count(source)} "
                        f"each) drive the Source's fit of the Template '{template.name}' ({count(template)}); "
                        f"Target '{settings.target.name}' ({count(settings.target)}) is driven through its own fit "
                        "of the Template")
            return {'FINISHED'}
        if applies(settings, context.scene):   # a Source of another topology, through its template fit
            self.report({'INFO'}, f"Inputs match: Source '{source.name}' and its Posed Source "
                        f"({plural(len(source.data.vertices), 'vertex', 'vertices')} each) drive the Source's "
                        f"template fit, of Target '{settings.target.name}''s topology "
                        f"({plural(len(settings.target.data.vertices), 'vertex', 'vertices')})")
            return {'FINISHED'}
        notes = []
        for role, obj in (("Posed Source", settings.posed_source), ("Target", settings.target)):
            if role == "Target" and len(obj.data.vertices) != len(source.data.vertices):
                notes.append(f"Target '{obj.name}' has another topology ({len(obj.data.vertices)} vertices): "
                             "it is driven through its template fit")
                continue
            if obj != source:
                order = compare_topology(source, role, obj).order
                if order == "reordered":
                    notes.append(f"{role}'s faces are in another order (the same mesh; the Source's order is used)")
                elif order == "triangulated":
                    notes.append(f"{role}'s faces are the Source's split into triangles (the same surface)")
                elif order == "rotated":
                    notes.append(f"{role}'s face loops start at other corners (the same mesh)")
        count, faces = len(source.data.vertices), len(source.data.polygons)
        self.report({'INFO'}, f"Inputs match: {plural(count, 'vertex', 'vertices')} and "
                    f"{plural(faces, 'face', 'faces')} each"
                    + (f"; {'; '.join(notes)}" if notes else ""))
        return {'FINISHED'}


classes = (CST_OT_check_inputs,)
