# SPDX-License-Identifier: GPL-3.0-or-later
"""The fast solve is continuous and equivariant (issue 12): 1e-9 m of noise on the Target,
or the whole scene turned about Z and moved, gives the same result.

Average male -> child, hand on belly, at the default settings: before (main b0e727b), 1e-9 m
of noise moved the result 0.44 and 0.04 mm mean (max 4.6 and 2.8 mm, two seeds) and the scene
turned 134° 0.39 mm mean (max 4.5 mm); after, 0.000 mm (max < 0.001 mm). See
``bench/sensitivity.py`` for more cases.
"""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data, collision

MEAN_MM, MAX_MM = 0.1, 1.0


def rot_z(degrees):
    t = np.radians(degrees)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])


def distances_mm(a, b):
    d = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1) * 1000.0
    return float(d.mean()), float(d.max())


@pytest.fixture(scope="module")
def case():
    topo = body_data.load_topology()
    source = body_data.load_body("average_male")
    posed = np.asarray(body_data.skin(topo, source, body_data.load_pose("average_male", "hand_on_belly"),
                                      frames=[0])).reshape(-1, 3)
    target = body_data.load_body("child").rest
    s = core.Settings()
    contacts = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root, s)

    def solve(src, pos, tgt):
        return core.transfer_pose(src, pos, tgt, topo.polygons, topo.parts, topo.root, s,
                                  contacts=contacts).vertices

    return solve, source.rest, posed, target, solve(source.rest, posed, target)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_nanometre_of_noise_on_the_target_does_not_move_the_result(case, seed):
    solve, source, posed, target, reference = case
    noisy = target + np.random.default_rng(seed).normal(0.0, 1e-9, target.shape)
    mean, worst = distances_mm(solve(source, posed, noisy), reference)
    assert mean < MEAN_MM and worst < MAX_MM, (mean, worst)


def test_the_scene_turned_about_z_and_moved_gives_the_result_turned_and_moved(case):
    solve, source, posed, target, reference = case
    R, shift = rot_z(134.0), np.array([1.3, -2.1, 0.0])
    turned = solve(source @ R.T + shift, posed @ R.T + shift, target @ R.T + shift)
    mean, worst = distances_mm((turned - shift) @ R, reference)
    assert mean < MEAN_MM and worst < MAX_MM, (mean, worst)


def test_the_float64_nearest_point_is_the_float32_trees_within_its_rounding():
    # the re-projection onto the returned face's neighbourhood agrees with the tree's own
    # answer (float32) and is exact where the tree is not: a point above a triangle's middle
    from mathutils.bvhtree import BVHTree

    rng = np.random.default_rng(3)
    tris = rng.normal(size=(50, 3, 3))
    pts = rng.normal(size=(50, 3)) * 2.0
    near = core.mesh.closest_points_on_triangles(pts, tris[:, 0], tris[:, 1], tris[:, 2])
    for p, t, q in zip(pts, tris, near):
        tree = BVHTree.FromPolygons(t.tolist(), [[0, 1, 2]], all_triangles=True)
        loc = np.array(tree.find_nearest(p.tolist())[0])
        assert np.linalg.norm(loc - q) < 1e-5
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])
    q = core.mesh.closest_points_on_triangles(np.array([[0.25, 0.25, 0.7]]), a, b, c)
    assert np.allclose(q, [[0.25, 0.25, 0.0]], atol=1e-15)


def test_the_ray_frame_turns_with_the_body():
    rng = np.random.default_rng(4)
    V = rng.normal(size=(300, 3))
    R = rot_z(71.0)
    A, B = collision.body_yaw(V), collision.body_yaw(V @ R.T + [3.0, -1.0, 0.5])
    assert np.allclose(B, R @ A, atol=1e-12)
