# SPDX-License-Identifier: GPL-3.0-or-later
"""The generated body/pose fixtures and their loader (core/body_data.py)."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from bl_ext.user_default.contact_shape_transfer.core import body_data as bd

# heights (m) measured from the MakeHuman macro factors (shared notes on the data)
NOTE_HEIGHTS = {"thin_tall_male": 1.947, "average_male": 1.730, "average_female": 1.590,
                "fat_male": 1.730, "fat_female": 1.440, "child": 1.309, "muscular_male": 1.730}
STATIC = ("a_pose", "arms_down", "walk", "run")


@pytest.fixture(scope="module")
def topo():
    return bd.load_topology()


@pytest.fixture(scope="module")
def bodies():
    """The tuning half's bodies (the checking half's are tested at the end)."""
    return {n: bd.load_body(n) for n in bd.list_bodies() if n in bd.BODY_NAMES}


def test_topology_shapes(topo):
    n = topo.vertex_count
    assert n == 13380
    assert topo.polygons.shape == (13378, 4) and topo.polygons.dtype == np.int32
    assert topo.polygons.min() == 0 and topo.polygons.max() == n - 1
    assert topo.part_names == bd.PART_NAMES and topo.root == "hips"
    assert len(topo.bone_parents) == len(topo.bone_names) == topo.weights.shape[1]
    # parents precede children (skinning relies on it); exactly one root bone
    assert all(p < j for j, p in enumerate(topo.bone_parents))
    assert (topo.bone_parents < 0).sum() == 1


def test_weights_top8_normalised(topo):
    W = topo.weights
    assert np.allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-9)
    assert np.diff(W.indptr).max() <= 8 and W.data.min() > 0


def test_parts_partition_connected_symmetric(topo):
    n = topo.vertex_count
    counts = np.zeros(n, dtype=int)
    for idx in topo.parts.values():
        counts[idx] += 1
    assert (counts == 1).all(), "every vertex in exactly one part"
    q = topo.polygons
    e = np.concatenate([q[:, [0, 1]], q[:, [1, 2]], q[:, [2, 3]], q[:, [3, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    for name, idx in topo.parts.items():
        ncomp, _ = connected_components(A[idx][:, idx], directed=False)
        assert ncomp == 1, f"{name} has {ncomp} components"
        if name.endswith(".L"):
            assert len(idx) == len(topo.parts[name[:-2] + ".R"])


def test_left_is_plus_x(topo, bodies):
    rest = bodies["average_male"].rest
    assert rest[topo.parts["hand.L"], 0].mean() > 0.3
    assert rest[topo.parts["hand.R"], 0].mean() < -0.3
    # faces -Y: the toes are in front of the heels
    foot = rest[topo.parts["foot.L"]]
    assert foot[foot[:, 2] < 0.02, 1].min() < rest[topo.parts["shin.L"], 1].min() - 0.05


def test_bodies_rest_on_ground_and_heights(bodies):
    assert set(bodies) == set(NOTE_HEIGHTS)
    for name, b in bodies.items():
        assert b.rest.shape == (13380, 3)
        assert abs(b.rest[:, 2].min()) < 1e-6, name
        h = b.rest[:, 2].max() - b.rest[:, 2].min()
        assert abs(h - b.height) < 1e-6
        assert abs(h - NOTE_HEIGHTS[name]) < 0.02, (name, h)


def test_a_pose_is_rest(topo, bodies):
    for name, b in bodies.items():
        V = bd.skin(topo, b, bd.load_pose(name, "a_pose"))
        assert V.shape == (13380, 3)
        assert np.abs(V - b.rest).max() < 1e-6


def test_every_body_has_every_static_pose(bodies):
    for name in bodies:
        poses = bd.list_poses(name)
        for p in STATIC:
            assert p in poses, (name, p)
            assert not bd.load_pose(name, p).contact


def test_arms_down_close_but_clear(topo, bodies):
    arm = np.concatenate([topo.parts[f"{p}.{s}"] for s in "LR" for p in ("forearm", "hand")])
    trunk = np.concatenate([topo.parts[p] for p in ("hips", "belly", "chest", "thigh.L", "thigh.R")])
    gaps = {}
    for name, b in bodies.items():
        V = bd.skin(topo, b, bd.load_pose(name, "arms_down"))
        d, _ = cKDTree(V[trunk]).query(V[arm])
        gaps[name] = d.min()
        up = V[topo.parts["hand.L"], 2].mean()
        assert up < b.rest[topo.parts["hand.L"], 2].mean(), "hands lower than in the A-pose"
    # the fattest body sets the shared angle: close (a few cm at most) but not touching
    assert 0.004 < min(gaps.values()) < 0.04, gaps


@pytest.mark.parametrize("cycle", ["walk", "run"])
def test_cycles_planted_on_ground(topo, bodies, cycle):
    for name in ("average_male", "fat_female", "child"):
        b = bodies[name]
        pose = bd.load_pose(name, cycle)
        assert pose.frame_count >= 40
        V = bd.skin(topo, b, pose)
        assert V.shape == (pose.frame_count, 13380, 3)
        assert np.abs(V[:, :, 2].min(axis=1)).max() < 1e-4, "a foot touches z = 0 every frame"
        skate, handovers = [], 0
        for i in range(1, len(V)):
            c = np.flatnonzero((V[i, :, 2] < 0.003) & (V[i - 1, :, 2] < 0.003))
            if len(c) == 0:   # the stance foot changed between these frames
                handovers += 1
                continue
            skate.append(np.linalg.norm(V[i, c, :2] - V[i - 1, c, :2], axis=1).mean())
        assert handovers <= 2, (name, cycle, handovers)
        # measured 0.22-0.51 mm per frame on average; the body travels forward (-Y)
        assert np.mean(skate) < 1e-3, (name, np.mean(skate))
        assert pose.root_translation[-1, 1] < -0.8


def test_contact_free_ground_truth_and_skeletal_copy(topo, bodies):
    src = bd.load_pose("average_male", "walk")
    gt = bd.ground_truth(topo, "average_male", "child", "walk")
    own = bd.skin(topo, bodies["child"], bd.load_pose("child", "walk"))
    assert gt.shape == own.shape
    assert np.abs(gt - own).max() < 1e-3   # same parameters, same root rule
    sc = bd.skeletal_copy(topo, "average_male", "child", "walk")
    assert np.abs(sc[:, :, 2].min(axis=1)).max() < 1e-4
    assert not np.allclose(sc, gt, atol=1e-3)  # its root xy is scaled, not planted
    frames = bd.skin(topo, bodies["child"], bd.load_pose("child", "walk"), frames=[0, 5])
    assert frames.shape == (2, 13380, 3) and np.allclose(frames[1], own[5])
    assert src.rotations.shape[1] == len(topo.bone_names)


def test_no_file_in_both_folders_and_compact():
    names = [p.name for d in bd.DATA_DIRS for p in d.glob("*.npz")]
    assert len(names) == len(set(names))
    size = sum(p.stat().st_size for d in bd.DATA_DIRS for p in d.iterdir() if p.is_file())
    assert size < 15e6


def test_missing_fixture_is_a_clear_error():
    with pytest.raises(bd.BodyDataError, match="not found"):
        bd.load_body("no_such_body")


# --- contact poses (solved per body by the generator's IK) ---------------------------

CONTACT_SIDES = {"hand_on_belly": "R", "hand_on_shoulder": "R", "arms_crossed": "LR",
                 "sitting": "LR"}


def _hand_vs_body(topo, body, pose, side):
    """(max depth inside, min gap outside) in mm of one hand against the rest of the
    posed body, closed: that arm's vertices are replaced by its unposed arm moved 2 m
    out sideways (the seam becomes a thin tube away from everything). Ray parity with a
    majority of three directions; depth/gap = distance to the nearest surface point.
    ``side`` "leg.L"/"leg.R": the distal half of that thigh, the leg moved 2 m down;
    "ankle.L"/"ankle.R": the distal half of that shin and the foot, the leg moved so."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    V = bd.skin(topo, body, pose)
    if side.startswith(("leg", "ankle")):
        s = side[-1]
        arm_parts = {f"{p}.{s}" for p in ("thigh", "shin", "foot")}
        away = np.array([0.0, 0.0, -2.0])
        th = topo.parts[f"thigh.{s}" if side.startswith("leg") else f"shin.{s}"]
        probe = th[body.rest[th, 2] < np.median(body.rest[th, 2])]
        if side.startswith("ankle"):
            probe = np.concatenate([probe, topo.parts[f"foot.{s}"]])
    else:
        arm_parts = {f"{p}.{side}" for p in ("upperarm", "forearm", "hand")}
        away = np.array([2.0 if side == "L" else -2.0, 0.0, 0.0])
        probe = topo.parts[f"hand.{side}"]
    arm = np.concatenate([topo.parts[p] for p in arm_parts])
    rot0 = pose.rotations.copy()
    rot0[:, [j for j, p in enumerate(topo.bone_parts) if p in arm_parts]] = 0.0
    V0 = bd.skin(topo, body, bd.Pose("x", body.name, rot0, pose.root_translation, True))
    Vb = V.copy()
    Vb[arm] = V0[arm] + away
    q = topo.polygons
    tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    tree = BVHTree.FromPolygons(Vb.tolist(), tris.tolist())
    # skinned arms fold over themselves at the armpit (LBS), so one ray's parity can be
    # wrong there: take the majority of three skewed directions
    dirs = [Vector(v).normalized() for v in ((0.5773, 0.5774, 0.5773), (-0.3, 0.2, 0.93),
                                             (0.41, -0.83, 0.37))]
    depth, gap = 0.0, np.inf
    for p in V[probe]:
        votes = 0
        for d in dirs:
            o, hits = Vector(p), 0
            while True:
                loc = tree.ray_cast(o, d)[0]
                if loc is None:
                    break
                hits, o = hits + 1, loc + d * 1e-6
            votes += hits % 2
        dist = tree.find_nearest(Vector(p), 0.2)[3]
        dist = 0.2 if dist is None else dist
        if votes >= 2:
            depth = max(depth, dist)
        else:
            gap = min(gap, dist)
    return 1000 * depth, 1000 * gap


def test_contact_poses_touch_without_entering(topo, bodies):
    checked = 0
    for name, b in bodies.items():
        for pname, sides in CONTACT_SIDES.items():
            if pname not in bd.list_poses(name):
                assert pname == "arms_crossed", f"{name} lacks {pname}"  # dropped if unclean
                continue
            pose = bd.load_pose(name, pname)
            assert pose.contact and pose.frame_count == 1
            V = bd.skin(topo, b, pose)
            assert abs(V[:, 2].min()) < 1e-4, "feet on the ground"
            for side in sides:
                depth, gap = _hand_vs_body(topo, b, pose, side)
                # the generator's acceptance: palm gap <= 5 mm, hand <= 8 mm deep
                assert depth < 8.0 and (depth > 0 or gap < 5.0), (name, pname, side, depth, gap)
                checked += 1
    assert checked >= 7 * 4


def test_sitting_has_thighs_forward_and_feet_down(topo, bodies):
    for name in ("average_male", "child"):
        b = bodies[name]
        V = bd.skin(topo, b, bd.load_pose(name, "sitting"))
        thigh = V[topo.parts["thigh.L"]]
        knee_y, hip_y = thigh[:, 1].min(), V[topo.parts["hips"], 1].mean()
        assert hip_y - knee_y > 0.25 * b.height      # knees well in front of the hips
        assert V[topo.parts["hips"], 2].mean() < 0.6 * b.rest[topo.parts["hips"], 2].mean()


def test_skeletal_copy_penetrates_fat_belly(topo, bodies):
    """The failure the project fixes: the average male's hand-on-belly angles on the fat
    male put the hand deep into the belly (measured by the generator: see tests/data/README.md)."""
    src = bd.load_pose("average_male", "hand_on_belly")
    T = bd.ground_root_translation(topo, bodies["fat_male"], src.rotations)
    pose = bd.Pose("hand_on_belly", "fat_male", src.rotations, T, True)
    depth, _ = _hand_vs_body(topo, bodies["fat_male"], pose, "R")
    assert depth > 20.0
    own = bd.load_pose("fat_male", "hand_on_belly")
    assert _hand_vs_body(topo, bodies["fat_male"], own, "R")[0] < 8.0


# --- the checking half (tools/fixtures_check.py, issue 15) ---------------------------

def _measured():
    import json
    import pathlib
    path = pathlib.Path(bd.__file__).resolve().parent.parent / "tests" / "data" / "measurements.json"
    return json.loads(path.read_text())


def test_checking_bodies_rest_on_ground_and_span_the_macro_space(topo):
    names = [n for n in bd.list_bodies() if n not in bd.BODY_NAMES]
    assert len(names) + len(bd.BODY_NAMES) >= 12
    params = {n: bd.load_body(n).params for n in names}
    ages = [p["age"] for p in params.values()]
    assert min(ages) < 0.25 and max(ages) == 1.0          # a teenager and a 90-year-old
    assert {p["gender"] for p in params.values()} == {0.0, 1.0}
    for n in names:
        b = bd.load_body(n)
        assert abs(b.rest[:, 2].min()) < 1e-6, n
        if "a_pose" in bd.list_poses(n):
            assert np.abs(bd.skin(topo, b, bd.load_pose(n, "a_pose")) - b.rest).max() < 1e-6


def test_checking_cases_present_exactly_when_clean():
    # a case is written only if its ground truth passed the tuning half's acceptance
    measured = _measured()
    checked = 0
    for pose, per_body in measured.items():
        for body, info in per_body.items():
            if "clean" not in info or body not in bd.list_bodies():
                continue
            if body in bd.BODY_NAMES and pose in bd.POSE_NAMES:
                continue   # the tuning half (arms_crossed is dropped there by its own rule)
            assert (pose in bd.list_poses(body)) == bool(info["clean"]), (body, pose, info)
            checked += 1
    assert checked >= 40


def test_checking_contact_poses_touch_without_entering(topo):
    sides = {"hand_on_hip": "R", "hand_on_head": "R", "hand_on_chest": "R", "hand_on_cheek": "R",
             "hand_on_opposite_thigh": "R", "seated_hands_on_knees": "LR",
             "seated_hand_on_opposite_knee": "R", "hand_on_belly": "R", "hand_on_shoulder": "R",
             "sitting": "LR", "arms_crossed": "LR", "hands_clasped": "LR", "clapping": "LR",
             "hand_on_lower_back": "R", "hand_on_thigh": "R", "legs_crossed": ("ankle.L", "L", "R")}
    checked = 0
    for name in bd.list_bodies():
        b = bd.load_body(name)
        for pname in bd.list_poses(name):
            if pname not in sides or (name in bd.BODY_NAMES and pname in bd.POSE_NAMES):
                continue
            pose = bd.load_pose(name, pname)
            assert pose.contact
            for side in sides[pname]:
                depth, gap = _hand_vs_body(topo, b, pose, side)
                assert depth < 8.0 and (depth > 0 or gap < 5.0), (name, pname, side, depth, gap)
                checked += 1
            if sides[pname] == "R":   # the free left hand is inside nothing (the shared
                # arms_down angle puts the obese female's arms 11.6 mm into the trunk)
                depth, _ = _hand_vs_body(topo, b, pose, "L")
                assert depth == 0.0, (name, pname, "free hand L", depth)
    assert checked >= 10
