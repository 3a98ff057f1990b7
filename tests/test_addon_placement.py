# SPDX-License-Identifier: GPL-3.0-or-later
"""Placement, units and islands through the panel's operators on the demo scene: real
objects with their world matrices (turned, lying, moved, scaled, or the same transform
applied to the mesh) give the aligned scene's result, or a clear refusal that changes nothing."""

import math

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io
from test_addon_demo import demo_blend, open_demo, scene_census  # noqa: F401 (fixture)
from test_addon_operators import _run_expecting_error, _selected

FRAME = 12


def _transfer(settings):
    settings.iterations = 2   # invariance holds whatever the count; quality is the benchmark's job
    bpy.context.scene.frame_set(FRAME)
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    result = settings.report_result
    return mesh_io.posed_vertices(result), settings.report_lines.split("\n")


def _mean_mm(a, b):
    return float(np.linalg.norm(a - b, axis=1).mean() * 1000)


@pytest.fixture(scope="module")
def aligned(demo_blend):
    shown, lines = _transfer(open_demo(demo_blend))
    assert not [line for line in lines if line.startswith("Placement")]   # used as placed
    return shown


def _turn(obj, matrix):
    obj.matrix_world = Matrix(matrix) @ obj.matrix_world
    bpy.context.view_layer.update()


TURN_90 = Matrix.Rotation(math.radians(90), 4, 'Z')
LYING = Matrix.Translation((0.5, 2.0, 0.2)) @ Matrix.Rotation(math.radians(90), 4, 'X')


@pytest.mark.parametrize("how, matrix, words", [
    ("turned 90", TURN_90, "Placement: Target 'fat_male' turned 90° about Z"),
    ("turned 180", Matrix.Rotation(math.radians(180), 4, 'Z'), "Target 'fat_male' turned 180° about Z"),
    ("lying on its back", LYING, "Placement: Target 'fat_male' was lying (its up along -Y"),
])
def test_a_turned_lying_or_moved_target_object_gives_the_aligned_result(demo_blend, aligned, how, matrix, words):
    settings = open_demo(demo_blend)
    _turn(settings.target, matrix)
    shown, lines = _transfer(settings)
    # before: the turned Target came out distorted (1.664 m tall, 126 mm mean off after a rigid fit)
    assert _mean_mm(shown, aligned) < 1.0, how
    placement = [line for line in lines if line.startswith("Placement: ")]
    assert any(words in line for line in placement), lines


def test_a_transform_applied_to_the_target_mesh_is_the_same_as_on_its_object(demo_blend, aligned):
    settings = open_demo(demo_blend)
    target = settings.target
    target.data.transform(LYING @ target.matrix_world)   # the lying placement, applied to the data
    target.matrix_world = Matrix.Identity(4)
    bpy.context.view_layer.update()
    shown, lines = _transfer(settings)
    assert _mean_mm(shown, aligned) < 1.0
    assert any("was lying" in line for line in lines)


@pytest.mark.parametrize("matrix", [TURN_90, Matrix.Translation((2.0, 1.0, 0.0)) @ TURN_90])
def test_a_turned_or_moved_source_rig_moves_the_result_with_it(demo_blend, aligned, matrix):
    settings = open_demo(demo_blend)
    rig = mesh_io.armature_of(settings.source)
    assert settings.source.parent == rig
    _turn(rig, matrix)
    shown, lines = _transfer(settings)
    m = np.array(matrix)
    assert _mean_mm(shown, aligned @ m[:3, :3].T + m[:3, 3]) < 1.0
    assert any("Target 'fat_male' turned 90° about Z" in line and "to face as Source 'average_male'" in line
               for line in lines), lines


def test_a_lying_source_rig_is_refused_naming_it_and_its_axis(demo_blend):
    settings = open_demo(demo_blend)
    _turn(mesh_io.armature_of(settings.source), Matrix.Rotation(math.radians(-90), 4, 'X'))
    bpy.context.scene.frame_set(FRAME)
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Source 'average_male' does not stand upright",
                         "axis points along +Y", "from Z")
    _run_expecting_error(bpy.ops.shape_transfer.detect_contacts, "Source 'average_male' does not stand upright")


def test_a_target_or_source_at_another_scale_is_refused_unless_allowed(demo_blend):
    settings = open_demo(demo_blend)
    settings.target.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    message = _run_expecting_error(bpy.ops.shape_transfer.transfer_pose,
                                   "Target 'fat_male' is 0.0173 m tall: object scale 0.01?",
                                   "Source 1.73 m", "Max Height Ratio")
    assert "Traceback" not in message
    settings.max_height_ratio = 1000.0   # a true extreme: allowed
    from bl_ext.user_default.contact_shape_transfer.operators.solver import TransferJob

    TransferJob(bpy.context, 'POSE', [FRAME])   # the checks at the door pass
    settings.max_height_ratio = 3.0
    settings.target.scale = (1.0, 1.0, 1.0)
    _turn(mesh_io.armature_of(settings.source), Matrix.Scale(0.01, 4))   # the mesh is parented: both scale
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Source 'average_male' is 0.0173 m tall")


def test_a_scaled_rig_that_deforms_an_unscaled_mesh_is_refused(demo_blend):
    settings = open_demo(demo_blend)
    source = settings.source
    rig = mesh_io.armature_of(source)
    keep = source.matrix_world.copy()
    source.parent = None           # deformed by the Armature modifier only
    source.matrix_world = keep
    _turn(rig, Matrix.Scale(0.01, 4))
    bpy.context.scene.frame_set(FRAME)
    # the bones then turn about pivots 100 times too close: the walk is torn (edges 13-15 % off)
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose,
                         f"Posed Source 'average_male' at frame {FRAME} is distorted: its edges differ in length by",
                         "Source 'average_male''s standard pose", "scaled armature object")


def test_a_hands_group_of_both_hands_fails_validation_and_selects_the_smaller_hand(demo_blend):
    from bl_ext.user_default.contact_shape_transfer.operators.segmentation import PART_NAMES, fill_part_list

    settings = open_demo(demo_blend)
    source = settings.source
    groups = mesh_io.parts_from_vertex_groups(source, ["hand.L", "hand.R", "forearm.R"])
    left, right = groups["hand.L"], groups["hand.R"]
    # the right hand's wrist ring goes to the forearm, so that the right hand is the smaller piece
    polygons = mesh_io.polygons(source)
    ring = np.intersect1d(np.unique(polygons[np.isin(polygons, groups["forearm.R"]).any(axis=1)]), right)
    source.vertex_groups["forearm.R"].add(ring.tolist(), 1.0, 'REPLACE')
    right = np.setdiff1d(right, ring)
    source.vertex_groups.new(name="hands").add(np.concatenate([left, right]).tolist(), 1.0, 'REPLACE')
    names = [n for n in PART_NAMES if n not in ("hand.L", "hand.R")] + ["hands"]
    fill_part_list(settings, source, names=names, root="hips")
    assert bpy.ops.shape_transfer.validate_segmentation() == {'FINISHED'}
    # before: "Segmentation OK: 16 parts"
    assert not settings.validation_ok
    line = f"part 'hands' is 2 separate pieces of surface ({len(left)} + {len(right)} vertices)"
    assert any(line in x for x in settings.validation.split("\n")), settings.validation
    assert bpy.ops.shape_transfer.select_offending_vertices() == {'FINISHED'}
    assert _selected(source).tolist() == right.tolist()   # the smaller island
    bpy.ops.object.mode_set(mode='OBJECT')
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "part 'hands' is 2 separate pieces")


def test_the_demo_segmentation_from_armature_weights_is_one_piece_per_part(demo_blend):
    settings = open_demo(demo_blend)
    parts, root, preset = mesh_io.segment_from_armature(settings.source, preset='MPFB')
    report = mesh_io.partition_report(len(settings.source.data.vertices), parts,
                                      mesh_io.edges(settings.source), root, mesh_io.polygons(settings.source))
    assert report.island_parts == [] and report.ok, report.problems()


OBLIQUE = [Matrix.Rotation(math.radians(30), 4, 'X'), Matrix.Rotation(math.radians(37), 4, (0.3, -0.8, 0.5)),
           Matrix.Translation((1.0, -2.0, 0.7)) @ Matrix.Rotation(math.radians(-121), 4, (0.6, 0.6, -0.5))]


@pytest.mark.parametrize("index", range(len(OBLIQUE)))
def test_a_target_object_tilted_any_way_gives_the_aligned_result(demo_blend, aligned, index):
    """Not quarter turns: read from the shape alone, the Target kept the fit's residual tilt
    (1.8-4.3 mm mean off); the object's own axes give its up exactly."""
    settings = open_demo(demo_blend)
    _turn(settings.target, OBLIQUE[index])
    shown, lines = _transfer(settings)
    assert _mean_mm(shown, aligned) < 1.0
    assert any(line.startswith("Placement: Target 'fat_male' was") for line in lines), lines


def test_a_tilt_applied_to_the_target_mesh_is_refused_naming_it(demo_blend):
    settings = open_demo(demo_blend)
    target = settings.target
    target.data.transform(OBLIQUE[1] @ target.matrix_world)   # the tilt in the coordinates themselves
    target.matrix_world = Matrix.Identity(4)
    bpy.context.view_layer.update()
    bpy.context.scene.frame_set(FRAME)
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Target 'fat_male' is tilted 32° from Z",
                         "Turn the Target's object, not its mesh")


@pytest.mark.parametrize("degrees", [3.0, 30.0])
def test_a_tilted_source_rig_is_refused_but_an_animated_fall_is_the_motion(demo_blend, degrees):
    settings = open_demo(demo_blend)
    rig = mesh_io.armature_of(settings.source)
    _turn(rig, Matrix.Rotation(math.radians(degrees), 4, (1.0, 1.0, 0.0)))
    bpy.context.scene.frame_set(FRAME)
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, f"is tilted {degrees:.1f}° off Z by its object",
                         "average_male")
    _run_expecting_error(bpy.ops.shape_transfer.detect_contacts, f"is tilted {degrees:.1f}° off Z")
    # the same rotation keyed on the rig (a fall animated on the object) is motion: not this refusal
    rig.keyframe_insert("rotation_euler", frame=1)
    assert mesh_io.moves_by_itself(rig) and mesh_io.moves_by_itself(settings.source)


def test_a_rig_scaled_at_a_later_frame_is_refused_naming_that_frame(demo_blend):
    settings = open_demo(demo_blend)
    rig = mesh_io.armature_of(settings.source)
    settings.use_scene_range = False
    settings.frame_start, settings.frame_end = 1, 3
    settings.iterations = 1
    rig.keyframe_insert("scale", frame=2)
    rig.scale = (0.01, 0.01, 0.01)
    rig.keyframe_insert("scale", frame=3)
    bpy.context.scene.frame_set(1)
    # before: only the first frame read was checked; every frame solved is now (as the batch)
    _run_expecting_error(bpy.ops.shape_transfer.bake_animation, "Posed Source 'average_male' at frame 3 is")
