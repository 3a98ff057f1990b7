# SPDX-License-Identifier: GPL-3.0-or-later
"""What the operators share: gathering and checking the inputs, polls that say why,
and turning domain errors into reports (never a traceback for bad input)."""

from __future__ import annotations

import functools
import traceback
from dataclasses import dataclass

import numpy as np

from . import mesh_io
from .mesh_io import _article, plural  # noqa: F401 (plural: shared by the operators and panels)

ROLES = ("Source", "Posed Source", "Target")


def settings_of(context):
    return getattr(context.scene, "shape_transfer", None)


def picked(settings):
    return {"Source": settings.source, "Posed Source": settings.posed_source, "Target": settings.target}


def input_problems(settings):
    """Human-readable problems with the picked objects (empty when usable), cheap enough to draw."""
    objects = picked(settings)
    problems = [f"{role} is not set" for role, obj in objects.items() if obj is None]
    present = {role: obj for role, obj in objects.items() if obj is not None}
    for role, obj in present.items():
        if obj.type != 'MESH':
            problems.append(f"{role} '{obj.name}' is {_article(obj.type.lower())}, not a mesh")
    meshes = {role: obj for role, obj in present.items() if obj.type == 'MESH'}
    counts = {role: len(obj.data.vertices) for role, obj in meshes.items()}
    if len(set(counts.values())) > 1:
        listing = ", ".join(f"{role} '{meshes[role].name}' has {n}" for role, n in counts.items())
        problems.append(f"vertex counts differ: {listing}")
    for role, obj in meshes.items():
        if mesh_io.has_negative_scale(obj):
            problems.append(f"{role} '{obj.name}' has a negative scale: apply it (Ctrl+A › Scale) first")
    return problems


def chosen_parts(settings):
    return [item.name for item in settings.parts if item.use]


@dataclass
class Inputs:
    """Everything a transfer reads, checked. Arrays are world space, metres."""

    source: object
    posed_source: object
    target: object
    source_rest: np.ndarray
    target_rest: np.ndarray
    polygons: object
    parts: dict
    root: str

    @property
    def vertex_count(self):
        return len(self.source_rest)


def compare_topology(source, role, obj, source_polygons=None):
    """Compare ``obj``'s faces with the Source's as meshes (``core.face_sets``): the same
    faces in another order, or with loops starting at another corner, are the same
    mesh; a flipped or missing face is not. Returns the FaceComparison (its message
    names both objects and the first differing face)."""
    from ..core.face_sets import compare_polygons

    polygons = mesh_io.polygons(source) if source_polygons is None else source_polygons
    return compare_polygons(polygons, mesh_io.polygons(obj), f"Source '{source.name}'", f"{role} '{obj.name}'")


def topology_problems(settings, source_polygons=None):
    """Problems with the picked meshes' faces (empty when Posed Source and Target have the
    Source's faces); reads every polygon, so for operators, not for drawing."""
    problems = []
    source = settings.source
    for role, obj in (("Posed Source", settings.posed_source), ("Target", settings.target)):
        if obj is None or obj == source or obj.type != 'MESH':
            continue
        result = compare_topology(source, role, obj, source_polygons)
        if not result.same:
            problems.append(
                f"{role} '{obj.name}' and Source '{source.name}' have the same {len(source.data.vertices)} "
                f"vertices but different faces ({result.message}): they must share one topology")
    return problems


def gather_inputs(settings, need_parts=True) -> Inputs:
    """Read and check the picked objects and the segmentation.

    Raises ``mesh_io.MeshInputError`` naming the objects and counts. Reads only.
    """
    problems = input_problems(settings)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    source, posed, target = settings.source, settings.posed_source, settings.target
    polygons = mesh_io.polygons(source)
    problems = topology_problems(settings, polygons)
    if problems:
        raise mesh_io.MeshInputError("; ".join(problems))
    parts, root = {}, settings.root_part
    if need_parts:
        names = chosen_parts(settings)
        if not names:
            raise mesh_io.MeshInputError(
                f"no parts chosen: pick the vertex groups of Source '{source.name}' that are body parts "
                "(Segmentation › Detect Parts or Segment from Armature Weights)")
        parts = mesh_io.parts_from_vertex_groups(source, names)
        report = mesh_io.partition_report(len(source.data.vertices), parts)
        if not report.ok:
            raise mesh_io.MeshInputError(
                f"segmentation of Source '{source.name}': " + "; ".join(report.problems())
                + " (Segmentation › Select Offending Vertices)")
        if root not in parts:
            raise mesh_io.MeshInputError(
                f"the root part {root!r} is not one of the {len(parts)} chosen parts" if root
                else "no root part chosen (usually 'hips')")
    return Inputs(source=source, posed_source=posed, target=target,
                  source_rest=mesh_io.rest_vertices(source), target_rest=mesh_io.rest_vertices(target),
                  polygons=polygons, parts=parts, root=root)


def _report_error(operator, error):
    if isinstance(error, ValueError):
        operator.report({'ERROR'}, str(error))
    else:  # unexpected: the user gets a report, the console the trace
        traceback.print_exc()
        operator.report({'ERROR'}, f"{operator.bl_label} failed unexpectedly: {type(error).__name__}: {error}")
    return {'CANCELLED'}


def reports_errors(method):
    """Turn bad input (ValueError: MeshInputError, core's TransferError) into an ERROR report
    and CANCELLED; an unexpected exception into a report with its type plus a console traceback.
    The wrapped method must not have changed anything before it raises.
    Blender checks the argument count of execute/invoke, so the wrappers spell them out."""
    if method.__code__.co_argcount == 3:
        @functools.wraps(method)
        def invoke(self, context, event):
            try:
                return method(self, context, event)
            except Exception as error:  # noqa: BLE001
                return _report_error(self, error)
        return invoke

    @functools.wraps(method)
    def execute(self, context):
        try:
            return method(self, context)
        except Exception as error:  # noqa: BLE001
            return _report_error(self, error)
    return execute


def select_vertices_in_edit_mode(context, obj, indices):
    """Make ``obj`` the only selected, active object and show exactly ``indices`` selected
    in Edit Mode (vertex select mode). Uses bmesh: writing selection arrays with
    foreach_set crashes Blender 5.0 when the selection attribute does not exist yet."""
    import bmesh
    import bpy

    if context.mode != 'OBJECT':
        bpy.ops.object.mode_set(mode='OBJECT')
    for other in context.view_layer.objects:
        other.select_set(other == obj)
    context.view_layer.objects.active = obj
    context.tool_settings.mesh_select_mode = (True, False, False)
    with context.temp_override(active_object=obj, object=obj, selected_objects=[obj]):
        bpy.ops.object.mode_set(mode='EDIT')
    bm = bmesh.from_edit_mesh(obj.data)
    for face in bm.faces:
        face.select = False
    for edge in bm.edges:
        edge.select = False
    bm.verts.ensure_lookup_table()
    wanted = set(int(i) for i in indices)
    for vertex in bm.verts:
        vertex.select = vertex.index in wanted
    bm.select_mode = {'VERT'}
    bm.select_flush_mode()
    bmesh.update_edit_mesh(obj.data, loop_triangles=False, destructive=False)


class ObjectsPoll:
    """Mix-in: enabled once Source, Posed Source and Target are picked."""

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None:
            cls.poll_message_set("The add-on's scene settings are missing")
            return False
        missing = [role for role, obj in picked(settings).items() if obj is None]
        if missing:
            cls.poll_message_set(f"Pick {', '.join(missing)} first")
            return False
        if settings.running:
            cls.poll_message_set("A transfer or contact detection is running (Esc cancels it)")
            return False
        if context.mode != 'OBJECT':
            cls.poll_message_set("Switch to Object Mode first")
            return False
        return True


class SourcePoll:
    """Mix-in: enabled once a Source mesh is picked."""

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or settings.source is None:
            cls.poll_message_set("Pick the Source first")
            return False
        if settings.running:
            cls.poll_message_set("A transfer or contact detection is running (Esc cancels it)")
            return False
        return True
