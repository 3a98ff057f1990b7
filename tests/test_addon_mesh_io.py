# SPDX-License-Identifier: GPL-3.0-or-later
"""operators/mesh_io.py on small hand-made meshes in real Blender: reading rest and
evaluated shapes, parts, segmentation presets, and the per-frame shape-key result."""

import math
import pathlib

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.operators import mesh_io


# --- scene builders (other add-on test files import these) ---------------------------------

def mesh_object(name, vertices, faces, location=(0.0, 0.0, 0.0)):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in np.asarray(vertices, dtype=float)], [], [list(f) for f in faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()  # matrix_world follows location only after an update
    return obj


def tube(rings=6, sides=8, height=1.2, radius=0.1, caps=True):
    """A closed tube along +Z: rings of ``sides`` vertices, quads, n-gon caps."""
    vertices, faces = [], []
    for r in range(rings):
        z = height * r / (rings - 1)
        for s in range(sides):
            a = 2 * math.pi * s / sides
            vertices.append((radius * math.cos(a), radius * math.sin(a), z))
    for r in range(rings - 1):
        for s in range(sides):
            a, b = r * sides + s, r * sides + (s + 1) % sides
            faces.append((a, b, b + sides, a + sides))
    if caps:
        faces.append(tuple(reversed(range(sides))))
        faces.append(tuple(range((rings - 1) * sides, rings * sides)))
    return np.array(vertices), faces


def armature_object(name, bones):
    """``bones``: list of (name, parent or None, head, tail). Returns the armature object."""
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    with bpy.context.temp_override(active_object=obj, object=obj, selected_objects=[obj]):
        bpy.ops.object.mode_set(mode='EDIT')
        for bone_name, parent, head, tail in bones:
            edit = arm.edit_bones.new(bone_name)
            edit.head, edit.tail = head, tail
            if parent:
                edit.parent = arm.edit_bones[parent]
                edit.use_connect = False
        bpy.ops.object.mode_set(mode='OBJECT')
    return obj


def skinned_tube(bone_names=("lower", "upper"), name="Tube"):
    """A tube skinned rigidly to a two-bone chain: lower half -> first bone, upper -> second."""
    vertices, faces = tube()
    obj = mesh_object(name, vertices, faces)
    rig = armature_object(name + "Rig", [
        (bone_names[0], None, (0, 0, 0), (0, 0, 0.6)),
        (bone_names[1], bone_names[0], (0, 0, 0.6), (0, 0, 1.2)),
    ])
    lower = np.flatnonzero(vertices[:, 2] < 0.6).tolist()
    upper = np.flatnonzero(vertices[:, 2] >= 0.6).tolist()
    obj.vertex_groups.new(name=bone_names[0]).add(lower, 1.0, 'REPLACE')
    obj.vertex_groups.new(name=bone_names[1]).add(upper, 1.0, 'REPLACE')
    modifier = obj.modifiers.new("Armature", 'ARMATURE')
    modifier.object = rig
    return obj, rig


def animate_bend(rig, bone, frames=(1, 10), angle=math.radians(60)):
    """Key the pose bone's X rotation from 0 at the first frame to ``angle`` at the last."""
    pose_bone = rig.pose.bones[bone]
    pose_bone.rotation_mode = 'XYZ'
    pose_bone.rotation_euler = (0, 0, 0)
    pose_bone.keyframe_insert("rotation_euler", frame=frames[0])
    pose_bone.rotation_euler = (angle, 0, 0)
    pose_bone.keyframe_insert("rotation_euler", frame=frames[1])


# --- reading -------------------------------------------------------------------------------

def test_rest_vertices_are_world_space_and_ignore_modifiers():
    obj, rig = skinned_tube()
    obj.location = (1.0, 2.0, 0.5)
    bpy.context.view_layer.update()
    rig.pose.bones["upper"].rotation_mode = 'XYZ'
    rig.pose.bones["upper"].rotation_euler = (1.0, 0, 0)
    bpy.context.view_layer.update()
    local, _ = tube()
    rest = mesh_io.rest_vertices(obj)
    assert rest.shape == (len(local), 3) and rest.dtype == np.float64
    assert np.allclose(rest, local + (1.0, 2.0, 0.5), atol=1e-6)


def test_posed_vertices_follow_the_armature_at_a_frame_and_frames_restore_the_scene():
    obj, rig = skinned_tube()
    animate_bend(rig, "upper", frames=(1, 10))
    scene = bpy.context.scene
    scene.frame_set(3)
    at_1 = mesh_io.posed_vertices(obj, frame=1)
    at_10 = mesh_io.posed_vertices(obj, frame=10)
    rest = mesh_io.rest_vertices(obj)
    top = rest[:, 2] > 0.9
    assert np.allclose(at_1, rest, atol=1e-5)
    # The upper half swings about X at z = 0.6: its top ring moves by about 0.6 * 60° worth.
    assert np.linalg.norm(at_10[top] - rest[top], axis=1).min() > 0.3
    assert np.allclose(at_10[~top & (rest[:, 2] < 0.5)], rest[~top & (rest[:, 2] < 0.5)], atol=1e-5)

    scene.frame_set(3)
    frames = mesh_io.frames_vertices(obj, [1, 5, 10])
    assert frames.shape == (3, len(rest), 3)
    assert np.allclose(frames[0], at_1) and np.allclose(frames[2], at_10)
    assert scene.frame_current == 3

    stopped = mesh_io.frames_vertices(obj, [1, 5, 10], progress=lambda i, n: i == 1)
    assert len(stopped) == 2 and scene.frame_current == 3


def test_posed_vertices_refuse_a_modifier_that_changes_the_vertex_count():
    obj, _rig = skinned_tube()
    obj.modifiers.new("Subdivision", 'SUBSURF')
    with pytest.raises(mesh_io.MeshInputError, match=r"'Tube'.*from 48 to \d+"):
        mesh_io.posed_vertices(obj)


def test_polygons_uniform_array_or_mixed_list():
    vertices, faces = tube(caps=False)
    uniform = mesh_io.polygons(mesh_object("Open", vertices, faces))
    assert isinstance(uniform, np.ndarray) and uniform.shape == (40, 4)
    assert uniform.tolist() == [list(f) for f in faces]
    vertices, faces = tube()
    mixed = mesh_io.polygons(mesh_object("Closed", vertices, faces))
    assert isinstance(mixed, list) and len(mixed) == 42
    assert [p.tolist() for p in mixed] == [list(f) for f in faces]
    assert mesh_io.edges(mesh_object("E", vertices, faces)).shape == (5 * 8 + 6 * 8, 2)


def test_parts_from_vertex_groups_and_partition_report():
    vertices, faces = tube()
    obj = mesh_object("Parts", vertices, faces)
    obj.vertex_groups.new(name="low").add(list(range(0, 24)), 1.0, 'REPLACE')
    obj.vertex_groups.new(name="high").add(list(range(20, 40)), 1.0, 'REPLACE')
    obj.vertex_groups.new(name="empty")
    parts = mesh_io.parts_from_vertex_groups(obj, ["low", "high", "empty"])
    assert parts["low"].tolist() == list(range(24)) and len(parts["empty"]) == 0
    report = mesh_io.partition_report(48, parts, mesh_io.edges(obj), root="low")
    assert report.unassigned.tolist() == list(range(40, 48))
    assert report.overlapping.tolist() == [20, 21, 22, 23]
    assert report.empty_parts == ["empty"]
    assert "8 of 48 vertices are in no part" in report.problems()
    assert "4 vertices are in more than one part" in report.problems()
    assert set(report.offending_vertices().tolist()) == set(range(20, 24)) | set(range(40, 48))

    with pytest.raises(mesh_io.MeshInputError, match="no vertex group named 'head'"):
        mesh_io.parts_from_vertex_groups(obj, ["low", "head"])


def test_partition_report_finds_parts_not_connected_to_the_root():
    a, fa = tube(rings=2)
    b, fb = tube(rings=2)
    offset = len(a)
    vertices = np.vstack([a, b + (1.0, 0, 0)])
    faces = fa + [tuple(i + offset for i in f) for f in fb]
    obj = mesh_object("Two", vertices, faces)
    parts = {"root": np.arange(offset), "island": np.arange(offset, 2 * offset)}
    report = mesh_io.partition_report(len(vertices), parts, mesh_io.edges(obj), root="root")
    assert report.disconnected_parts == ["island"]
    assert report.disconnected_vertices.tolist() == list(range(offset, 2 * offset))
    assert any("not connected to the root: island" in line for line in report.problems())


def test_segment_from_armature_presets_and_generic_chains():
    obj, rig = skinned_tube(bone_names=("mixamorig:Hips", "mixamorig:Spine"))
    # Add the rest of the Mixamo anchor bones (no weights) so the preset is recognised.
    bpy.context.view_layer.objects.active = rig
    with bpy.context.temp_override(active_object=rig, object=rig, selected_objects=[rig]):
        bpy.ops.object.mode_set(mode='EDIT')
        parent = rig.data.edit_bones["mixamorig:Spine"]
        for name in ["Spine1", "Neck", "Head", "LeftShoulder", "LeftArm", "LeftForeArm",
                     "LeftHand", "RightShoulder", "RightArm", "RightForeArm", "RightHand",
                     "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
                     "LeftHandIndex1"]:
            bone = rig.data.edit_bones.new("mixamorig:" + name)
            bone.head, bone.tail = (0, 0, 1.2), (0, 0, 1.3)
            bone.parent = parent
        bpy.ops.object.mode_set(mode='OBJECT')
    assert mesh_io.detect_preset(rig) == 'MIXAMO'
    parts, root, preset = mesh_io.segment_from_armature(obj)
    rest = mesh_io.rest_vertices(obj)
    assert preset == 'MIXAMO' and root == "hips"
    assert set(parts) == {"hips", "belly"}
    assert np.all(rest[parts["hips"], 2] < 0.6) and np.all(rest[parts["belly"], 2] >= 0.6)

    parts, root, preset = mesh_io.segment_from_armature(obj, preset='GENERIC')
    # Hips has one child (Spine), which branches: two chains, named after their first bones.
    assert preset == 'GENERIC' and root == "mixamorig:Hips"
    assert set(parts) == {"mixamorig:Hips"}
    assert len(parts["mixamorig:Hips"]) == 48

    mesh_io.write_parts(obj, {"hips": parts["mixamorig:Hips"][:10]})
    assert mesh_io.parts_from_vertex_groups(obj, ["hips"])["hips"].tolist() == list(range(10))
    mesh_io.write_parts(obj, {"hips": np.array([40, 41])})
    assert mesh_io.parts_from_vertex_groups(obj, ["hips"])["hips"].tolist() == [40, 41]


def test_segment_from_armature_mpfb_names_and_weightless_vertices():
    obj, rig = skinned_tube(bone_names=("spine05", "spine04"))
    obj.vertex_groups["spine04"].remove(list(range(40, 48)))  # the top ring loses its weights
    parts, root, _preset = mesh_io.segment_from_armature(obj, preset='MPFB')
    assert root == "hips" and set(parts) == {"hips", "belly"}
    assert set(range(40, 48)) <= set(parts["belly"].tolist())  # flood-filled from the ring below

    plain = mesh_object("Plain", *tube())
    with pytest.raises(mesh_io.MeshInputError, match="'Plain' has no Armature"):
        mesh_io.segment_from_armature(plain)


# --- writing -------------------------------------------------------------------------------

def _key_values_at(obj, frame):
    bpy.context.scene.frame_set(frame)
    return {block.name: block.value for block in obj.data.shape_keys.key_blocks[1:]}


def _evaluated(obj):
    return mesh_io.posed_vertices(obj)


def test_write_result_keys_one_shape_per_frame_and_rebake_replaces(tmp_path):
    vertices, faces = tube()
    target = mesh_object("Target", vertices * (1.5, 1.5, 1.0), faces, location=(2.0, 0.0, 0.0))
    target.shape_key_add(name="Basis")
    target_rest = mesh_io.rest_vertices(target)
    frames = [1, 2, 3, 4]
    results = np.stack([target_rest + (0.0, 0.0, 0.1 * f) for f in frames])
    setup = mesh_io.setup_key('ANIMATION', None, None, target)
    obj = mesh_io.write_result(target, frames, results, setup)

    keys = obj.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis"] + [mesh_io.frame_key_name(f) for f in frames]
    basis = np.empty(len(vertices) * 3, dtype=np.float32)
    keys["Basis"].data.foreach_get("co", basis)
    assert np.allclose(basis.reshape(-1, 3), target_rest, atol=1e-6)
    assert tuple(obj.matrix_world.translation) == (0.0, 0.0, 0.0)
    for i, frame in enumerate(frames):
        values = _key_values_at(obj, frame)
        assert values[mesh_io.frame_key_name(frame)] == pytest.approx(1.0)
        assert sum(values.values()) == pytest.approx(1.0)
        assert np.allclose(_evaluated(obj), results[i], atol=1e-5)
    # Between frames the keys blend linearly; outside the range the ends hold.
    bpy.context.scene.frame_set(2, subframe=0.5)
    assert np.allclose(_evaluated(obj), (results[1] + results[2]) / 2, atol=1e-5)
    assert np.allclose(mesh_io.posed_vertices(obj, frame=0), results[0], atol=1e-5)
    assert np.allclose(mesh_io.posed_vertices(obj, frame=9), results[-1], atol=1e-5)
    assert mesh_io.shape_key_frames(obj) == frames
    # The target itself is untouched.
    assert len(target.data.shape_keys.key_blocks) == 1
    assert np.allclose(mesh_io.rest_vertices(target), target_rest)

    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.actions))
    again = mesh_io.write_result(target, [1, 2], results[:2] + 0.5, setup)
    assert again == obj and (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.actions)) == counts
    assert len(obj.data.shape_keys.key_blocks) == 3
    assert np.allclose(mesh_io.posed_vertices(obj, frame=2), results[1] + 0.5, atol=1e-5)

    path = str(tmp_path / "result.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    reopened = mesh_io.find_result(setup)
    assert reopened is not None and mesh_io.shape_key_frames(reopened) == [1, 2]
    assert np.allclose(mesh_io.posed_vertices(reopened, frame=1), results[0] + 0.5, atol=1e-5)


def test_write_result_single_frame_and_shape_errors():
    vertices, faces = tube()
    target = mesh_object("Target", vertices, faces)
    pose = vertices + (0.0, 0.2, 0.0)
    obj = mesh_io.write_result(target, [7], pose[None], "POSE:x@7")
    assert obj.data.shape_keys.key_blocks["frame 0007"].value == 1.0
    assert obj.data.shape_keys.animation_data is None
    assert np.allclose(_evaluated(obj), pose, atol=1e-6)
    with pytest.raises(mesh_io.MeshInputError, match="does not fit 1 frame of Target 'Target' \\(48"):
        mesh_io.write_result(target, [7], pose[None, :10], "POSE:x@7")
