# SPDX-License-Identifier: GPL-3.0-or-later
"""Load Motion (BVH): a motion-capture clip onto the armature that deforms the Posed Source.

Reading: Blender's own BVH parser (``io_anim_bvh.import_bvh.read_bvh``, bundled with
Blender 4.2 and 5.0). Its operator is not used: it builds an armature with mode switches in
the user's scene, needs an active object and changes the selection; the parser alone
gives the joints, offsets, rotation orders and channels, and ``core.mocap`` does the rest
without touching the file. Mapping, rest matching, scaling, resampling and grounding are
``core.mocap`` / ``core.bone_maps``; this module reads the rig and writes the action.

Writing: a new action on the armature (keys from the scene's start frame, one per frame
at the scene's rate; the scene's frame range is set to the clip). The armature's previous
action is kept with a fake user (nothing is lost; reassign it in the Action editor).
Only the armature's animation changes: the meshes are never modified. Undoable.
"""

from __future__ import annotations

import os
import pathlib

import bpy
import numpy as np
from mathutils import Matrix, Quaternion

from ..core import bone_maps, mocap
from ..core.mocap import MotionError
from . import mesh_io
from .common import settings_of

SOLE_BAND = 0.02   # metres above the rest mesh's lowest vertex that count as the soles


def _bvh_parser():
    try:
        from io_anim_bvh import import_bvh
    except ImportError:  # not on sys.path: look in Blender's add-on folders
        import addon_utils
        import importlib
        import sys
        for path in addon_utils.paths():
            if os.path.isdir(os.path.join(path, "io_anim_bvh")):
                if path not in sys.path:
                    sys.path.append(path)
                break
        try:
            import_bvh = importlib.import_module("io_anim_bvh.import_bvh")
        except ImportError as error:
            raise MotionError("Blender's BVH importer (io_anim_bvh) is not available in this "
                              "Blender") from error
    return import_bvh


def read_clip(filepath) -> mocap.Clip:
    """A BVH file as a ``core.mocap.Clip``; MotionError for a missing or non-BVH file."""
    path = pathlib.Path(bpy.path.abspath(str(filepath)))
    if not path.is_file():
        raise MotionError(f"motion file '{path}' does not exist")
    with open(path, "rb") as fh:
        head = fh.read(64).lstrip()
    if not head.upper().startswith(b"HIERARCHY"):
        raise MotionError(f"'{path.name}' is not a BVH file (it does not start with HIERARCHY)")
    import_bvh = _bvh_parser()
    try:
        nodes, frame_time, frame_count = import_bvh.read_bvh(
            bpy.context, str(path), rotate_mode='NATIVE', global_scale=1.0)
    except Exception as error:  # the parser raises plain exceptions on broken files
        raise MotionError(f"'{path.name}' could not be read as BVH "
                          f"({type(error).__name__}: {error})") from error
    ordered = import_bvh.sorted_nodes(nodes)
    if not ordered:
        raise MotionError(f"'{path.name}' has no joints")
    index = {node.name: i for i, node in enumerate(ordered)}
    data = np.array([node.anim_data[1:] for node in ordered], dtype=np.float64)  # (b, f, 6)
    if data.ndim != 3 or data.shape[1] == 0:
        raise MotionError(f"'{path.name}' has no motion frames")
    if frame_count is not None and data.shape[1] != frame_count:
        raise MotionError(f"'{path.name}' declares {frame_count} frames but holds {data.shape[1]}")
    end_sites = np.full((len(ordered), 3), np.nan)
    for i, node in enumerate(ordered):
        if node.rest_tail_local is not None and not node.children:
            end_sites[i] = np.array(node.rest_tail_local) - np.array(node.rest_head_local)
    return mocap.Clip(
        name=path.stem,
        joints=tuple(node.name for node in ordered),
        parents=np.array([index[node.parent.name] if node.parent else -1 for node in ordered]),
        offsets=np.array([tuple(node.rest_head_local) for node in ordered], dtype=np.float64),
        end_sites=end_sites,
        rot_orders=tuple(node.rot_order_str if node.has_rot else "XYZ" for node in ordered),
        has_location=np.array([node.has_loc for node in ordered]),
        locations=data[:, :, :3].transpose(1, 0, 2).copy(),
        angles=data[:, :, 3:].transpose(1, 0, 2).copy(),
        frame_time=float(frame_time) if frame_time else 1.0 / 30.0)


def rig_of(armature_object) -> mocap.Rig:
    """The armature's rest skeleton in armature space (bones ordered parents first)."""
    bones = armature_object.data.bones
    order, placed = [], set()

    def visit(bone):
        if bone.name in placed:
            return
        if bone.parent is not None:
            visit(bone.parent)
        placed.add(bone.name)
        order.append(bone)

    for bone in bones:
        visit(bone)
    index = {b.name: i for i, b in enumerate(order)}
    return mocap.Rig(names=tuple(b.name for b in order),
                     parents=np.array([index[b.parent.name] if b.parent else -1 for b in order]),
                     heads=np.array([tuple(b.head_local) for b in order], dtype=np.float64),
                     tails=np.array([tuple(b.tail_local) for b in order], dtype=np.float64))


def skin_of(mesh_object, armature_object, rig: mocap.Rig):
    """The rest mesh in armature space: (points (n, 3), skin weights (n, b) over the rig's
    bones (rows normalised; unweighted vertices get all-zero rows), vertex normals (n, 3))."""
    from ..core.mesh import triangulate, vertex_normals

    world = mesh_io.rest_vertices(mesh_object)
    names, weights = mesh_io.vertex_group_weights(mesh_object, names=None)
    bone_index = {n: i for i, n in enumerate(rig.names)}
    W = np.zeros((len(world), len(rig.names)))
    for g, name in enumerate(names):
        if name in bone_index:
            W[:, bone_index[name]] = weights[:, g]
    total = W.sum(axis=1)
    W[total > 0] /= total[total > 0, None]
    inv = np.linalg.inv(np.array(armature_object.matrix_world))
    points = world @ inv[:3, :3].T + inv[:3, 3]
    normals = vertex_normals(points, triangulate(mesh_io.polygons(mesh_object)))
    return points, W, normals


def sole_points(mesh_object, armature_object, rig: mocap.Rig, skin=None):
    """The rest mesh's lowest vertices (within SOLE_BAND of the lowest) in armature space,
    with their skin weights over the rig's bones (rows normalised). ``skin``: ``skin_of``'s
    result if the caller has it."""
    world = mesh_io.rest_vertices(mesh_object)
    low = np.flatnonzero(world[:, 2] < world[:, 2].min() + SOLE_BAND)
    points, W, _ = skin_of(mesh_object, armature_object, rig) if skin is None else skin
    keep = W[low].sum(axis=1) > 0
    if not keep.any():
        raise MotionError(f"'{mesh_object.name}': its lowest vertices have no weights of "
                          f"armature '{armature_object.name}'")
    return points[low[keep]], W[low[keep]]


def _bone_basis(armature_object, rig: mocap.Rig, motion: mocap.Motion):
    """Pose-bone matrices (f, b, 4, 4): basis_j = M_j^-1 (G_parent^-1 G_j) M_j."""
    from ..core import body_data

    G = body_data.bone_transforms(rig.parents, rig.heads, motion.rotations, motion.root_translation)
    f, b = G.shape[:2]
    G4 = np.zeros((f, b, 4, 4))
    G4[..., :3, :] = G
    G4[..., 3, 3] = 1.0
    rel = G4.copy()
    child = rig.parents >= 0
    rel[:, child] = np.linalg.inv(G4[:, rig.parents[child]]) @ G4[:, child]
    M = np.array([np.array(armature_object.data.bones[n].matrix_local) for n in rig.names])
    return np.linalg.inv(M)[None] @ rel @ M[None]


def key_motion(armature_object, rig: mocap.Rig, motion: mocap.Motion, first_frame: int, name: str):
    """A new action on the armature with ``motion`` keyed from ``first_frame``; the previous
    action (if any) gets a fake user. Every bone's rotation is keyed in its own rotation
    mode; parentless bones also get their location. Returns (action, previous action)."""
    from scipy.spatial.transform import Rotation

    basis = _bone_basis(armature_object, rig, motion)
    f, b = basis.shape[:2]
    q = Rotation.from_matrix(basis[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(f, b, 4)
    q = q[..., [3, 0, 1, 2]]                                  # (w, x, y, z)
    for i in range(1, f):                                    # shortest path between keys
        flip = np.sum(q[i] * q[i - 1], axis=-1) < 0
        q[i, flip] *= -1
    previous = armature_object.animation_data.action if armature_object.animation_data else None
    if previous is not None:
        previous.use_fake_user = True
    frames = first_frame + np.arange(f)
    action, new_fcurve = mesh_io.new_action(armature_object, name, 'OBJECT')
    for j, bone in enumerate(rig.names):
        pose_bone = armature_object.pose.bones[bone]
        path = f'pose.bones["{bpy.utils.escape_identifier(bone)}"]'
        mode = pose_bone.rotation_mode
        if mode == 'QUATERNION':
            channels, values = "rotation_quaternion", q[:, j]
        elif mode == 'AXIS_ANGLE':
            channels = "rotation_axis_angle"
            values = np.empty((f, 4))
            for k in range(f):
                axis, angle = Quaternion(q[k, j]).to_axis_angle()
                values[k] = (angle, *axis)
        else:
            channels = "rotation_euler"
            values = np.empty((f, 3))
            previous_euler = None
            for k in range(f):
                e = Quaternion(q[k, j]).to_euler(mode, previous_euler) if previous_euler is not None \
                    else Quaternion(q[k, j]).to_euler(mode)
                values[k] = e
                previous_euler = e
        for axis in range(values.shape[1]):
            mesh_io.write_fcurve(new_fcurve, f"{path}.{channels}", frames, values[:, axis], index=axis)
        if rig.parents[j] < 0:
            for axis in range(3):
                mesh_io.write_fcurve(new_fcurve, path + ".location", frames, basis[:, j, axis, 3], index=axis)
        else:
            pose_bone.location = (0.0, 0.0, 0.0)
        pose_bone.scale = (1.0, 1.0, 1.0)
    return action, previous


def load_motion(context, mesh_object, filepath, clip_preset=None, rig_preset=None, rest="AUTO",
                ground=True, first_frame=None, clear_arms=True):
    """Put the BVH clip onto the armature deforming ``mesh_object``; returns a dict for the
    report: armature, action, previous action, frames, mapping, scale, warnings.
    Raises MotionError (nothing changed) for bad input."""
    armature_object = mesh_io.armature_of(mesh_object)
    if armature_object is None:
        raise MotionError(f"'{mesh_object.name}' has no armature: Load Motion drives the armature "
                          f"of its Armature modifier")
    clip = read_clip(filepath)
    rig = rig_of(armature_object)
    bone_map = bone_maps.map_bones(clip.joints, rig.names, clip_preset, rig_preset)
    if not bone_map.pairs:
        raise MotionError(f"no joint of '{clip.name}' ({mesh_io.plural(len(clip.joints), 'joint')}: "
                          f"{', '.join(clip.joints[:6])}{', ...' if len(clip.joints) > 6 else ''}) "
                          f"has a known name for armature '{armature_object.name}' "
                          f"({mesh_io.plural(len(rig.names), 'bone')}); presets: {', '.join(bone_maps.PRESETS)}")
    if bone_map.missing:
        raise MotionError(f"armature '{armature_object.name}' has no bone for the clip's "
                          f"{', '.join(bone_map.missing)} (preset "
                          f"{bone_maps.PRESET_LABELS.get(bone_map.rig_preset, 'none')}; "
                          f"mapped {len(bone_map)} of {len(clip.joints)} joints)")
    scene = context.scene
    fps = scene.render.fps / scene.render.fps_base
    motion = mocap.retarget(clip, rig, bone_map, fps, rest=rest)
    warnings = []
    skin = skin_of(mesh_object, armature_object, rig) if clear_arms or ground else None
    if clear_arms:
        mocap.clear_arms(rig, motion, bone_map, *skin)
    if ground:
        points, weights = sole_points(mesh_object, armature_object, rig, skin)
        mocap.ground(rig, motion, points, weights, np.array(armature_object.matrix_world))
    if abs(motion.floor_gap) > 0.35:
        where = "above" if motion.floor_gap > 0 else "below"
        warnings.append(f"the clip never touches its floor: its lowest joint stays "
                        f"{abs(motion.floor_gap):.2f} leg lengths {where} it"
                        + ("; its lowest frame was put on the ground" if ground else ""))
    start = scene.frame_start if first_frame is None else int(first_frame)
    action, previous = key_motion(armature_object, rig, motion, start,
                                  f"{armature_object.name} {clip.name}")
    scene.frame_start, scene.frame_end = start, start + motion.frame_count - 1
    scene.frame_set(start)
    return {"armature": armature_object, "action": action, "previous": previous,
            "clip": clip, "motion": motion, "map": bone_map, "frames": (start, start + motion.frame_count - 1),
            "warnings": warnings}


PRESET_ITEMS = [('AUTO', "Automatic", "The preset whose names the skeleton has most of")] + [
    (key, label, f"Bone names of {label}") for key, label in bone_maps.PRESET_LABELS.items()]


def _preset(value):
    return None if value == 'AUTO' else value


class CST_OT_load_motion(bpy.types.Operator):
    """Load a BVH motion-capture clip onto the armature of the Posed Source (mapped by bone names, scaled to its legs, resampled to the scene's frame rate)"""

    bl_idname = "shape_transfer.load_motion"
    bl_label = "Load Motion (BVH)…"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: bpy.props.StringProperty(name="File", subtype='FILE_PATH', options={'SKIP_SAVE'},
                                       description="The BVH file to load")
    filter_glob: bpy.props.StringProperty(default="*.bvh", options={'HIDDEN'},
                                          description="Files shown in the file browser")
    clip_preset: bpy.props.EnumProperty(name="Clip Names", items=PRESET_ITEMS, default='AUTO',
                                        description="Bone-name convention of the clip")
    rig_preset: bpy.props.EnumProperty(name="Rig Names", items=PRESET_ITEMS, default='AUTO',
                                       description="Bone-name convention of the armature")
    rest: bpy.props.EnumProperty(
        name="Clip Rest", default='AUTO',
        items=[('AUTO', "Automatic", "The first frame when it is a calibration pose (CMU's T-pose), "
                                     "else the skeleton's rest"),
               ('FIRST_FRAME', "First Frame", "The first frame is the clip's rest (and is dropped)"),
               ('SKELETON', "Skeleton", "The skeleton's rest (all rotations zero)")],
        description="Which pose of the clip corresponds to the armature's rest")
    ground: bpy.props.BoolProperty(name="Put on the Ground", default=True,
                                   description="Move the clip up or down so that the lowest sole "
                                               "vertex of its lowest frame is at z = 0")
    clear_arms: bpy.props.BoolProperty(name="Keep Hands Out of the Body", default=True,
                                       description="Turn the upper arms out where the copied swing "
                                                   "would put a hand or forearm inside the trunk or "
                                                   "thighs of this body (other proportions than the actor's)")

    @classmethod
    def poll(cls, context):
        settings = settings_of(context)
        if settings is None:
            cls.poll_message_set("The add-on's scene settings are missing")
            return False
        obj = settings.posed_source or settings.source
        if obj is None:
            cls.poll_message_set("Pick a Posed Source (a mesh deformed by an armature) first")
            return False
        if mesh_io.armature_of(obj) is None:
            cls.poll_message_set(f"'{obj.name}' has no armature to drive")
            return False
        if context.mode != 'OBJECT':
            cls.poll_message_set("Switch to Object Mode first")
            return False
        return True

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        settings = settings_of(context)
        obj = settings.posed_source or settings.source
        try:
            out = load_motion(context, obj, self.filepath, _preset(self.clip_preset),
                              _preset(self.rig_preset), self.rest, self.ground,
                              clear_arms=self.clear_arms)
        except MotionError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        bone_map, motion = out["map"], out["motion"]
        start, end = out["frames"]
        text = (f"Loaded '{out['clip'].name}' onto '{out['armature'].name}': frames {start}-{end} "
                f"({out['clip'].frame_count} at {out['clip'].fps:.0f} fps -> {motion.frame_count} at "
                f"{motion.fps:g} fps), {len(bone_map)} of {len(out['clip'].joints)} joints mapped "
                f"({bone_maps.PRESET_LABELS.get(bone_map.clip_preset, 'same names')} -> "
                f"{bone_maps.PRESET_LABELS.get(bone_map.rig_preset, 'same names')}), "
                f"scale {motion.scale:.4f} m per unit")
        if out["previous"] is not None:
            text += f"; previous action '{out['previous'].name}' kept"
        self.report({'INFO'}, text)
        if bone_map.unknown:
            self.report({'WARNING'}, f"{mesh_io.plural(len(bone_map.unknown), 'joint')} not used (no bone "
                                     f"on '{out['armature'].name}'): {', '.join(bone_map.unknown)}")
        for warning in out["warnings"]:
            self.report({'WARNING'}, warning)
        return {'FINISHED'}


classes = (CST_OT_load_motion,)
