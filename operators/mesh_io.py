# SPDX-License-Identifier: GPL-3.0-or-later
"""Blender data in and out, as numpy arrays: the one place that reads and writes meshes.

Used by the operators and by the headless batch. Everything is world space,
metres (Blender units), Z up. Reads and writes are bulk (``foreach_get`` /
``foreach_set``); nothing here calls an operator, so it runs in background
mode and inside a modal step alike.

Reading
    ``rest_vertices(obj)``            undeformed mesh (no modifiers, no shape-key mix)
    ``posed_vertices(obj, ...)``      evaluated mesh through the depsgraph (armature,
                                      shape keys, modifiers) at the current or a given frame
    ``frames_vertices(obj, frames)``  the evaluated mesh at each frame, (f, n, 3)
    ``polygons(obj)``                 (m, k) int array, or a list of int arrays for mixed sizes
    ``edges(obj)``                    (e, 2) int array
    ``parts_from_vertex_groups``      part name -> vertex indices
    ``segment_from_armature``         a segmentation preset applied to the skin weights
Writing
    ``write_parts(obj, parts)``       parts as vertex groups (weight 1)
    ``write_result(...)``             a result object: basis = target rest, one shape key
                                      per frame, keyed so each integer frame shows its key;
                                      replaces only the result this scene created for the
                                      same setup (never a duplicate or a renamed copy)
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..core import frame_store
from ..core.inputs import MAX_COORDINATE

#: Custom property on a result object naming the setup that produced it.
SETUP_PROPERTY = "cst_setup"
#: Custom property on a result object listing the frames its shape keys hold.
FRAMES_PROPERTY = "cst_frames"
#: Custom property on a result object and its mesh: the token of the scene's record that owns it.
OWNER_PROPERTY = "cst_owner"
#: Custom property on the scene: setup -> {"object": the result it created, "token", "name"}.
RESULTS_PROPERTY = "cst_results"


class MeshInputError(ValueError):
    """Blender data that cannot be used as given (the message names objects and counts)."""


# --- reading ---------------------------------------------------------------------------

def _article(word):
    return ("an " if word[:1] in "aeiou" else "a ") + word


def plural(count, singular, several=None):
    """'1 vertex', '2 vertices', '0 contact groups': the count with the word agreeing."""
    return f"{count} {singular if count == 1 else (several or singular + 's')}"


def _require_mesh(obj, role="Object"):
    if obj is None:
        raise MeshInputError(f"{role} is not set")
    if obj.type != 'MESH':
        raise MeshInputError(f"{role} '{obj.name}' is {_article(obj.type.lower())}, not a mesh")


def _to_world(local, matrix_world):
    m = np.array(matrix_world, dtype=np.float64)
    return local @ m[:3, :3].T + m[:3, 3]


def _mesh_coordinates(mesh):
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def check_coordinates(obj, coords, where="its mesh"):
    """Raise MeshInputError naming the object, the first bad vertex and its value when
    a world coordinate is NaN, infinite or farther than 10 km from the origin
    (``core.inputs.MAX_COORDINATE``; Blender stores an infinite coordinate as 3.4e38)."""
    ok = (np.abs(coords) <= MAX_COORDINATE).all(axis=1)  # False for NaN too
    if ok.all():
        return coords
    bad = np.flatnonzero(~ok)
    i = int(bad[0])
    value = ", ".join(f"{float(x):.6g}" for x in coords[i])
    what = ("NaN or infinite" if not np.isfinite(coords[i]).all()
            else f"huge (beyond {MAX_COORDINATE / 1000:g} km)")
    raise MeshInputError(
        f"'{obj.name}': {len(bad)} of {len(coords)} vertices of {where} have {what} coordinates "
        f"(first: vertex {i} at ({value}) in world space); Blender stores an infinite coordinate "
        "as 3.4e38: fix or delete that vertex, or check the object's scale")


def rest_vertices(obj) -> np.ndarray:
    """World-space coordinates (n, 3) float64 of the undeformed mesh, metres.

    Ignores modifiers and the shape-key mix: this is the rest shape of an object
    that is also the posed source through an armature. Raises MeshInputError for
    NaN, infinite or huge coordinates (``check_coordinates``).
    """
    _require_mesh(obj)
    return check_coordinates(obj, _to_world(_mesh_coordinates(obj.data), obj.matrix_world),
                             "its undeformed mesh")


def posed_vertices(obj, frame=None, scene=None, depsgraph=None) -> np.ndarray:
    """World-space coordinates (n, 3) float64 of the evaluated mesh, metres.

    With ``frame`` the scene is moved to that frame first (and left there).
    Raises ``MeshInputError`` when the modifier stack changes the vertex count, or
    for NaN, infinite or huge coordinates (``check_coordinates``).
    """
    _require_mesh(obj)
    scene = scene or bpy.context.scene
    if frame is not None and scene.frame_current != int(frame):
        scene.frame_set(int(frame))
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        n_rest, n_eval = len(obj.data.vertices), len(mesh.vertices)
        if n_eval != n_rest:
            raise MeshInputError(
                f"'{obj.name}': its modifiers change the vertex count from {n_rest} to {n_eval}; "
                "disable or apply topology-changing modifiers (Subdivision, Mirror, ...)")
        local = _mesh_coordinates(mesh)
        matrix = evaluated.matrix_world.copy()
    finally:
        evaluated.to_mesh_clear()
    return check_coordinates(obj, _to_world(local, matrix),
                             f"its evaluated mesh at frame {scene.frame_current}")


def frames_vertices(obj, frames, scene=None, progress=None) -> np.ndarray:
    """The evaluated mesh at each frame: (f, n, 3) float64, world space, metres.

    ``progress(i, count)`` is called after each frame; returning True stops early
    (the frames read so far are returned). The scene's frame is restored afterwards.
    """
    _require_mesh(obj)
    scene = scene or bpy.context.scene
    frames = [int(f) for f in frames]
    out = np.empty((len(frames), len(obj.data.vertices), 3), dtype=np.float64)
    original = scene.frame_current
    done = 0
    try:
        for i, frame in enumerate(frames):
            scene.frame_set(frame)
            out[i] = posed_vertices(obj, scene=scene)
            done = i + 1
            if progress is not None and progress(i, len(frames)):
                break
    finally:
        scene.frame_set(original)
    return out[:done]


def polygons(obj):
    """The mesh's polygons: an (m, k) int64 array when all have k corners, else a list of arrays."""
    mesh = obj.data if hasattr(obj, "data") else obj
    count = len(mesh.polygons)
    sizes = np.empty(count, dtype=np.int32)
    starts = np.empty(count, dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    mesh.polygons.foreach_get("loop_start", starts)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    corners = corners.astype(np.int64)
    if count and np.all(sizes == sizes[0]):
        order = (starts[:, None] + np.arange(sizes[0])[None, :]).astype(np.int64)
        return corners[order]
    return [corners[s:s + k] for s, k in zip(starts.tolist(), sizes.tolist())]


def edges(obj) -> np.ndarray:
    """The mesh's edges, (e, 2) int64."""
    mesh = obj.data if hasattr(obj, "data") else obj
    out = np.empty(len(mesh.edges) * 2, dtype=np.int32)
    mesh.edges.foreach_get("vertices", out)
    return out.reshape(-1, 2).astype(np.int64)


def has_negative_scale(obj) -> bool:
    """True when the object's world matrix mirrors (normals and volumes would flip)."""
    return obj.matrix_world.determinant() < 0.0


def vertex_group_weights(obj, names=None):
    """Dense weights of the object's vertex groups: (names, (n, g) float32).

    ``names`` limits and orders the groups (missing names raise ``MeshInputError``).
    There is no bulk read of vertex groups in Blender; one pass over the vertices'
    group memberships is the fastest (a few ms for 14k vertices).
    """
    _require_mesh(obj)
    groups = obj.vertex_groups
    if names is None:
        names = [vg.name for vg in groups]
    missing = [name for name in names if groups.get(name) is None]
    if missing:
        raise MeshInputError(
            f"'{obj.name}' has no vertex group named {', '.join(repr(m) for m in missing)}")
    column = {groups[name].index: j for j, name in enumerate(names)}
    mesh = obj.data
    weights = np.zeros((len(mesh.vertices), len(names)), dtype=np.float32)
    for vertex in mesh.vertices:
        for element in vertex.groups:
            j = column.get(element.group)
            if j is not None:
                weights[vertex.index, j] = element.weight
    return list(names), weights


def parts_from_vertex_groups(obj, names) -> dict:
    """Part name -> sorted int64 vertex indices: the vertices with weight > 0 in each group."""
    names, weights = vertex_group_weights(obj, names)
    return {name: np.flatnonzero(weights[:, j] > 0.0) for j, name in enumerate(names)}


@dataclass
class PartitionReport:
    """How well a segmentation covers a mesh. Vertex indices are int64 arrays."""

    vertex_count: int
    part_count: int
    unassigned: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    overlapping: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    empty_parts: list = field(default_factory=list)
    disconnected_parts: list = field(default_factory=list)
    disconnected_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    #: parts of several separate pieces: (name, piece sizes, largest first)
    island_parts: list = field(default_factory=list)
    #: the vertices of those parts' smaller pieces (all but the largest)
    island_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def ok(self) -> bool:
        return not self.problems()

    def offending_vertices(self) -> np.ndarray:
        return np.unique(np.concatenate(
            [self.unassigned, self.overlapping, self.disconnected_vertices,
             self.island_vertices]).astype(np.int64))

    def problems(self) -> list:
        """Human-readable problems, one line each (empty when the segmentation is usable)."""
        lines = []
        if self.part_count == 0:
            lines.append("no parts chosen")
        if len(self.unassigned):
            k = len(self.unassigned)
            lines.append(f"{k} of {self.vertex_count} vertices {'is' if k == 1 else 'are'} in no part")
        if len(self.overlapping):
            k = len(self.overlapping)
            lines.append(f"{plural(k, 'vertex', 'vertices')} {'is' if k == 1 else 'are'} in more than one part")
        if self.empty_parts:
            lines.append(f"empty parts: {', '.join(self.empty_parts)}")
        if self.disconnected_parts:
            lines.append(
                f"{plural(len(self.disconnected_parts), 'part')} not connected to the root: "
                f"{', '.join(self.disconnected_parts)}")
        for name, sizes in self.island_parts:
            lines.append(f"part '{name}' is {len(sizes)} separate pieces of surface "
                         f"({' + '.join(str(k) for k in sizes)} vertices): one vertex group per piece")
        return lines


def partition_report(vertex_count, parts, mesh_edges=None, root=None, mesh_polygons=None) -> PartitionReport:
    """Check that ``parts`` (name -> indices) cover each vertex exactly once and,
    given the mesh edges and the root part, that every part connects to the root;
    given the polygons, that every part is one connected piece (``core.parts.part_islands``)."""
    counts = np.zeros(vertex_count, dtype=np.int32)
    label = np.full(vertex_count, -1, dtype=np.int64)
    names = list(parts)
    for j, name in enumerate(names):
        idx = np.asarray(parts[name], dtype=np.int64)
        counts[idx] += 1
        label[idx] = j
    report = PartitionReport(
        vertex_count=vertex_count, part_count=len(names),
        unassigned=np.flatnonzero(counts == 0), overlapping=np.flatnonzero(counts > 1),
        empty_parts=[name for name in names if len(parts[name]) == 0])
    if mesh_edges is not None and root in parts and len(mesh_edges):
        a, b = label[mesh_edges[:, 0]], label[mesh_edges[:, 1]]
        cross = (a != b) & (a >= 0) & (b >= 0)
        pairs = {(int(x), int(y)) for x, y in zip(a[cross], b[cross])}
        neighbours = {j: set() for j in range(len(names))}
        for x, y in pairs:
            neighbours[x].add(y)
            neighbours[y].add(x)
        seen, stack = set(), [names.index(root)]
        while stack:
            j = stack.pop()
            if j not in seen:
                seen.add(j)
                stack.extend(neighbours[j] - seen)
        lost = [j for j in range(len(names)) if j not in seen and len(parts[names[j]])]
        report.disconnected_parts = [names[j] for j in lost]
        if lost:
            report.disconnected_vertices = np.flatnonzero(np.isin(label, lost))
    if mesh_polygons is not None and not len(report.overlapping):
        from ..core.parts import part_islands, significant_islands

        islands = significant_islands(part_islands(mesh_polygons, label, len(names)))
        report.island_parts = [(names[q], [len(x) for x in pieces]) for q, pieces in islands.items()]
        smaller = [x for pieces in islands.values() for x in pieces[1:]]
        if smaller:
            report.island_vertices = np.unique(np.concatenate(smaller)).astype(np.int64)
    return report


# --- segmentation presets ----------------------------------------------------------------

def _normalise_bone(name: str) -> str:
    """'mixamorig:LeftForeArm' -> 'leftforearm'; 'L_Elbow' -> 'lelbow'; 'upperarm01.L' -> 'upperarm01l'."""
    name = name.rsplit(":", 1)[-1]
    return re.sub(r"[^a-z0-9]", "", name.lower())


def _sided(table, left_tokens, right_tokens):
    """Expand {'{s}name': 'part.{S}'} into both sides."""
    out = {}
    for pattern, part in table.items():
        for token in left_tokens:
            out[_normalise_bone(pattern.format(s=token))] = part.format(S="L")
        for token in right_tokens:
            out[_normalise_bone(pattern.format(s=token))] = part.format(S="R")
    return out


# Anchor bones: every other bone takes the part of its nearest anchored ancestor,
# so fingers, toes, eyes and twist bones need no entry.
_MPFB = {
    "root": "hips", "spine05": "hips", "spine04": "belly", "spine03": "belly",
    "spine02": "chest", "spine01": "chest", "neck01": "neck", "head": "head",
    # bones renamed so that no bone shares a part's name (the shipped demo rig)
    "headbone": "head", "footbonel": "foot.L", "footboner": "foot.R",
    **{_normalise_bone(k.format(s=s)): v.format(S=S)
       for s, S in (("L", "L"), ("R", "R"))
       for k, v in {
           "pelvis.{s}": "hips", "breast.{s}": "chest", "clavicle.{s}": "chest",
           "shoulder01.{s}": "upperarm.{S}", "upperarm01.{s}": "upperarm.{S}",
           "lowerarm01.{s}": "forearm.{S}", "wrist.{s}": "hand.{S}",
           "upperleg01.{s}": "thigh.{S}", "lowerleg01.{s}": "shin.{S}", "foot.{s}": "foot.{S}",
       }.items()},
}
_MIXAMO = {
    "hips": "hips", "spine": "belly", "spine1": "chest", "neck": "neck", "head": "head",
    **_sided({"{s}Shoulder": "chest", "{s}Arm": "upperarm.{S}", "{s}ForeArm": "forearm.{S}",
              "{s}Hand": "hand.{S}", "{s}UpLeg": "thigh.{S}", "{s}Leg": "shin.{S}",
              "{s}Foot": "foot.{S}"}, ["Left"], ["Right"]),
}
# SMPL names a bone after the joint at its head: L_Hip is the thigh, L_Knee the shin.
_SMPL = {
    "pelvis": "hips", "spine1": "belly", "spine2": "chest", "spine3": "chest",
    "neck": "neck", "head": "head",
    **_sided({"{s}Collar": "chest", "{s}Shoulder": "upperarm.{S}", "{s}Elbow": "forearm.{S}",
              "{s}Wrist": "hand.{S}", "{s}Hip": "thigh.{S}", "{s}Knee": "shin.{S}",
              "{s}Ankle": "foot.{S}"}, ["L_", "left_"], ["R_", "right_"]),
}

#: Preset name -> (label, anchor table of normalised bone names -> part, root part).
SEGMENTATION_PRESETS = {
    'MPFB': ("MakeHuman / MPFB default rig", _MPFB, "hips"),
    'MIXAMO': ("Mixamo", _MIXAMO, "hips"),
    'SMPL': ("SMPL / SMPL-X", _SMPL, "hips"),
}


def armature_of(obj):
    """The armature deforming ``obj``: its first Armature modifier's object, else an armature parent."""
    for modifier in obj.modifiers:
        if modifier.type == 'ARMATURE' and modifier.object is not None:
            return modifier.object
    if obj.parent is not None and obj.parent.type == 'ARMATURE':
        return obj.parent
    return None


def rig_rest(armature):
    """(bone names, (b,) parent indices, -1 = root, (b, 3) rest heads in world metres) of an
    armature object."""
    bones = list(armature.data.bones)
    index = {b.name: i for i, b in enumerate(bones)}
    heads = np.array([tuple(b.head_local) for b in bones], dtype=np.float64).reshape(-1, 3)
    M = np.array(armature.matrix_world, dtype=np.float64)
    return ([b.name for b in bones], np.array([index[b.parent.name] if b.parent else -1 for b in bones],
                                                dtype=np.int64), heads @ M[:3, :3].T + M[:3, 3])


def bone_weights(obj, bone_names):
    """(n, b) float32 skin weights of ``obj`` for each named bone (a zero column for a bone
    without a vertex group)."""
    groups = [name for name in bone_names if obj.vertex_groups.get(name) is not None]
    out = np.zeros((len(obj.data.vertices), len(bone_names)), dtype=np.float32)
    if groups:
        _, W = vertex_group_weights(obj, groups)
        out[:, [list(bone_names).index(g) for g in groups]] = W
    return out


def object_rotation(obj) -> np.ndarray:
    """The object's world rotation (3, 3), without its scale."""
    return np.array(obj.matrix_world.to_quaternion().to_matrix(), dtype=np.float64)


#: A static object whose axes are all further than this from world Z is tilted (degrees).
MAX_OBJECT_TILT = 1.0
_TRANSFORM_PATHS = ("rotation_euler", "rotation_quaternion", "rotation_axis_angle", "delta_rotation_euler",
                    "delta_rotation_quaternion", "matrix_world", "matrix_basis", "matrix_parent_inverse")


def _object_fcurves(obj):
    animation = obj.animation_data
    action = animation.action if animation is not None else None
    curves = list(animation.drivers) if animation is not None else []
    if action is None:
        return curves
    if hasattr(action, "slots"):
        from bpy_extras import anim_utils

        slot = animation.action_slot
        bag = anim_utils.action_get_channelbag_for_slot(action, slot) if slot is not None else None
        return curves + (list(bag.fcurves) if bag is not None else [])
    return curves + list(action.fcurves)


def moves_by_itself(obj) -> bool:
    """True when the object's rotation is animated (keys or drivers on it, a constraint,
    or the same for a parent): its tilt is then motion (a fall), not placement."""
    while obj is not None:
        if len(obj.constraints) or any(c.data_path in _TRANSFORM_PATHS for c in _object_fcurves(obj)):
            return True
        obj = obj.parent
    return False


def object_tilt(obj) -> float:
    """Degrees between world Z and the nearest of the object's own axes (0: it stands on an
    axis: upright, turned about Z, or a quarter turn such as Y-up data)."""
    R = object_rotation(obj)
    return float(np.degrees(np.arccos(np.clip(np.abs(R[2, :]).max(), -1.0, 1.0))))


def check_standing_objects(roles):
    """Raise MeshInputError when a Source-side object (role -> object: the Source, the Posed
    Source and their armatures) is turned off Z by its own static transform: a rig or object
    turned to lean or lie is a placement error (the ground and up are the scene's), unlike a
    motion that lies down (animated, see ``moves_by_itself``), which is the motion."""
    seen = set()
    for role, obj in roles:
        if obj is None or obj.name in seen:
            continue
        seen.add(obj.name)
        tilt = object_tilt(obj)
        if tilt > MAX_OBJECT_TILT and not moves_by_itself(obj):
            raise MeshInputError(
                f"{role} '{obj.name}' is tilted {tilt:.1f}° off Z by its object transform (none of its axes is "
                "along Z): the ground and up come from the scene, so a Source rig or object turned to lean or lie "
                "is refused (a motion that lies down, animated, is fine). Turn it back upright (Alt+R clears its "
                "rotation), or apply the rotation to its data if that is how it should stand")


def _bone_parts_from_anchors(bones, anchors):
    """bone name -> part, inheriting down the hierarchy from anchored bones."""
    parts = {}
    for bone in bones:  # Blender lists parents before children
        key = _normalise_bone(bone.name)
        if key in anchors:
            parts[bone.name] = anchors[key]
        elif bone.parent is not None and bone.parent.name in parts:
            parts[bone.name] = parts[bone.parent.name]
    return parts


def _bone_parts_from_chains(bones):
    """Generic fallback: merge each bone into its parent's chain unless the parent branches."""
    parts = {}
    for bone in bones:
        parent = bone.parent
        if parent is None or len(parent.children) != 1:
            parts[bone.name] = bone.name
        else:
            parts[bone.name] = parts[parent.name]
    roots = [bone for bone in bones if bone.parent is None]
    root = max(roots, key=lambda b: len(b.children_recursive)).name if roots else None
    return parts, root


def detect_preset(armature) -> str:
    """The preset whose anchor bones the armature has most of (≥ 80 %), else 'GENERIC'."""
    names = {_normalise_bone(bone.name) for bone in armature.data.bones}
    best, best_share = 'GENERIC', 0.8
    for key, (_label, anchors, _root) in SEGMENTATION_PRESETS.items():
        share = len(names & set(anchors)) / len(anchors)
        if share >= best_share:
            best, best_share = key, share
    return best


def segment_from_armature(obj, preset='AUTO', armature=None, mesh_edges=None):
    """Hard parts from the skin weights: each vertex goes to the part with the largest
    summed weight of its bones. Returns (parts: name -> int64 indices, root part, preset used).

    ``preset``: 'AUTO', a key of ``SEGMENTATION_PRESETS`` or 'GENERIC' (bone chains).
    Vertices without weights take a neighbour's part (flood fill along the edges).
    """
    _require_mesh(obj)
    armature = armature or armature_of(obj)
    if armature is None or armature.type != 'ARMATURE':
        raise MeshInputError(f"'{obj.name}' has no Armature modifier or armature parent")
    bones = list(armature.data.bones)
    if preset == 'AUTO':
        preset = detect_preset(armature)
    if preset == 'GENERIC':
        bone_part, root = _bone_parts_from_chains(bones)
    elif preset in SEGMENTATION_PRESETS:
        _label, anchors, root = SEGMENTATION_PRESETS[preset]
        bone_part = _bone_parts_from_anchors(bones, anchors)
    else:
        raise MeshInputError(f"unknown segmentation preset '{preset}'")
    groups = [vg.name for vg in obj.vertex_groups if vg.name in bone_part]
    if not groups:
        raise MeshInputError(
            f"'{obj.name}' has none of the {len(bone_part)} bone vertex groups of "
            f"'{armature.name}' with preset {preset}")
    names, weights = vertex_group_weights(obj, groups)
    part_names = sorted(set(bone_part[g] for g in names))
    column = {p: j for j, p in enumerate(part_names)}
    summed = np.zeros((weights.shape[0], len(part_names)), dtype=np.float64)
    for j, group in enumerate(names):
        summed[:, column[bone_part[group]]] += weights[:, j]
    label = np.argmax(summed, axis=1)
    label[summed.max(axis=1) <= 0.0] = -1
    if (label < 0).any():
        label = _flood_fill(label, mesh_edges if mesh_edges is not None else edges(obj))
    parts = {p: np.flatnonzero(label == j) for j, p in enumerate(part_names)}
    parts = {p: idx for p, idx in parts.items() if len(idx)}
    if root not in parts:
        root = max(parts, key=lambda p: len(parts[p]))
    return parts, root, preset


def _flood_fill(label, mesh_edges, rounds=200):
    label = label.copy()
    for _ in range(rounds):
        missing = label < 0
        if not missing.any():
            break
        a, b = mesh_edges[:, 0], mesh_edges[:, 1]
        take = missing[a] & ~missing[b]
        label[a[take]] = label[b[take]]
        take = missing[b] & ~missing[a]
        label[b[take]] = label[a[take]]
        if not take.any() and not (missing[a] & ~missing[b]).any():
            break
    return label


# --- writing -------------------------------------------------------------------------------

def write_parts(obj, parts):
    """Store parts as vertex groups of weight 1, replacing groups of the same name."""
    _require_mesh(obj)
    everyone = list(range(len(obj.data.vertices)))
    for name, indices in parts.items():
        group = obj.vertex_groups.get(name)
        if group is None:
            group = obj.vertex_groups.new(name=name)
        else:
            group.remove(everyone)
        group.add(np.asarray(indices, dtype=np.int64).tolist(), 1.0, 'REPLACE')


def setup_key(kind, source, posed_source, target, frame=None) -> str:
    """The identity of a setup: re-running the same setup replaces the result it created.

    ``kind`` is 'POSE' (one frame; the frame is part of the key) or 'ANIMATION'.
    """
    names = "|".join(obj.name if obj is not None else "" for obj in (source, posed_source, target))
    return f"{kind}:{names}" + (f"@{int(frame)}" if frame is not None else "")


def _records(scene, create=False):
    """The scene's ownership records: {key: {"setup", "object": Object, "token", "name"}}
    (keyed by a hash of the setup: ID property names are limited to 63 bytes)."""
    records = scene.get(RESULTS_PROPERTY)
    if records is None and create:
        scene[RESULTS_PROPERTY] = {}
        records = scene[RESULTS_PROPERTY]
    return records


def _record_key(setup):
    import hashlib

    return hashlib.blake2b(setup.encode("utf-8"), digest_size=8).hexdigest()


def find_result(setup, scene=None):
    """The object this scene created for ``setup`` and still owns, or None.

    Owned means: the scene's record points at this very object (a duplicate is another
    object, whatever custom properties it copied), the object and its mesh carry the
    record's token, the object still has the name it was given (a renamed result is
    the user's), and it is linked into some collection (a deleted result that only the
    record kept alive is not reused; see ``write_result``).
    """
    records = _records(scene or bpy.context.scene)
    record = records.get(_record_key(setup)) if records is not None else None
    if record is None or record.get("setup") != setup:
        return None
    obj = record.get("object")
    token = record.get("token")
    if (not isinstance(obj, bpy.types.Object) or not token or obj.get(OWNER_PROPERTY) != token
            or obj.name != record.get("name") or not obj.users_collection):
        return None
    if obj.type != 'MESH' or obj.data.get(OWNER_PROPERTY) != token:
        return None
    return obj


def _forget(scene, setup):
    """Drop the record of ``setup``. Its object, if it is in no collection (deleted in
    the UI, kept alive only by the scene's pointers to it), is removed with its mesh."""
    records, key = _records(scene), _record_key(setup)
    if records is None or key not in records:
        return
    obj = records[key].get("object")
    token = records[key].get("token")
    del records[key]
    if (isinstance(obj, bpy.types.Object) and not obj.users_collection and not obj.use_fake_user
            and obj.get(OWNER_PROPERTY) == token):
        mesh = obj.data
        bpy.data.objects.remove(obj)
        if mesh is not None and mesh.users == 0 and mesh.get(OWNER_PROPERTY) == token:
            bpy.data.meshes.remove(mesh)


def frame_key_name(frame) -> str:
    return f"frame {int(frame):04d}"


def write_result(target, frames, vertices, setup, name=None, collection=None, scene=None):
    """Write a result object and return it.

    ``vertices``: (f, n, 3) world-space metres, one row per entry of ``frames``, or a
    ``core.frame_store.FrameSequence`` of them (read once each, in order: a streamed bake).
    The object has an identity transform; its basis shape is the target's rest
    shape in world space (mesh data copied from the target, so materials and UVs
    come along) and it holds one shape key per frame. With several frames the
    keys are animated: at each frame of ``frames`` exactly that frame's key is 1
    (linear in between; the first and last hold outside the range). A single
    frame's key is simply set to 1.

    Ownership: the scene (``scene``, default the context's) records the exact object
    it created for ``setup`` and a fresh token, also stored on the object and its
    mesh. A re-run reuses only that object (``find_result``): its mesh and animation
    are replaced, so re-baking does not pile up. Duplicates, renamed results and
    anything else are the user's and never touched; when the owned result is gone,
    a new one is made.
    """
    import uuid

    _require_mesh(target, "Target")
    scene = scene or bpy.context.scene
    frames = [int(f) for f in frames]
    n = len(target.data.vertices)
    if isinstance(vertices, frame_store.FrameSequence):   # streamed: one frame at a time
        shape = (len(vertices), vertices.n_vertices, 3)
    else:
        vertices = np.asarray(vertices, dtype=np.float64)
        shape = vertices.shape
    if len(shape) != 3 or shape[1:] != (n, 3) or shape[0] != len(frames):
        raise MeshInputError(
            f"result of shape {shape} does not fit {plural(len(frames), 'frame')} of "
            f"Target '{target.name}' ({n} vertices)")
    if len(frames) == 0:
        raise MeshInputError("no frames to write")
    if len(set(frames)) != len(frames):
        raise MeshInputError("frames repeat")

    # The undeformed mesh with its layers (UVs, materials) and without shape keys
    # (Mesh.copy() would copy the keys, and clearing them leaves an orphan Key).
    mesh = bpy.data.meshes.new_from_object(target, preserve_all_data_layers=True)
    mesh.transform(target.matrix_world)
    for key in (OWNER_PROPERTY, SETUP_PROPERTY, FRAMES_PROPERTY):
        if key in mesh:  # the target may itself be a result
            del mesh[key]
    obj = find_result(setup, scene)
    if obj is None:
        _forget(scene, setup)
        token = uuid.uuid4().hex
        obj = bpy.data.objects.new(name or f"{target.name} transferred", mesh)
        (collection or _collection_of(target, scene)).objects.link(obj)
        obj[OWNER_PROPERTY] = token
        _records(scene, create=True)[_record_key(setup)] = {
            "setup": setup, "object": obj, "token": token, "name": obj.name}
    else:
        token = obj[OWNER_PROPERTY]
        _replace_mesh(obj, mesh, token)
    mesh[OWNER_PROPERTY] = token
    mesh.name = obj.name
    obj.matrix_world = ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1))
    obj[SETUP_PROPERTY] = setup
    obj[FRAMES_PROPERTY] = frames

    obj.shape_key_add(name="Basis", from_mix=False)
    for frame, coords in zip(frames, vertices):
        block = obj.shape_key_add(name=frame_key_name(frame), from_mix=False)
        block.data.foreach_set("co", coords.astype(np.float32).ravel())
    mesh.shape_keys.use_relative = True
    if len(frames) == 1:
        mesh.shape_keys.key_blocks[frame_key_name(frames[0])].value = 1.0
    else:
        _key_frames(mesh.shape_keys, frames, action_name=f"{obj.name} frames")
    mesh.update()
    return obj


def _collection_of(obj, scene):
    return obj.users_collection[0] if obj.users_collection else scene.collection


def _replace_mesh(obj, mesh, token):
    """Give the owned ``obj`` the new ``mesh``; the old mesh is removed only if it is
    ours (our token) and nothing else uses it (a linked duplicate keeps it)."""
    old = obj.data
    action = None
    if old.shape_keys is not None and old.shape_keys.animation_data is not None:
        action = old.shape_keys.animation_data.action
    obj.data = mesh
    if old.users == 0 and old.get(OWNER_PROPERTY) == token:
        bpy.data.meshes.remove(old)
    if action is not None and action.users == 0:
        bpy.data.actions.remove(action)


def new_action(id_data, name, id_type):
    """A new action assigned to ``id_data``; returns (action, new_fcurve(data_path, index=0)).

    Blender 4.4+ has slotted (layered) actions and 5.0 removed ``Action.fcurves``:
    f-curves then live in the channelbag of the action's slot for this datablock.
    ``id_type`` is the slot's ID type ('KEY', 'OBJECT', ...).
    """
    animation = id_data.animation_data or id_data.animation_data_create()
    action = bpy.data.actions.new(name)
    animation.action = action
    if hasattr(action, "slots"):
        from bpy_extras import anim_utils

        slot = animation.action_slot
        if slot is None:
            slot = action.slots.new(id_type=id_type, name=id_data.name)
            animation.action_slot = slot
        channelbag = anim_utils.action_ensure_channelbag_for_slot(action, slot)
        return action, channelbag.fcurves.new
    return action, action.fcurves.new


def write_fcurve(new_fcurve, data_path, frames, values, index=0, linear=True):
    """One f-curve from arrays of frames and values, written in bulk."""
    curve = new_fcurve(data_path=data_path, index=index)
    points = np.stack([np.asarray(frames, dtype=np.float32), np.asarray(values, dtype=np.float32)], axis=1)
    curve.keyframe_points.add(len(points))
    curve.keyframe_points.foreach_set("co", points.ravel())
    if linear:
        curve.keyframe_points.foreach_set("interpolation", [_linear_code()] * len(points))
    curve.update()
    return curve


_LINEAR = None


def _linear_code():
    """The integer of 'LINEAR' in the keyframe interpolation enum (for foreach_set)."""
    global _LINEAR
    if _LINEAR is None:
        items = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items
        _LINEAR = items["LINEAR"].value
    return _LINEAR


def _key_frames(key, frames, action_name):
    order = np.argsort(frames)
    sorted_frames = [frames[i] for i in order]
    _action, new_curve = new_action(key, action_name, 'KEY')
    for position, frame in enumerate(sorted_frames):
        points = [(frame, 1.0)]
        if position > 0:
            points.insert(0, (sorted_frames[position - 1], 0.0))
        if position + 1 < len(sorted_frames):
            points.append((sorted_frames[position + 1], 0.0))
        times, values = zip(*points)
        write_fcurve(new_curve, f'key_blocks["{frame_key_name(frame)}"].value', times, values)


#: Result attributes of what the report counts, per vertex (see ``write_check_attributes``).
INSIDE_ATTRIBUTE = "cst_inside_mm"
CONTACT_ATTRIBUTE = "cst_contact"
CHECK_COLOURS = "Shape Transfer Check"
#: Depth (mm) inside another part at which the check colour is full red.
CHECK_FULL_DEPTH_MM = 10.0
CHECK_BASE = (0.8, 0.8, 0.8)
CHECK_INSIDE = (0.9, 0.05, 0.05)
CHECK_KEPT = (0.15, 0.75, 0.25)
CHECK_LOST = (1.0, 0.6, 0.05)


def check_colours(inside_mm, contact) -> np.ndarray:
    """(n, 4) RGBA of the check: red inside another part (a quarter red at the smallest
    depth, full at ``CHECK_FULL_DEPTH_MM``), else green for a kept contact, orange for a
    lost one, light grey elsewhere."""
    inside_mm = np.asarray(inside_mm, dtype=np.float64)
    contact = np.asarray(contact)
    rgb = np.tile(np.asarray(CHECK_BASE, dtype=np.float64), (len(inside_mm), 1))
    rgb[contact > 0] = CHECK_KEPT
    rgb[contact < 0] = CHECK_LOST
    inside = inside_mm > 0
    t = np.clip(inside_mm[inside] / CHECK_FULL_DEPTH_MM, 0.25, 1.0)[:, None]
    rgb[inside] = (1.0 - t) * np.asarray(CHECK_BASE) + t * np.asarray(CHECK_INSIDE)
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1).astype(np.float32)


def write_check_attributes(obj, inside_mm, contact):
    """Store on the result's mesh, per vertex: ``cst_inside_mm`` (float: depth inside
    another part, mm, 0 outside), ``cst_contact`` (int: 1 kept contact, -1 lost, 0 none)
    and the colour attribute "Shape Transfer Check" drawn from them (``check_colours``).
    Earlier attributes of those names are replaced."""
    mesh = obj.data
    n = len(mesh.vertices)
    inside_mm = np.asarray(inside_mm, dtype=np.float32).reshape(-1)
    contact = np.asarray(contact, dtype=np.int32).reshape(-1)
    if len(inside_mm) != n or len(contact) != n:
        raise MeshInputError(f"check values for {len(inside_mm)} vertices, '{obj.name}' has {n}")
    for name, kind, values in ((INSIDE_ATTRIBUTE, 'FLOAT', inside_mm), (CONTACT_ATTRIBUTE, 'INT', contact)):
        old = mesh.attributes.get(name)
        if old is not None:
            mesh.attributes.remove(old)
        mesh.attributes.new(name, kind, 'POINT').data.foreach_set("value", values)
    old = mesh.color_attributes.get(CHECK_COLOURS)
    if old is not None:
        mesh.color_attributes.remove(old)
    colours = mesh.color_attributes.new(CHECK_COLOURS, 'FLOAT_COLOR', 'POINT')
    colours.data.foreach_set("color", check_colours(inside_mm, contact).ravel())
    mesh.update()
    return colours


def shape_key_frames(obj):
    """The frames a result object holds (from its custom property), as a list of ints."""
    return [int(f) for f in obj.get(FRAMES_PROPERTY, [])]
