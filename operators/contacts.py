# SPDX-License-Identifier: GPL-3.0-or-later
"""Contacts: detect the posed source's contact groups into a list the user edits.

Each group (part pair, pose- or shape-driven) is stored in the .blend with its
vertex pairs and a keep toggle. A transfer detects the contacts of the frame it
solves and applies the stored toggles to the groups with the same part pair and
cause; groups not in the list keep the core's default (keep pose-driven, drop
shape-driven; ground contacts kept).
"""

from __future__ import annotations

import bpy
import numpy as np

from .. import core
from . import mesh_io
from .common import ObjectsPoll, gather_inputs, reports_errors, select_vertices_in_edit_mode, settings_of
from .solver import core_settings


def group_key(parts, pose_driven):
    return (str(parts[0]), str(parts[1]), 'POSE' if pose_driven else 'SHAPE')


def item_key(item):
    return (item.part_a, item.part_b, item.driver)


def encode_pairs(pairs) -> str:
    return " ".join(map(str, np.asarray(pairs, dtype=np.int64).ravel().tolist()))


def decode_pairs(text) -> np.ndarray:
    return np.array(text.split(), dtype=np.int64).reshape(-1, 2) if text else np.zeros((0, 2), dtype=np.int64)


def apply_choices(groups, items):
    """Set ``keep`` on core contact groups from the stored list (matched by part pair and cause)."""
    choices = {item_key(item): item.keep for item in items}
    for group in groups:
        key = group_key(group.parts, group.pose_driven)
        if key in choices:
            group.keep = choices[key]
    return groups


def merge_frames(per_frame):
    """[(frame, groups)] -> list of dicts (parts, pose_driven, keep, pairs, first, last), pairs unioned."""
    merged = {}
    for frame, groups in per_frame:
        for group in groups:
            key = group_key(group.parts, group.pose_driven)
            entry = merged.setdefault(key, {"parts": tuple(group.parts), "pose_driven": group.pose_driven,
                                            "keep": group.keep, "pairs": [], "first": frame, "last": frame})
            entry["pairs"].append(np.asarray(group.pairs, dtype=np.int64).reshape(-1, 2))
            entry["first"], entry["last"] = min(entry["first"], frame), max(entry["last"], frame)
    for entry in merged.values():
        entry["pairs"] = np.unique(np.concatenate(entry["pairs"]), axis=0)
    return sorted(merged.values(), key=lambda e: (e["parts"][1] == "ground", e["parts"]))


def store_groups(settings, entries, scope):
    """Replace the list with ``entries``, keeping the user's earlier toggles for groups that remain."""
    previous = {item_key(item): item.keep for item in settings.contacts}
    settings.contacts.clear()
    for entry in entries:
        item = settings.contacts.add()
        item.part_a, item.part_b = entry["parts"]
        item.name = f"{item.part_a} – {item.part_b}"
        item.driver = 'POSE' if entry["pose_driven"] else 'SHAPE'
        item.keep = previous.get(item_key(item), entry["keep"])
        item.pair_count = len(entry["pairs"])
        item.frame_start, item.frame_end = entry["first"], entry["last"]
        item.pairs = encode_pairs(entry["pairs"])
    settings.contacts_index = 0
    settings.contacts_scope = scope


class CST_OT_detect_contacts(ObjectsPoll, bpy.types.Operator):
    """Find the contacts of the posed source (vertex pairs of different parts closer than the threshold)"""

    bl_idname = "shape_transfer.detect_contacts"
    bl_label = "Detect Contacts"
    bl_options = {'REGISTER', 'UNDO'}

    scope: bpy.props.EnumProperty(
        name="Frames",
        items=(('CURRENT', "Current Frame", "Contacts of the posed source at the current frame"),
               ('RANGE', "Frame Range", "Contacts at any frame of the bake's frame range (merged per part pair)")),
        default='CURRENT')

    @reports_errors
    def execute(self, context):
        from .solver import frame_range

        settings = settings_of(context)
        inputs = gather_inputs(settings)
        scene = context.scene
        frames = [scene.frame_current] if self.scope == 'CURRENT' else frame_range(scene, settings)
        solver_settings = core_settings(settings)
        layout = core.parts.part_layout(inputs.polygons, inputs.parts, inputs.root)
        original = scene.frame_current
        try:
            posed = [mesh_io.posed_vertices(inputs.posed_source, frame=frame, scene=scene) for frame in frames]
        finally:
            scene.frame_set(original)
        if len(frames) > 1:
            # The same merged groups the bake uses (frames are indices into the range).
            groups = core.detect_animation_contacts(inputs.source_rest, np.stack(posed), inputs.polygons,
                                                    inputs.parts, inputs.root, solver_settings, layout=layout)
            entries = merge_frames([])
            for group in groups:
                used = np.asarray(group.frames, dtype=np.int64)
                entries.append({"parts": tuple(group.parts), "pose_driven": group.pose_driven,
                                "keep": group.keep, "pairs": np.asarray(group.pairs).reshape(-1, 2),
                                "first": frames[int(used.min())], "last": frames[int(used.max())]})
        else:
            entries = merge_frames([(frame, core.detect_contacts(
                inputs.source_rest, p, inputs.polygons, inputs.parts, inputs.root, solver_settings, layout=layout))
                for frame, p in zip(frames, posed)])
        where = f"frame {frames[0]}" if len(frames) == 1 else f"frames {frames[0]}-{frames[-1]}"
        store_groups(settings, entries, f"'{inputs.posed_source.name}', {where}")
        body = [e for e in entries if e["parts"][1] != core.contacts.GROUND]
        self.report({'INFO'}, f"{len(entries)} contact groups on {where} ({len(body)} between parts, "
                              f"{len(entries) - len(body)} with the ground)")
        return {'FINISHED'}


class CST_OT_show_contacts(ObjectsPoll, bpy.types.Operator):
    """Select the vertices of contact groups on the Posed Source in Edit Mode"""

    bl_idname = "shape_transfer.show_contacts"
    bl_label = "Show Contacts"
    bl_options = {'REGISTER', 'UNDO'}

    which: bpy.props.EnumProperty(
        name="Groups",
        items=(('ACTIVE', "Active", "The contact group selected in the list"),
               ('KEPT', "Kept", "Every group the next transfer keeps"),
               ('ALL', "All", "Every listed group")),
        default='KEPT')

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None or settings.posed_source is None:
            cls.poll_message_set("Pick the Posed Source first")
            return False
        if not len(settings.contacts):
            cls.poll_message_set("Detect contacts first")
            return False
        return True

    @reports_errors
    def execute(self, context):
        settings = settings_of(context)
        obj = settings.posed_source
        items = list(settings.contacts)
        if self.which == 'ACTIVE':
            items = items[settings.contacts_index:settings.contacts_index + 1]
        elif self.which == 'KEPT':
            items = [item for item in items if item.keep]
        pairs = [decode_pairs(item.pairs) for item in items]
        vertices = np.unique(np.concatenate([p.ravel() for p in pairs] or [np.zeros(0, dtype=np.int64)]))
        vertices = vertices[vertices >= 0]  # -1 stands for the ground
        n = len(obj.data.vertices)
        if len(vertices) and vertices.max() >= n:
            raise mesh_io.MeshInputError(
                f"the contact list refers to vertex {vertices.max()} but '{obj.name}' has {n}: detect again")
        select_vertices_in_edit_mode(context, obj, vertices)
        self.report({'INFO'}, f"Selected {len(vertices)} vertices of {len(items)} contact groups on '{obj.name}'")
        return {'FINISHED'}


classes = (CST_OT_detect_contacts, CST_OT_show_contacts)
