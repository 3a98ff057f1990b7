# SPDX-License-Identifier: GPL-3.0-or-later
"""Segmentation: which vertex groups of the Source are body parts, and their check.

Detect Parts fills the list from the Source's vertex groups; Segment from Armature
Weights writes part groups computed from the skin weights with a preset; Validate
Segmentation lists the problems; Select Offending Vertices shows them in Edit Mode.
"""

from __future__ import annotations

import bpy
import numpy as np

from .. import core
from . import mesh_io
from .common import SourcePoll, reports_errors, select_vertices_in_edit_mode, settings_of

#: The project's 17 part names; when a Source has them all, only they are parts.
PART_NAMES = ("hips", "belly", "chest", "neck", "head",
              "upperarm.L", "forearm.L", "hand.L", "thigh.L", "shin.L", "foot.L",
              "upperarm.R", "forearm.R", "hand.R", "thigh.R", "shin.R", "foot.R")
_ROOT_HINTS = ("hips", "hip", "pelvis", "root")


def _bone_names(obj):
    armature = mesh_io.armature_of(obj)
    return {bone.name for bone in armature.data.bones} if armature is not None else set()


def fill_part_list(settings, obj, names=None, root=None):
    """Fill ``settings.parts`` from ``obj``'s vertex groups; ``names`` (else a guess) are used.

    The guess: the 17 standard part names when all exist; else every group that is
    not a bone's skin weights. Returns the list of used names.
    """
    groups = [vg.name for vg in obj.vertex_groups]
    all_names, weights = mesh_io.vertex_group_weights(obj, groups)
    counts = dict(zip(all_names, (weights > 0).sum(axis=0).tolist()))
    if names is None:
        if all(name in counts for name in PART_NAMES):
            names = list(PART_NAMES)
        else:
            bones = _bone_names(obj)
            names = [g for g in groups if g not in bones] or groups
    settings.parts.clear()
    for group in groups:
        item = settings.parts.add()
        item.name = group
        item.use = group in names
        item.vertex_count = counts[group]
    used = [g for g in groups if g in names]
    if root is None:
        root = settings.root_part if settings.root_part in used else None
    if root is None:
        lowered = {g.lower(): g for g in used}
        root = next((lowered[h] for h in _ROOT_HINTS if h in lowered), used[0] if used else "")
    settings.root_part = root
    settings.parts_index = 0
    return used


class CST_OT_detect_parts(SourcePoll, bpy.types.Operator):
    """List the Source's vertex groups and guess which are body parts and which is the root"""

    bl_idname = "shape_transfer.detect_parts"
    bl_label = "Detect Parts"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        settings = settings_of(context)
        source = settings.source
        if not source.vertex_groups:
            raise mesh_io.MeshInputError(
                f"Source '{source.name}' has no vertex groups: use Segment from Armature Weights "
                "or add one vertex group per body part")
        used = fill_part_list(settings, source)
        self.report({'INFO'}, f"{len(used)} of {mesh_io.plural(len(source.vertex_groups), 'vertex group')} of "
                              f"'{source.name}' {'is a part' if len(used) == 1 else 'are parts'}; "
                              f"root '{settings.root_part}'")
        return {'FINISHED'}


class CST_OT_segment_from_armature(SourcePoll, bpy.types.Operator):
    """Write one vertex group per body part on the Source, from its armature's skin weights"""

    bl_idname = "shape_transfer.segment_from_armature"
    bl_label = "Segment from Armature Weights"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        source = settings_of(context).source
        if source.type != 'MESH' or mesh_io.armature_of(source) is None:
            cls.poll_message_set(f"'{source.name}' has no Armature modifier or armature parent")
            return False
        return True

    @reports_errors
    def execute(self, context):
        settings = settings_of(context)
        source = settings.source
        parts, root, preset = mesh_io.segment_from_armature(source, preset=settings.segmentation_preset)
        # A part group must never overwrite a bone's skin weights of the same name.
        bones = _bone_names(source)
        renamed = {name: (f"{name}_part" if name in bones else name) for name in parts}
        mesh_io.write_parts(source, {renamed[name]: idx for name, idx in parts.items()})
        fill_part_list(settings, source, names=set(renamed.values()), root=renamed[root])
        label = mesh_io.SEGMENTATION_PRESETS.get(preset, ("bone chains",))[0]
        moved = [name for name, new in renamed.items() if new != name]
        self.report({'INFO'}, f"{mesh_io.plural(len(parts), 'part')} from the skin weights ({label}); root '{renamed[root]}'"
                              + (f"; {len(moved)} renamed '_part' (bones of the same name)" if moved else ""))
        return {'FINISHED'}


def _open_edge_vertices(polygons):
    """Vertices on edges used by other than two faces (boundary or non-manifold)."""
    he = core.mesh.polygon_half_edges(polygons)
    key = np.sort(he, axis=1)
    unique, count = np.unique(key, axis=0, return_counts=True)
    bad = unique[count != 2]
    return np.unique(bad.ravel())


def segmentation_check(settings):
    """(problems: list of lines, offending vertex indices) for the current part choice."""
    source = settings.source
    names = [item.name for item in settings.parts if item.use]
    if not names:
        return ["no parts chosen"], np.zeros(0, dtype=np.int64)
    parts = mesh_io.parts_from_vertex_groups(source, names)
    edges = mesh_io.edges(source)
    root = settings.root_part
    lines, offending = [], []
    polygons = mesh_io.polygons(source)
    report = mesh_io.partition_report(len(source.data.vertices), parts, edges, root if root in parts else None,
                                      mesh_polygons=polygons)
    lines += report.problems()
    offending.append(report.offending_vertices())
    if root not in parts:
        lines.append(f"root {root!r} is not a chosen part" if root else "no root part chosen")
    if report.ok and root in parts:
        try:
            layout = core.parts.part_layout(polygons, parts, root)
        except core.TransferError as error:
            lines.append(str(error))
        else:
            open_parts = [(layout.names[p], int(c)) for p, c in enumerate(layout.open_edges) if c]
            if open_parts:
                lines.append("open part surfaces (boundary edges left after closing seams): "
                             + ", ".join(f"{name} {count}" for name, count in open_parts))
                offending.append(_open_edge_vertices(polygons))
    return lines, np.unique(np.concatenate(offending)).astype(np.int64)


class CST_OT_validate_segmentation(SourcePoll, bpy.types.Operator):
    """Check the chosen parts: every vertex in exactly one part, each part one connected piece, parts connected to the root, closed part surfaces"""

    bl_idname = "shape_transfer.validate_segmentation"
    bl_label = "Validate Segmentation"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        settings = settings_of(context)
        lines, _offending = segmentation_check(settings)
        settings.validation = "\n".join(lines)
        settings.validation_ok = not lines
        if lines:
            self.report({'WARNING'}, f"Segmentation of '{settings.source.name}': " + "; ".join(lines))
        else:
            count = sum(1 for item in settings.parts if item.use)
            self.report({'INFO'}, f"Segmentation OK: {mesh_io.plural(count, 'part')}, root '{settings.root_part}'")
        return {'FINISHED'}


class CST_OT_select_offending_vertices(SourcePoll, bpy.types.Operator):
    """Select the vertices that break the segmentation (in no part, in two, disconnected, a part's smaller separate pieces, on open edges) in Edit Mode"""

    bl_idname = "shape_transfer.select_offending_vertices"
    bl_label = "Select Offending Vertices"
    bl_options = {'REGISTER', 'UNDO'}

    @reports_errors
    def execute(self, context):
        settings = settings_of(context)
        source = settings.source
        lines, offending = segmentation_check(settings)
        if not len(offending):
            self.report({'INFO'}, "No offending vertices" + (f" ({'; '.join(lines)})" if lines else ""))
            return {'CANCELLED'}
        select_vertices_in_edit_mode(context, source, offending)
        self.report({'WARNING'}, f"Selected {len(offending)} offending vertices of '{source.name}': "
                                 + "; ".join(lines))
        return {'FINISHED'}


classes = (CST_OT_detect_parts, CST_OT_segment_from_armature, CST_OT_validate_segmentation,
           CST_OT_select_offending_vertices)
