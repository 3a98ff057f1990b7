# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo main job (``make demo``): build the demo scene from the shipped data and
retarget the average male's motion to the fat male and the child.

Scene (``build_scene``), all from ``data/`` through ``core.body_data``:
  ``average_male``       the source mesh in its rest A-pose, deformed by the armature
                         ``average_male_rig`` (MakeHuman default rig, skin weights as
                         vertex groups) that plays the walk cycle as a keyed action
  ``average_male_hand_on_belly``  the same body posed with its hand on the belly, as a
                         plain mesh (only when that pose's data exists)
  ``fat_male``, ``child``  the targets in their rest A-pose
Every mesh carries the 17 parts as vertex groups. MakeHuman bones named like a part
(``head``, ``foot.L``, ``foot.R``) are renamed ``head_bone``, ``foot_bone.L``, ...: a
vertex group is either a part or a bone's skin weights, never both.

Run: ``python tools/demo.py --output out/demo.blend`` with the ``bpy`` module
installed (``make demo``); ``--scene-only`` stops after building the scene.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

# Blender's user folders go to a temporary directory, never the home folder (before bpy).
if "bpy" not in sys.modules:
    _user = tempfile.mkdtemp(prefix="cst-demo-user-")
    os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(_user, "resources"))
    os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_user, "cache"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from mathutils import Matrix  # noqa: E402


def _package():
    """The checkout as a package: the venv link ``contact_shape_transfer`` (Makefile),
    else the repository's parent folder on sys.path under the extension id."""
    try:
        import contact_shape_transfer as pkg
    except ImportError:
        sys.path.insert(0, str(ROOT.parent))
        import importlib
        pkg = importlib.import_module(ROOT.name)
    return pkg


PKG = _package()
from importlib import import_module  # noqa: E402

body_data = import_module(PKG.__name__ + ".core.body_data")

SOURCE = "average_male"
TARGETS = ("fat_male", "child")
CONTACT_POSE = "hand_on_belly"
SPACING = 1.0  # metres between characters along X


def bone_name(name: str, part_names) -> str:
    """A bone name that is not also a part name (the part keeps the plain name)."""
    if name not in part_names:
        return name
    stem, dot, side = name.rpartition(".")
    if dot and side in ("L", "R"):
        return f"{stem}_bone.{side}"
    return f"{name}_bone"


def _mesh_object(name, topology, vertices, collection):
    polys = np.asarray(topology.polygons, dtype=np.int64)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(polys.size)
    mesh.loops.foreach_set("vertex_index", polys.ravel().astype(np.int32))
    mesh.polygons.add(len(polys))
    mesh.polygons.foreach_set("loop_start", (np.arange(len(polys)) * polys.shape[1]).astype(np.int32))
    mesh.update(calc_edges=True)
    for poly in mesh.polygons:  # cheap for 13k quads and makes the bodies look smooth
        poly.use_smooth = True
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    for part in topology.part_names:  # the parts, in the project's naming
        obj.vertex_groups.new(name=part).add(topology.parts[part].tolist(), 1.0, 'REPLACE')
    return obj


def _armature(name, topology, body, collection):
    arm = bpy.data.armatures.new(name)
    rig = bpy.data.objects.new(name, arm)
    collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode='EDIT')
    names = [bone_name(b, topology.part_names) for b in topology.bone_names]
    edit = []
    for j, bname in enumerate(names):
        eb = arm.edit_bones.new(bname)
        eb.head = body.bone_heads[j].tolist()
        tail = body.bone_tails[j]
        if np.linalg.norm(tail - body.bone_heads[j]) < 1e-4:  # zero-length bones are dropped
            tail = body.bone_heads[j] + (0.0, 0.0, 0.01)
        eb.tail = tail.tolist()
        parent = topology.bone_parents[j]
        if parent >= 0:
            eb.parent = edit[parent]
        edit.append(eb)
    bpy.ops.object.mode_set(mode='OBJECT')
    return rig, names


def _skin_weights(obj, topology, names):
    W = topology.weights.tocsc()
    for j, bname in enumerate(names):
        rows = W.indices[W.indptr[j]:W.indptr[j + 1]]
        if not len(rows):
            continue
        vals = W.data[W.indptr[j]:W.indptr[j + 1]]
        group = obj.vertex_groups.new(name=bname)
        for i, w in zip(rows.tolist(), vals.tolist()):
            group.add([i], w, 'REPLACE')


def _key_action(rig, topology, body, pose, names, first_frame=1):
    """Key the pose's frames on the rig: pose-bone basis = M_j^-1 (G_parent^-1 G_j) M_j,
    where G are body_data's world transforms and M_j the bone's rest matrix."""
    G = body_data.bone_transforms(topology.bone_parents, body.bone_heads,
                                  pose.rotations, pose.root_translation)       # (f, b, 3, 4)
    f, b = G.shape[:2]
    G4 = np.zeros((f, b, 4, 4))
    G4[..., :3, :] = G
    G4[..., 3, 3] = 1.0
    M = np.array([np.array(rig.data.bones[n].matrix_local) for n in names])     # (b, 4, 4)
    Minv = np.linalg.inv(M)
    parents = topology.bone_parents
    rel = G4.copy()
    child = parents >= 0
    rel[:, child] = np.linalg.inv(G4[:, parents[child]]) @ G4[:, child]
    basis = Minv[None] @ rel @ M[None]                                           # (f, b, 4, 4)
    rig.animation_data_create()
    rig.animation_data.action = bpy.data.actions.new(f"{rig.name} {pose.name}")
    previous = {}
    for pb in rig.pose.bones:
        pb.rotation_mode = 'QUATERNION'
    for k in range(f):
        frame = first_frame + k
        for j, bname in enumerate(names):
            pb = rig.pose.bones[bname]
            m = Matrix(basis[k, j].tolist())
            q = m.to_quaternion()
            if bname in previous and previous[bname].dot(q) < 0:  # shortest path between keys
                q.negate()
            previous[bname] = q
            pb.rotation_quaternion = q
            pb.keyframe_insert("rotation_quaternion", frame=frame)
            if parents[j] < 0:
                pb.location = m.to_translation()
                pb.keyframe_insert("location", frame=frame)
    return first_frame, first_frame + f - 1


def build_scene(frames: int | None = None, log=print):
    """Build the demo scene into the current (emptied) file; return a dict of what was made."""
    t0 = time.perf_counter()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    topology = body_data.load_topology()
    source = body_data.load_body(SOURCE)
    walk = body_data.load_pose(SOURCE, "walk")
    if frames is not None:
        walk = body_data.Pose(walk.name, walk.body, walk.rotations[:frames],
                              walk.root_translation[:frames], walk.contact, walk.info)
    collection = scene.collection
    rig, names = _armature(f"{SOURCE}_rig", topology, source, collection)
    src = _mesh_object(SOURCE, topology, source.rest, collection)
    _skin_weights(src, topology, names)
    modifier = src.modifiers.new("Armature", 'ARMATURE')
    modifier.object = rig
    src.parent = rig
    start, end = _key_action(rig, topology, source, walk, names)
    scene.frame_start, scene.frame_end = start, end
    scene.frame_set(start)
    made = {"source": src.name, "rig": rig.name, "frames": (start, end), "targets": []}

    if CONTACT_POSE in body_data.list_poses(SOURCE):
        posed = body_data.skin(topology, source, body_data.load_pose(SOURCE, CONTACT_POSE))
        obj = _mesh_object(f"{SOURCE}_{CONTACT_POSE}", topology, posed, collection)
        obj.location.y = SPACING  # behind the walker; world space is what the batch reads
        made["contact_pose"] = obj.name
    else:
        made["contact_pose"] = None
    for i, name in enumerate(TARGETS):
        obj = _mesh_object(name, topology, body_data.load_body(name).rest, collection)
        obj.location.x = SPACING * (i + 1)
        made["targets"].append(obj.name)
    made["seconds"] = time.perf_counter() - t0
    log(f"demo: scene built in {made['seconds']:.1f} s: source '{src.name}' on rig '{rig.name}' "
        f"(walk, frames {start}-{end}), targets {', '.join(made['targets'])}"
        + (f", contact pose '{made['contact_pose']}'" if made["contact_pose"]
           else f"; no '{CONTACT_POSE}' data for {SOURCE} yet"))
    return made


def save(path: pathlib.Path):
    """Save atomically: a temporary file next to the target, renamed at the end."""
    path = pathlib.Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, copy=True)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Build the demo scene and run the demo main job.")
    ap.add_argument("--output", type=pathlib.Path, default=ROOT / "out" / "demo.blend")
    ap.add_argument("--scene-only", action="store_true", help="only build and save the scene")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N walk frames")
    args = ap.parse_args(argv)
    made = build_scene(frames=args.frames)
    core = import_module(PKG.__name__ + ".core")
    if not args.scene_only and not hasattr(core, "transfer_animation"):
        print("demo: the solver (core.transfer_animation) is not in this checkout yet: "
              "only the scene was built, nothing was retargeted")
    save(args.output)
    print(f"demo: saved {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
