# SPDX-License-Identifier: GPL-3.0-or-later
"""core.mocap and core.bone_maps without Blender data: BVH conventions, the retarget on a
clip made from the rig itself, resampling."""

import numpy as np
from mathutils import Euler
from scipy.spatial.transform import Rotation

from bl_ext.user_default.contact_shape_transfer.core import body_data, bone_maps, mocap

C = mocap.Y_UP_TO_Z_UP


def test_euler_channels_compose_in_channel_order_like_blenders_importer():
    angles = np.radians([20.0, -35.0, 50.0])
    # The importer: Euler(angles, rot_order_str[::-1]).to_matrix() for channels Z Y X.
    expected = np.array(Euler(tuple(angles), "XYZ").to_matrix())
    assert np.allclose(mocap.euler_matrices(angles, "ZYX"), expected)
    expected = np.array(Euler(tuple(angles), "ZXY").to_matrix())
    assert np.allclose(mocap.euler_matrices(angles, "YXZ"), expected)


def _clip_from_rig(rig, world_rotations, root_translation, frame_time=1 / 30):
    """A BVH clip (Y up, zero-rotation rest = the rig's rest) that plays the given world
    rotations (f, b, 3, 3, Z up) and root translation (f, 3)."""
    b = len(rig.names)
    offsets = np.array([rig.heads[j] - (rig.heads[p] if p >= 0 else 0.0)
                        for j, p in enumerate(rig.parents)]) @ C     # Z up -> Y up: C^T v
    W = np.swapaxes(C, 0, 1)[None, None] @ world_rotations @ C[None, None]
    local = W.copy()
    child = rig.parents >= 0
    local[:, child] = np.swapaxes(W[:, rig.parents[child]], -1, -2) @ W[:, child]
    zyx = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler("ZYX").reshape(-1, b, 3)
    angles = zyx[..., ::-1].copy()                                   # (x, y, z)
    locations = np.zeros((len(W), b, 3))
    locations[:, 0] = (rig.heads[0] + root_translation) @ C
    return mocap.Clip(name="self", joints=rig.names, parents=rig.parents, offsets=offsets,
                      end_sites=np.full((b, 3), np.nan), rot_orders=("ZYX",) * b,
                      has_location=np.arange(b) == 0, locations=locations, angles=angles,
                      frame_time=frame_time)


def test_a_clip_of_the_rig_itself_comes_back_exactly():
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads["average_male"], data.tails["average_male"])
    rng = np.random.default_rng(3)
    f, b = 4, len(rig.names)
    rotvecs = rng.normal(scale=0.3, size=(f, b, 3))
    G = body_data.bone_transforms(rig.parents, rig.heads, rotvecs, np.zeros((f, 3)))
    world = G[..., :3]
    T = np.array([[0, 0, 0], [0.01, -0.05, 0.02], [0.02, -0.1, 0.0], [0.03, -0.16, -0.01]])
    clip = _clip_from_rig(rig, world, T)
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    assert (bone_map.clip_preset, bone_map.rig_preset, len(bone_map)) == ("MPFB_CMU_MB", "MPFB_CMU_MB", 31)
    m = mocap.retarget(clip, rig, bone_map, fps=30, rest="SKELETON", leg_ik=False)
    assert m.frame_count == f and abs(m.scale - 1) < 1e-9
    got = Rotation.from_rotvec(m.rotations.reshape(-1, 3)).as_matrix()
    want = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix()
    assert np.abs(got - want).max() < 1e-9
    assert np.abs(m.root_translation - T).max() < 1e-9
    # With the legs placed by IK, the ankles are still where they were (same skeleton).
    ik = mocap.retarget(clip, rig, bone_map, fps=30, rest="SKELETON", leg_ik=True)
    G_ik = body_data.bone_transforms(rig.parents, rig.heads, ik.rotations, ik.root_translation)
    G_0 = body_data.bone_transforms(rig.parents, rig.heads, rotvecs, T)
    for name in ("LeftFoot", "RightFoot"):
        j = rig.names.index(name)
        a = np.einsum("fij,j->fi", G_ik[:, j, :, :3], rig.heads[j]) + G_ik[:, j, :, 3]
        e = np.einsum("fij,j->fi", G_0[:, j, :, :3], rig.heads[j]) + G_0[:, j, :, 3]
        assert np.abs(a - e).max() < 1e-6, name


def test_resampling_counts_and_times():
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads["child"], data.tails["child"])
    f, b = 25, len(rig.names)
    angle = np.linspace(0, 1.2, f)
    world = np.tile(np.eye(3), (f, b, 1, 1))
    world[:, 0] = Rotation.from_rotvec(np.outer(angle, [0, 0, 1])).as_matrix()  # the root turns
    clip = _clip_from_rig(rig, world, np.zeros((f, 3)), frame_time=1 / 120)
    m = mocap.retarget(clip, rig, bone_maps.map_bones(clip.joints, rig.names), fps=30, rest="SKELETON")
    assert m.frame_count == 7 and np.allclose(m.clip_frames, np.arange(7) * 4)   # 24 / 120 s
    got = np.linalg.norm(m.rotations[:, 0], axis=1)
    assert np.allclose(got, angle[::4], atol=1e-9)
    m = mocap.retarget(clip, rig, bone_maps.map_bones(clip.joints, rig.names), fps=50, rest="SKELETON")
    assert m.frame_count == 11 and np.isclose(m.clip_frames[1], 2.4)
    assert np.isclose(np.linalg.norm(m.rotations[1, 0]), 1.2 / 24 * 2.4)      # interpolated
    # not a calibration pose: a smooth turn
    assert not mocap.calibration_first_frame(clip)


def test_unknown_names_are_listed_not_guessed():
    m = bone_maps.map_bones(["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "Tail1", "Tail2"],
                            list(bone_maps.CANONICAL))
    assert m.unknown == ["Tail1", "Tail2"]
    assert m.missing == ["RightUpLeg", "RightLeg", "RightFoot"]
    none = bone_maps.map_bones(["a", "b"], ["c", "d"])
    assert (none.clip_preset, len(none), none.unknown) == (None, 0, ["a", "b"])


def test_pose_points_skins_long_clips_in_blocks_with_the_same_numbers(monkeypatch):
    """A long clip's points are skinned a block of frames at a time (the blended matrices of
    1,312 sole points over 1,000 frames were 126 MB, skinned three times by ``ground``): the
    same numbers as in one piece, every frame filled, whatever the block size."""
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads["average_male"], data.tails["average_male"])
    rng = np.random.default_rng(5)
    f, b = 23, len(rig.names)
    motion = mocap.Motion(rotations=rng.normal(scale=0.3, size=(f, b, 3)),
                          root_translation=rng.normal(scale=0.1, size=(f, 3)), fps=30.0, scale=1.0,
                          rest="SKELETON", clip_frames=np.arange(f, dtype=float))
    points = rig.heads[:7] + rng.normal(scale=0.05, size=(7, 3))
    weights = rng.random((7, b))
    weights /= weights.sum(axis=1, keepdims=True)
    whole = body_data.skin_vertices(weights, points, body_data.bone_transforms(
        rig.parents, rig.heads, motion.rotations, motion.root_translation))
    for frames_per_block in (1, 4, 22, 23, 100):
        monkeypatch.setattr(mocap, "_SKIN_BLOCK_VALUES", 12 * len(points) * frames_per_block)
        got = mocap.pose_points(rig, motion, points, weights)
        assert got.shape == (f, 7, 3)
        assert np.allclose(got, whole, rtol=0, atol=1e-12), frames_per_block
