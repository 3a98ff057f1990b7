# SPDX-License-Identifier: GPL-3.0-or-later
"""Add Demo Characters, and the demo scene fixture the other add-on tests open."""

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.core import body_data
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io


@pytest.fixture(scope="session")
def demo_blend(tmp_path_factory):
    """A .blend with the demo characters added by the operator (built once per session)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    path = tmp_path_factory.mktemp("demo") / "demo.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return str(path)


def open_demo(path):
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    return bpy.context.scene.shape_transfer


def scene_census():
    """Everything a failed operator must leave as it was."""
    return {
        "objects": sorted(o.name for o in bpy.data.objects),
        "meshes": len(bpy.data.meshes), "actions": len(bpy.data.actions), "images": len(bpy.data.images),
        "shape_keys": sorted((k.user.name, len(k.key_blocks)) for k in bpy.data.shape_keys),
        "groups": {o.name: len(o.vertex_groups) for o in bpy.data.objects if o.type == 'MESH'},
        "frame": bpy.context.scene.frame_current,
    }


def test_add_demo_characters_builds_a_segmented_rigged_walking_source_and_two_targets():
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    source, target = settings.source, settings.target
    assert source.name == "average_male" and settings.posed_source == source
    assert target.name == "fat_male" and "child" in bpy.data.objects
    topology = body_data.load_topology()
    assert settings.root_part == "hips"
    assert sorted(item.name for item in settings.parts if item.use) == sorted(topology.part_names)
    for obj in (source, target, bpy.data.objects["child"]):
        parts = mesh_io.parts_from_vertex_groups(obj, topology.part_names)
        assert all(np.array_equal(parts[p], topology.parts[p]) for p in topology.part_names), obj.name
    rig = mesh_io.armature_of(source)
    assert rig is not None and len(rig.data.bones) == len(topology.bone_names)
    scene = bpy.context.scene
    cycle = body_data.load_pose("average_male", "walk")
    assert (scene.frame_start, scene.frame_end) == (1, cycle.frame_count)

    # Playback is the shipped walk: the skinned armature equals body_data's skinning.
    body = body_data.load_body("average_male")
    for frame in (1, 20):
        expected = body_data.skin(topology, body, cycle, frames=[frame - 1])
        assert np.abs(mesh_io.posed_vertices(source, frame=frame) - expected).max() < 1e-4
    # The MakeHuman preset recognises the demo rig and gives back the shipped parts.
    parts, root, preset = mesh_io.segment_from_armature(source)
    assert preset == 'MPFB' and root == "hips"
    assert all(np.array_equal(parts[p], topology.parts[p]) for p in topology.part_names)


def test_add_demo_characters_loops_the_walk_for_longer_animations():
    assert bpy.ops.shape_transfer.add_demo_characters(frames=100) == {'FINISHED'}
    source = bpy.context.scene.shape_transfer.source
    assert bpy.context.scene.frame_end == 100
    start, end = mesh_io.posed_vertices(source, frame=1), mesh_io.posed_vertices(source, frame=100)
    # The root keeps walking forward (-Y) through the second lap, feet stay on the ground.
    assert start[:, 1].mean() - end[:, 1].mean() > 2.0
    assert abs(end[:, 2].min()) < 0.01
