# SPDX-License-Identifier: GPL-3.0-or-later
"""Add Demo Characters: the shipped MakeHuman bodies (CC0, ``data/``) ready to try.

Builds, in a new collection "Shape Transfer Demo":
  ``average_male``      the source in its rest A-pose, skinned to ``average_male_rig``
                        (the MakeHuman default rig; skin weights as vertex groups)
                        which plays the walk cycle as a keyed action — the posed source
                        is the same object
  ``fat_male``, ``child``  two targets in their rest A-pose, side by side
Every mesh carries the 17 parts as vertex groups. Bones named like a part (``head``,
``foot.L``, ``foot.R``) get a ``_bone`` suffix: a vertex group is a part or a bone's
weights, never both. The scene settings are filled in (objects, parts, root, frame range).

``motion='CMU'``: the source is skinned to MPFB2's ``cmu_mb`` rig instead (31 bones named
like the CMU BVH joints; ``data/rig_cmu_mb.npz``) and the shipped CMU walk
(``data/mocap/cmu_12_01_walk.bvh``) is loaded onto it with Load Motion.
"""

from __future__ import annotations

from types import SimpleNamespace

import bpy
import numpy as np
from mathutils import Matrix

from ..core import body_data
from ..core.mocap import MotionError
from . import mesh_io
from .common import SceneObjectModePoll, settings_of
from .segmentation import fill_part_list

CMU_CLIP = body_data._PKG / "data" / "mocap" / "cmu_12_01_walk.bvh"

SOURCE = "average_male"
TARGETS = ("fat_male", "child")
MOTION = "walk"
COLLECTION = "Shape Transfer Demo"
SPACING = 1.0  # metres between the characters along X


def _bone_name(name, part_names):
    if name not in part_names:
        return name
    stem, dot, side = name.rpartition(".")
    return f"{stem}_bone.{side}" if dot and side in ("L", "R") else f"{name}_bone"


def body_mesh(name, topology, vertices, collection, x=0.0):
    """A mesh object of the shared topology with the 17 parts as vertex groups."""
    polys = np.asarray(topology.polygons, dtype=np.int64)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(polys.size)
    mesh.loops.foreach_set("vertex_index", polys.ravel().astype(np.int32))
    mesh.polygons.add(len(polys))
    mesh.polygons.foreach_set("loop_start", (np.arange(len(polys)) * polys.shape[1]).astype(np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(len(polys), dtype=bool))
    mesh.update(calc_edges=True)
    obj = bpy.data.objects.new(name, mesh)
    obj.location.x = x
    collection.objects.link(obj)
    mesh_io.write_parts(obj, topology.parts)
    return obj


def _rig(name, topology, body, collection, context, rig_data=None):
    """The armature of ``topology``'s bones at ``body``'s joints, or of ``rig_data``'s
    (a ``body_data.RigData``) when given."""
    armature = bpy.data.armatures.new(name)
    rig = bpy.data.objects.new(name, armature)
    collection.objects.link(rig)
    if rig_data is not None:
        topology = SimpleNamespace(bone_names=rig_data.bone_names, bone_parents=rig_data.bone_parents,
                                   part_names=topology.part_names)
        body = SimpleNamespace(bone_heads=rig_data.heads[body.name], bone_tails=rig_data.tails[body.name])
    names = [_bone_name(b, topology.part_names) for b in topology.bone_names]
    context.view_layer.objects.active = rig
    with context.temp_override(active_object=rig, object=rig, selected_objects=[rig]):
        bpy.ops.object.mode_set(mode='EDIT')
        edit = []
        for j, bone in enumerate(names):
            eb = armature.edit_bones.new(bone)
            head, tail = body.bone_heads[j], body.bone_tails[j]
            if np.linalg.norm(tail - head) < 1e-4:  # Blender drops zero-length bones
                tail = head + (0.0, 0.0, 0.01)
            eb.head, eb.tail = head.tolist(), tail.tolist()
            if topology.bone_parents[j] >= 0:
                eb.parent = edit[topology.bone_parents[j]]
            edit.append(eb)
        bpy.ops.object.mode_set(mode='OBJECT')
    return rig, names


def _skin(obj, topology, names, weights=None):
    """Skin weights as one vertex group per bone (one add() per distinct weight)."""
    weights = (topology.weights if weights is None else weights).tocsc()
    for j, bone in enumerate(names):
        rows = weights.indices[weights.indptr[j]:weights.indptr[j + 1]]
        if not len(rows):
            continue
        values = np.round(weights.data[weights.indptr[j]:weights.indptr[j + 1]], 4)
        group = obj.vertex_groups.new(name=bone)
        for value in np.unique(values):
            group.add(rows[values == value].tolist(), float(value), 'REPLACE')
    modifier = obj.modifiers.new("Armature", 'ARMATURE')
    return modifier


def looped_motion(pose, frames):
    """``frames`` frames of a cycle: rotations repeat, the root keeps walking forward."""
    count = pose.frame_count
    index = np.arange(frames) % count
    laps = np.arange(frames) // count
    # Displacement of one lap: the last step continued by one frame.
    lap = pose.root_translation[-1] - pose.root_translation[0] \
        + (pose.root_translation[-1] - pose.root_translation[-2])
    lap[2] = 0.0
    return pose.rotations[index], pose.root_translation[index] + laps[:, None] * lap


def _key_motion(rig, topology, body, names, rotations, translation, first_frame):
    """Key every pose bone in bulk: basis_j = M_j^-1 (G_parent^-1 G_j) M_j, with G the
    world transforms of ``body_data`` and M_j the bone's rest matrix."""
    G = body_data.bone_transforms(topology.bone_parents, body.bone_heads, rotations, translation)
    f, b = G.shape[:2]
    G4 = np.zeros((f, b, 4, 4))
    G4[..., :3, :] = G
    G4[..., 3, 3] = 1.0
    parents = topology.bone_parents
    rel = G4.copy()
    child = parents >= 0
    rel[:, child] = np.linalg.inv(G4[:, parents[child]]) @ G4[:, child]
    M = np.array([np.array(rig.data.bones[n].matrix_local) for n in names])
    basis = np.linalg.inv(M)[None] @ rel @ M[None]
    quats = np.empty((f, b, 4))
    for k in range(f):
        for j in range(b):
            q = Matrix(basis[k, j].tolist()).to_quaternion()
            if k and np.dot(quats[k - 1, j], q) < 0:  # shortest path between keys
                q.negate()
            quats[k, j] = q
    frames = first_frame + np.arange(f)
    _action, new_fcurve = mesh_io.new_action(rig, f"{rig.name} {MOTION}", 'OBJECT')
    for j, bone in enumerate(names):
        rig.pose.bones[bone].rotation_mode = 'QUATERNION'
        path = f'pose.bones["{bone}"]'
        for axis in range(4):
            mesh_io.write_fcurve(new_fcurve, path + ".rotation_quaternion", frames, quats[:, j, axis], index=axis)
        if parents[j] < 0:
            for axis in range(3):
                mesh_io.write_fcurve(new_fcurve, path + ".location", frames, basis[:, j, axis, 3], index=axis)
    return int(frames[0]), int(frames[-1])


def build_characters(context, frames=None, first_frame=1, collection=None, motion='WALK'):
    """Build the demo bodies into ``collection`` (default: a new "Shape Transfer Demo"
    collection of the scene); the add-on's settings are not touched, so a script or
    tools/demo.py can use it without the add-on registered.

    ``frames``: length of the source's motion (default: one walk cycle, looped when longer;
    ignored for ``motion='CMU'``, the whole clip at the scene's frame rate).
    ``motion``: 'WALK' (the default rig and the synthetic walk cycle) or 'CMU' (the
    ``cmu_mb`` rig and the shipped CMU walk).
    Returns (source, rig, targets, (start, end)).
    """
    topology = body_data.load_topology()
    source_body = body_data.load_body(SOURCE)
    scene = context.scene
    if collection is None:
        collection = bpy.data.collections.new(COLLECTION)
        scene.collection.children.link(collection)

    rig_data = body_data.load_rig("cmu_mb") if motion == 'CMU' else None
    rig, names = _rig(f"{SOURCE}_rig", topology, source_body, collection, context, rig_data)
    source = body_mesh(SOURCE, topology, source_body.rest, collection)
    _skin(source, topology, names, None if rig_data is None else rig_data.weights).object = rig
    source.parent = rig
    if motion == 'CMU':
        from .motion import load_motion

        scene.frame_start = first_frame
        start, end = load_motion(context, source, CMU_CLIP, first_frame=first_frame)["frames"]
    else:
        pose = body_data.load_pose(SOURCE, MOTION)
        rotations, translation = looped_motion(pose, frames or pose.frame_count)
        start, end = _key_motion(rig, topology, source_body, names, rotations, translation, first_frame)
    targets = [body_mesh(name, topology, body_data.load_body(name).rest, collection, x=SPACING * (i + 1))
               for i, name in enumerate(TARGETS)]
    scene.frame_start, scene.frame_end = start, end
    scene.frame_set(start)
    return source, rig, targets, (start, end)


def add_demo_characters(context, frames=None, first_frame=1, motion='WALK'):
    """Build the demo into the current scene and pick it in the add-on's settings;
    returns (source, targets, (start, end))."""
    source, _rig_object, targets, (start, end) = build_characters(context, frames, first_frame,
                                                                  motion=motion)
    topology = body_data.load_topology()
    settings = settings_of(context)
    settings.source = settings.posed_source = source
    settings.target = targets[0]
    settings.use_scene_range = True
    fill_part_list(settings, source, names=set(topology.part_names), root=topology.root)
    settings.validation, settings.validation_ok = "", False
    settings.contacts.clear()
    for obj in context.view_layer.objects:
        obj.select_set(False)
    context.view_layer.objects.active = source
    return source, targets, (start, end)


class CST_OT_add_demo_characters(SceneObjectModePoll, bpy.types.Operator):
    """Add the shipped demo bodies: a rigged walking source and two targets, segmented and picked"""

    bl_idname = "shape_transfer.add_demo_characters"
    bl_label = "Add Demo Characters"
    bl_options = {'REGISTER', 'UNDO'}

    frames: bpy.props.IntProperty(
        name="Frames", default=0, min=0, soft_max=500,
        description="Length of the source's walk (0: one cycle; longer walks loop the cycle)")
    motion: bpy.props.EnumProperty(
        name="Motion", default='WALK',
        items=[('WALK', "Walk Cycle", "MakeHuman's default rig playing the shipped synthetic walk cycle"),
               ('CMU', "CMU Motion Capture", "MPFB2's cmu_mb rig playing the shipped CMU walk "
                                             "(subject 12, trial 1), loaded with Load Motion")],
        description="The source's rig and motion")

    def execute(self, context):
        try:
            source, targets, (start, end) = add_demo_characters(context, frames=self.frames or None,
                                                                motion=self.motion)
        except (body_data.BodyDataError, MotionError) as error:
            self.report({'ERROR'}, f"The demo data is missing from this installation: {error}")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Added '{source.name}' walking (frames {start}-{end}) and targets "
                              f"{', '.join(t.name for t in targets)}; Target is '{targets[0].name}'")
        return {'FINISHED'}


classes = (CST_OT_add_demo_characters,)
