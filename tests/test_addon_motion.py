# SPDX-License-Identifier: GPL-3.0-or-later
"""Load Motion (BVH): the shipped CMU walk on the demo Source, bad files, and a short bake."""

import pathlib
import re

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data, bone_maps, mocap
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io, motion
from bl_ext.user_default.contact_shape_transfer.operators.demo_characters import _bone_name

from test_addon_demo import demo_blend, open_demo, scene_census  # noqa: F401  (fixture)

CLIP = pathlib.Path(__file__).resolve().parent.parent / "data" / "mocap" / "cmu_12_01_walk.bvh"
FPS = 30


def _load(path=CLIP, undo=False, **props):
    return bpy.ops.shape_transfer.load_motion('EXEC_DEFAULT', undo, filepath=str(path), **props)


@pytest.fixture(scope="module")
def loaded_blend(demo_blend, tmp_path_factory):  # noqa: F811
    """The demo with the CMU walk loaded at 30 fps, saved: (path, evaluated frames (f, n, 3))."""
    settings = open_demo(demo_blend)
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = FPS, 1.0
    source = settings.posed_source
    rest_before = mesh_io.rest_vertices(source)
    assert _load() == {'FINISHED'}
    scene = bpy.context.scene
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    V = mesh_io.frames_vertices(source, frames)
    assert np.array_equal(mesh_io.rest_vertices(source), rest_before)  # the mesh is untouched
    path = tmp_path_factory.mktemp("motion") / "walk.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return str(path), V


@pytest.fixture
def loaded(loaded_blend):
    """(source, rig, evaluated frames) in the reopened file."""
    path, V = loaded_blend
    settings = open_demo(path)
    return settings.posed_source, mesh_io.armature_of(settings.posed_source), V


def test_the_cmu_walk_is_mapped_resampled_and_keeps_the_previous_action(loaded):
    source, rig, V = loaded
    clip = motion.read_clip(CLIP)
    assert clip.frame_count == 524 and round(clip.fps) == 120
    # First frame is CMU's calibration T-pose: dropped, then 523 frames at 120 fps -> 30 fps.
    assert mocap.calibration_first_frame(clip)
    expected = int(np.floor((clip.frame_count - 2) / clip.fps * FPS + 1e-6)) + 1
    assert expected == 131 and len(V) == expected
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, expected)
    action = rig.animation_data.action
    assert action.name == f"{rig.name} cmu_12_01_walk"
    previous = bpy.data.actions[f"{rig.name} walk"]
    assert previous.use_fake_user and previous != action
    mapping = bone_maps.map_bones(clip.joints, rig.data.bones.keys())
    assert (mapping.clip_preset, mapping.rig_preset) == ("CMU", "MPFB_DEFAULT")
    assert sorted(mapping.unknown) == ["LeftFingerBase", "LeftHandIndex1", "RightFingerBase", "RightHandIndex1"]
    assert len(mapping) == 27 and not mapping.missing


def test_the_evaluated_source_walks_forward_on_the_ground(loaded):
    source, rig, V = loaded
    centroid = V.mean(axis=1)
    travel = centroid[-1, :2] - centroid[0, :2]
    # The actor walks 68 units along -Z (BVH), i.e. -Y here; scaled by the ratio of leg lengths.
    clip = motion.read_clip(CLIP)
    _W, P = mocap.forward_kinematics(clip)
    scale = mocap.retarget(clip, motion.rig_of(rig), bone_maps.map_bones(clip.joints, rig.data.bones.keys()),
                           FPS).scale
    clip_travel = np.linalg.norm(P[-1, 0, :2] - P[1, 0, :2]) * scale
    assert travel[1] < -3.5 and abs(np.linalg.norm(travel) / clip_travel - 1) < 0.05, (travel, clip_travel)
    height = np.ptp(V[0, :, 2])
    assert abs(height - np.ptp(mesh_io.rest_vertices(source)[:, 2])) < 0.1  # upright all along
    low = V[:, :, 2].min(axis=1)
    assert abs(low.min()) < 1e-3                        # the lowest frame stands on z = 0
    assert low.max() < 0.040                            # a walk: a foot is always down
    assert (low < 0.010).mean() > 0.3, np.round(low * 1000)  # planted frames near the floor


def test_blender_plays_exactly_the_retargeted_pose(loaded):
    """The keyed action reproduces core.mocap's pose: Blender's armature deformation equals
    body_data's linear blend skinning of the motion (the demo's weights and rest)."""
    source, rig, V = loaded
    topology = body_data.load_topology()
    body = body_data.load_body("average_male")
    clip = motion.read_clip(CLIP)
    r = motion.rig_of(rig)
    bone_map = bone_maps.map_bones(clip.joints, r.names)
    m = mocap.retarget(clip, r, bone_map, FPS)
    skin = motion.skin_of(source, rig, r)
    mocap.clear_arms(r, m, bone_map, *skin)
    points, weights = motion.sole_points(source, rig, r, skin)
    mocap.ground(r, m, points, weights, np.array(rig.matrix_world))
    # The demo's bones are the topology's, some renamed ('foot.L' -> 'foot_bone.L').
    index = {n: i for i, n in enumerate(r.names)}
    perm = [index[_bone_name(n, topology.part_names)] for n in topology.bone_names]
    for frame in (0, 40, 100):
        G = body_data.bone_transforms(r.parents, r.heads, m.rotations[frame:frame + 1],
                                      m.root_translation[frame:frame + 1])
        expected = body_data.skin_vertices(topology.weights, body.rest, G[:, perm])[0]
        assert np.abs(V[frame] - expected).max() < 1e-4, frame


def test_load_motion_is_undoable(demo_blend):  # noqa: F811
    open_demo(demo_blend)
    rig = bpy.data.objects["average_male_rig"]
    before = rig.animation_data.action.name
    bpy.ops.ed.undo_push(message="before")
    assert _load(undo=True) == {'FINISHED'}
    assert bpy.data.objects["average_male_rig"].animation_data.action.name != before
    bpy.ops.ed.undo()
    assert bpy.data.objects["average_male_rig"].animation_data.action.name == before


def _run_expecting_error(*fragments, **props):
    census = scene_census()
    action = bpy.data.objects["average_male_rig"].animation_data.action.name
    with pytest.raises(RuntimeError) as error:
        _load(**props)
    for fragment in fragments:
        assert fragment in str(error.value), str(error.value)
    assert scene_census() == census
    assert bpy.data.objects["average_male_rig"].animation_data.action.name == action


def test_bad_files_are_reported_and_change_nothing(demo_blend, tmp_path):  # noqa: F811
    open_demo(demo_blend)
    text = tmp_path / "notes.bvh"
    text.write_text("MOTION\nnot a skeleton\n")
    _run_expecting_error("'notes.bvh' is not a BVH file", path=text)
    _run_expecting_error("does not exist", path=tmp_path / "missing.bvh")
    # Joints renamed J0, J1, ...: nothing is guessed.
    names = iter(range(100))
    renamed = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)\S+", lambda m: f"{m.group(1)}J{next(names)}",
                     CLIP.read_text(), flags=re.M)
    (tmp_path / "anon.bvh").write_text(renamed)
    _run_expecting_error("no joint of 'anon'", "31 joints", "J0", path=tmp_path / "anon.bvh")
    # A clip whose skeleton has no legs for this rig: the missing joints are named.
    legless = CLIP.read_text().replace("LeftUpLeg", "LeftThing").replace("RightLeg", "RightThing")
    (tmp_path / "legless.bvh").write_text(legless)
    _run_expecting_error("has no bone for the clip's LeftUpLeg, RightLeg", path=tmp_path / "legless.bvh")
    # Truncated motion data.
    lines = CLIP.read_text().splitlines()
    (tmp_path / "short.bvh").write_text("\n".join(lines[:200]) + "\n")
    _run_expecting_error("declares 524 frames but holds", path=tmp_path / "short.bvh")


def test_a_rig_without_the_bones_is_reported(demo_blend):  # noqa: F811
    open_demo(demo_blend)
    rig = bpy.data.objects["average_male_rig"]
    rig.data.bones["lowerleg01.L"].name = "knee_thing.L"
    _run_expecting_error("armature 'average_male_rig' has no bone for the clip's LeftLeg")


def test_a_clip_that_never_touches_its_floor_is_grounded_with_a_warning(demo_blend, tmp_path, capsys):  # noqa: F811
    open_demo(demo_blend)
    lines = CLIP.read_text().splitlines()
    start = lines.index("MOTION") + 3
    for i in range(start, len(lines)):       # the root 60 units up: a clip floating in the air
        values = lines[i].split()
        values[1] = f"{float(values[1]) + 60.0:.4f}"
        lines[i] = " ".join(values)
    (tmp_path / "floating.bvh").write_text("\n".join(lines) + "\n")
    assert _load(path=tmp_path / "floating.bvh") == {'FINISHED'}
    assert "never touches its floor" in capsys.readouterr().out
    V = mesh_io.frames_vertices(bpy.data.objects["average_male"], [1, 30, 60])
    assert abs(V[..., 2].min()) < 0.03


def test_the_2008_and_mixamo_spellings_map_to_the_same_joints():
    clip = list(bone_maps.CANONICAL)
    old = [{"LeftHandIndex1": "LFingers", "RightHandIndex1": "RFingers"}.get(n, n) for n in clip]
    mpfb_cmu = [{"LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}.get(n, n)
                for n in clip]
    m = bone_maps.map_bones(old, mpfb_cmu)
    assert (m.clip_preset, m.rig_preset) == ("CMU_2008", "MPFB_CMU_MB")
    assert m.pairs["LFingers"] == ("LeftHandFinger1",) and len(m) == 31 and not m.unknown
    mixamo = ["mixamorig:" + n for n in ("Hips", "Spine", "Spine1", "Spine2", "Neck", "Head",
                                         "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
                                         "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
                                         "LeftArm", "RightArm", "LeftHandThumb1")]
    m = bone_maps.map_bones(clip, mixamo)
    assert m.rig_preset == "MIXAMO"
    assert m.pairs["LowerBack"] == ("mixamorig:Spine",) and m.pairs["Spine"] == ("mixamorig:Spine1",)
    assert m.pairs["LThumb"] == ("mixamorig:LeftHandThumb1",)
    assert "LHipJoint" in m.unknown and not m.missing


def _cmu_rig(body="average_male"):
    data = body_data.load_rig("cmu_mb")
    return mocap.Rig(data.bone_names, data.bone_parents, data.heads[body], data.tails[body]), data


def test_the_ankles_go_where_the_clips_are_and_the_knees_do_not_cross():
    """Leg IK: the ankles' sideways separation is the clip's (scaled), not what the copied
    hip angles give on hip joints 15.5 cm apart instead of the clip's 24 cm; knees > 8 cm apart."""
    rig, _data = _cmu_rig()
    clip = motion.read_clip(CLIP)
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    assert (bone_map.rig_preset, len(bone_map), bone_map.unknown) == ("MPFB_CMU_MB", 31, [])
    _W, P = mocap.forward_kinematics(clip)
    j = {n: i for i, n in enumerate(clip.joints)}
    names = list(rig.names)
    for leg_ik in (True, False):
        m = mocap.retarget(clip, rig, bone_map, 24, leg_ik=leg_ik)
        G = body_data.bone_transforms(rig.parents, rig.heads, m.rotations, m.root_translation)

        def head(n):
            b = names.index(n)
            return np.einsum("fij,j->fi", G[:, b, :, :3], rig.heads[b]) + G[:, b, :, 3]

        k = np.round(m.clip_frames).astype(int)
        clip_feet = (P[k, j["LeftFoot"], 0] - P[k, j["RightFoot"], 0]) * m.scale
        feet = head("LeftFoot")[:, 0] - head("RightFoot")[:, 0]
        knees = head("LeftLeg")[:, 0] - head("RightLeg")[:, 0]
        if leg_ik:
            assert np.abs(feet - clip_feet).max() < 0.003
            assert knees.min() > 0.08, knees.min()
        else:  # copied angles: the feet 2-4 cm closer together than the clip's
            assert (clip_feet - feet).min() > 0.02, (clip_feet - feet).min()


def _hand_depth(layout, frames):
    """Deepest forearm or hand vertex inside the trunk or a leg over the frames, mm."""
    worst = 0.0
    for frame in frames:
        pen = core.metrics.penetration(layout, frame)
        for pair, depth in pen["depth_by_pair_mm"].items():
            inner, outer = pair.split(">")
            if inner.split(".")[0] in ("hand", "forearm") and outer.split(".")[0] in (
                    "hips", "belly", "thigh", "shin"):
                worst = max(worst, depth)
    return worst


def test_the_hands_swing_past_the_thighs_not_through_them(loaded):
    """The copied arm swing on the average male's proportions (narrower shoulders and a
    longer trunk than the actor's) put its hands 42-46 mm into its thighs; clear_arms turns
    the upper arms out by a few degrees where that happens. Every 4th frame measured."""
    topology = body_data.load_topology()
    layout = core.part_layout(topology.polygons, topology.parts, topology.root)
    body = body_data.load_body("average_male")
    rig, data = _cmu_rig()
    clip = motion.read_clip(CLIP)
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    normals = core.mesh.vertex_normals(body.rest, core.mesh.triangulate(topology.polygons))
    depth = {}
    for clear in (False, True):
        m = mocap.retarget(clip, rig, bone_map, FPS)
        if clear:
            mocap.clear_arms(rig, m, bone_map, body.rest, data.weights, normals)
        depth[clear] = _hand_depth(layout, mocap.pose_points(rig, m, body.rest, data.weights)[::4])
    assert depth[False] > 20.0 and depth[True] <= 1.0, depth
    turned = m.info["arm_clearance_deg"]
    assert 0.0 < max(turned.values()) < 10.0, turned     # a few degrees, not another motion
    # the demo's MakeHuman rig, as Load Motion put the clip on it (the fixture's frames)
    _source, _rig, V = loaded
    assert _hand_depth(layout, V[::4]) <= 1.0


def test_add_demo_characters_with_the_cmu_rig_plays_the_clip():
    assert bpy.ops.shape_transfer.add_demo_characters(motion='CMU') == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    source = settings.source
    rig = mesh_io.armature_of(source)
    data = body_data.load_rig("cmu_mb")
    assert sorted(rig.data.bones.keys()) == sorted(data.bone_names)
    assert rig.animation_data.action.name == f"{rig.name} cmu_12_01_walk"
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, 105)       # 24 fps
    V = mesh_io.frames_vertices(source, [1, 50, 105])
    assert np.abs(V[..., 2].min(axis=1)).max() < 0.002               # on the ground
    assert V[2].mean(0)[1] - V[0].mean(0)[1] < -3.5                  # walks along -Y
    # the parts are still the 17 shipped ones
    topology = body_data.load_topology()
    parts = mesh_io.parts_from_vertex_groups(source, topology.part_names)
    assert all(np.array_equal(parts[p], topology.parts[p]) for p in topology.part_names)


def _cmu_source_frames(fps):
    """The CMU walk on the average male's cmu_mb rig as Load Motion puts it (leg IK, hands
    kept out of the body, grounded), posed in numpy exactly as Blender plays it: (f, n, 3)."""
    topology = body_data.load_topology()
    source = body_data.load_body("average_male")
    rig, data = _cmu_rig()
    clip = motion.read_clip(CLIP)
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    m = mocap.retarget(clip, rig, bone_map, fps)
    normals = core.mesh.vertex_normals(source.rest, core.mesh.triangulate(topology.polygons))
    mocap.clear_arms(rig, m, bone_map, source.rest, data.weights, normals)
    soles = np.flatnonzero(source.rest[:, 2] < 0.02)
    mocap.ground(rig, m, source.rest[soles], data.weights[soles].toarray())
    return mocap.pose_points(rig, m, source.rest, data.weights)


def _worst_over_frames(target, topology, frames):
    """The worst depth inside another part, depth below the ground (mm) and part volume
    error (%) over every frame of a result on ``target``."""
    evaluate = core.metrics.Evaluator(target.rest, topology.polygons, topology.parts, topology.root)
    worst = {"depth": 0.0, "ground": 0.0, "volume": 0.0}
    for frame in frames:
        e = evaluate(frame)
        worst["depth"] = max(worst["depth"], e["max_depth_mm"])
        worst["ground"] = max(worst["ground"], e["ground_depth_mm"])
        worst["volume"] = max(worst["volume"], e["volume_error_max_percent"])
    return worst


def test_a_short_bake_of_the_clip_meets_the_per_frame_bounds():
    """10 frames of the CMU walk on the cmu_mb rig (posed in numpy exactly as Blender plays
    it, see above, hands kept out of the body) onto the fat male, every frame measured
    (core.metrics; part volumes by core.volume.part_volumes): part volumes within 2 % of the
    target's, foot skating <= 2 mm/frame on planted feet, nothing under the ground, no vertex
    deeper than 2 mm inside another part (issue #16's bounds). Before the hands were kept
    out of the source's thighs (42-46 mm inside them) this bake ended 5.0-7.3 mm deep; the
    filter's depth guard keeps the post-pass from sinking the hands back in."""
    topology = body_data.load_topology()
    source, target = body_data.load_body("average_male"), body_data.load_body("fat_male")
    frames = _cmu_source_frames(24)[4:14]
    res = core.transfer_animation(source.rest, frames, target.rest, topology.polygons, topology.parts,
                                  topology.root)
    assert res.frames_done == 10
    worst = _worst_over_frames(target, topology, res.frames)
    skating = res.sequence_metrics()["foot_skating_mm_per_frame"]
    assert worst["volume"] <= 2.0 and worst["ground"] <= 2.0, worst
    assert skating is not None and skating <= 2.0, skating
    assert worst["depth"] <= 2.0, worst


def test_a_heavy_target_walks_the_clip_upright_within_the_per_frame_bounds():
    """The clip's first 24 frames at 30 fps (0.8 s, 0.6 m of walk) onto the fat female,
    every frame measured. The warm start carried each frame's correction by the fitted
    x -> R x + b itself, which turned the frame's travel too: a hips correction tilted by a
    few degrees lowered every start by 3-9 mm, and the solve lifted the feet out of the
    floor by bending the legs, so the body sank frame by frame: here 78 mm below the
    posture of the source's joint angles on the target by frame 23, over the whole clip
    39 cm, with knees in the belly, 14.9 mm deep and 2.1x the source's jitter. Now the
    root's height stays within 3 cm of that posture's (measured 16 mm here, 22 mm over the
    whole clip), and the issue's per-frame bounds hold."""
    from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import blend_weights

    topology = body_data.load_topology()
    source, target = body_data.load_body("average_male"), body_data.load_body("fat_female")
    frames = _cmu_source_frames(FPS)[:24]
    res = core.transfer_animation(source.rest, frames, target.rest, topology.polygons, topology.parts,
                                  topology.root)
    layout = core.part_layout(topology.polygons, topology.parts, topology.root)
    root = layout.members[layout.root]
    W = blend_weights(layout, topology.polygons)
    posture = np.array([posed_by_parts(layout, source.rest, P, target.rest, 0.0, W)[root, 2].mean()
                        for P in frames])
    sunk = posture - res.frames[:, root, 2].mean(axis=1)
    assert np.abs(sunk).max() < 0.03, np.round(sunk * 1000)
    worst = _worst_over_frames(target, topology, res.frames)
    assert worst["depth"] <= 2.0 and worst["volume"] <= 2.0 and worst["ground"] <= 2.0, worst
    seq = res.sequence_metrics()
    assert seq["foot_skating_mm_per_frame"] is not None and seq["foot_skating_mm_per_frame"] <= 2.0, seq
    assert seq["jitter_mm_per_frame2"] <= 1.2 * core.metrics.jitter(frames), seq


def test_a_long_bake_shows_the_frame_count_and_the_time_left():
    from types import SimpleNamespace
    import time

    from bl_ext.user_default.contact_shape_transfer.operators.solver import TransferJob, _duration

    job = SimpleNamespace(frames=list(range(1, 132)), phase='SOLVE', frames_solved=10, posed=[], iterations=0,
                          solve_started=time.perf_counter() - 5.0)
    status = TransferJob.status.fget(job)
    assert status.startswith("Solving frame 11 of 131 (11), 0.50 s a frame, about 1 min ")
    assert status.endswith(" left")
    job.frames_solved = 0
    assert TransferJob.status.fget(job) == "Solving frame 1 of 131 (1)"
    assert (_duration(42), _duration(200), _duration(3900)) == ("42 s", "3 min 20 s", "1 h 05 min")


def test_a_moved_and_turned_rig_walks_from_where_it_stands_and_on_the_ground(demo_blend):  # noqa: F811
    open_demo(demo_blend)
    rig = bpy.data.objects["average_male_rig"]
    rig.location = (2.0, 1.0, 0.5)
    rig.rotation_euler = (0.0, 0.0, np.pi / 2)               # facing +X now
    start = mesh_io.posed_vertices(bpy.data.objects["average_male"], frame=1)
    assert _load() == {'FINISHED'}
    V = mesh_io.frames_vertices(bpy.data.objects["average_male"], [1, 50, 100])
    assert np.abs(V[..., 2].min(axis=1)).max() < 0.002       # world z = 0, not the rig's 0.5
    travel = V[-1].mean(0) - V[0].mean(0)
    assert travel[0] > 2.5 and abs(travel[1]) < 0.3          # the clip's -Y is the rig's: world +X
    assert np.linalg.norm(V[0].mean(0)[:2] - start.mean(0)[:2]) < 0.2   # starts where it stood
