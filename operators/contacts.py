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
from .jobs import StepJob
from .common import (ObjectsPoll, check_source_placement, gather_inputs, plural, reports_errors,
                     select_vertices_in_edit_mode, settings_of)
from .solver import checked_settings
from .transfer import TransferDriver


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


class DetectJob(StepJob):
    """Contact detection as a ``jobs.StepJob`` (the modal driver of
    ``transfer.TransferDriver`` runs it like the transfer): read one frame per step (main
    thread), detect in a worker thread that touches no Blender data (progress per
    frame), then store the groups in the list. ``cancel()`` stops after the current
    frame and leaves the contact list as it was. Bad input raises from the constructor,
    before anything changed; the playhead is restored after reading.
    """

    cancel_status = "Cancelling: the contact list stays as it was…"

    def __init__(self, context, frames):
        super().__init__(context, frames)
        settings = settings_of(context)
        self.inputs = gather_inputs(settings)
        self.settings = checked_settings(settings)
        self.layout = core.parts.part_layout(self.inputs.polygons, self.inputs.parts, self.inputs.root)
        # ground contacts are along Z: a lying or tilted Source is refused here as by the transfer
        check_source_placement(self.inputs)
        core.placement.check_upright(self.inputs.source_rest, {"source": f"Source '{self.inputs.source.name}'"})
        self.posed_name = self.inputs.posed_source.name
        self.detected = 0  # frames detected (worker thread)
        self.entries = None
        self.message = ""

    @property
    def fraction(self):
        count = len(self.frames)
        return (len(self.posed) + self.detected + (self.phase == 'DONE')) / (2 * count + 1)

    @property
    def status(self):
        count = len(self.frames)
        if self.phase == 'READ':
            return f"Reading frame {len(self.posed) + 1} of {count}"
        if self.phase == 'SOLVE':
            return f"Detecting contacts: frame {min(self.detected + 1, count)} of {count}"
        if self.phase == 'WRITE':
            return "Storing the contact groups"
        return "Cancelled" if self.cancelled else "Done"

    def read_frame(self, scene, frame):
        posed = bpy.data.objects.get(self.posed_name)
        if posed is None:
            raise mesh_io.MeshInputError(f"object {self.posed_name} disappeared during the detection")
        return self.inputs.drive_posed(mesh_io.posed_vertices(posed, frame=frame, scene=scene))

    def work(self):
        try:
            self.entries = self._detect()
        except core.errors.Cancelled:
            self.entries = None
            raise

    def has_output(self):
        return self.entries is not None

    def write(self, scene):
        self._store(scene)

    def _detect(self):
        inp, frames = self.inputs, self.frames
        if len(frames) == 1:
            groups = core.detect_contacts(inp.source_rest, self.posed[0], inp.polygons, inp.parts, inp.root,
                                          self.settings, layout=self.layout)
            self.detected = 1
            return merge_frames([(frames[0], groups)])

        def progress(index, _count):
            self.detected = index + 1
            return self.cancelled

        # The same merged groups the bake uses (frames are indices into the range).
        groups = core.detect_animation_contacts(inp.source_rest, np.stack(self.posed), inp.polygons,
                                                inp.parts, inp.root, self.settings, layout=self.layout,
                                                progress=progress)
        entries = []
        for group in groups:
            used = np.asarray(group.frames, dtype=np.int64)
            entries.append({"parts": tuple(group.parts), "pose_driven": group.pose_driven,
                            "keep": group.keep, "pairs": np.asarray(group.pairs).reshape(-1, 2),
                            "first": frames[int(used.min())], "last": frames[int(used.max())]})
        return entries

    def _store(self, scene):
        frames, entries = self.frames, self.entries
        where = f"frame {frames[0]}" if len(frames) == 1 else f"frames {frames[0]}-{frames[-1]}"
        store_groups(scene.shape_transfer, entries, f"'{self.posed_name}', {where}")
        body = sum(1 for e in entries if e["parts"][1] != core.contacts.GROUND)
        self.message = (f"{plural(len(entries), 'contact group')} on {where} ({body} between parts, "
                        f"{len(entries) - body} with the ground)")


class CST_OT_detect_contacts(TransferDriver, ObjectsPoll, bpy.types.Operator):
    """Find the contacts of the posed source (vertex pairs of different parts closer than the threshold)"""

    bl_idname = "shape_transfer.detect_contacts"
    bl_label = "Detect Contacts"
    bl_options = {'REGISTER', 'UNDO'}

    scope: bpy.props.EnumProperty(
        name="Frames",
        description="Which frames of the posed source to detect the contacts on",
        items=(('CURRENT', "Current Frame", "Contacts of the posed source at the current frame"),
               ('RANGE', "Frame Range", "Contacts at any frame of the bake's frame range (merged per part pair)")),
        default='CURRENT')

    @classmethod
    def description(cls, _context, properties):
        if properties.scope == 'RANGE':
            return ("Find the contacts at every frame of the bake's frame range, merged per part pair "
                    "(shows progress; Esc cancels and leaves the list as it was)")
        return ("Find the contacts of the posed source at the current frame: vertex pairs of "
                "different parts closer than the contact threshold, and vertices on the ground")

    def make_job(self, context):
        from .solver import frame_range

        scene = context.scene
        frames = [scene.frame_current] if self.scope == 'CURRENT' else frame_range(scene, settings_of(context))
        return DetectJob(context, frames)

    def finish(self, _context, job):
        if job.entries is None or job.phase != 'DONE' or not job.message:
            self.report({'WARNING'}, f"Cancelled after {job.detected} of {len(job.frames)} frames: "
                                     "the contact list is unchanged")
            return {'CANCELLED'}
        self.report({'INFO'}, job.message)
        return {'FINISHED'}

    def runs_modally(self, context):
        # one frame is quick: no modal run for the current frame
        return self.scope != 'CURRENT' and super().runs_modally(context)


class CST_OT_show_contacts(ObjectsPoll, bpy.types.Operator):
    """Select the vertices of contact groups on the Posed Source in Edit Mode"""

    bl_idname = "shape_transfer.show_contacts"
    bl_label = "Show Contacts"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def description(cls, _context, properties):
        return {'ACTIVE': "Select the vertices of the contact group selected in the list, on the Posed "
                          "Source in Edit Mode",
                'KEPT': "Select the vertices of every contact group the next transfer keeps, on the "
                        "Posed Source in Edit Mode"}.get(properties.which, cls.__doc__)

    which: bpy.props.EnumProperty(
        name="Groups",
        description="Which contact groups' vertices to select",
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
        from . import source_topology

        if source_topology.applies(settings):   # template vertices -> the Source's vertices bound to them
            vertices = source_topology.template_vertices_on_source(
                source_topology.load(source_topology.fit_object(settings), settings.source), vertices)
        n = len(obj.data.vertices)
        if len(vertices) and vertices.max() >= n:
            raise mesh_io.MeshInputError(
                f"the contact list refers to vertex {vertices.max()} but '{obj.name}' has {n}: detect again")
        select_vertices_in_edit_mode(context, obj, vertices)
        self.report({'INFO'}, f"Selected {plural(len(vertices), 'vertex', 'vertices')} of "
                              f"{plural(len(items), 'contact group')} on '{obj.name}'")
        return {'FINISHED'}


classes = (CST_OT_detect_contacts, CST_OT_show_contacts)
