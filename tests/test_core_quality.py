# SPDX-License-Identifier: GPL-3.0-or-later
"""The issue's quality bounds on real MakeHuman bodies (fixtures), fast minimizer.

Bounds: no vertex deeper than 2 mm inside a non-adjacent part or below the
ground, every part volume within 2 % of the target's, contact-free poses within
10 mm PVE of the ground truth, >= 95 % of kept pose contacts within threshold.
"""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import metrics


@pytest.fixture(scope="module")
def topo():
    return bd.load_topology()


def _frame0(a):
    return a[0] if a.ndim == 3 else a


def _have(body, pose):
    return pose in bd.list_poses(body)


def transfer(topo, src, tgt, pose, drop_part_contacts=False, keep_part_contacts=False, rigs=False):
    S, T = bd.load_body(src), bd.load_body(tgt)
    pivots = dict(source_pivots=bd.rig_joints(topo, S), target_pivots=bd.rig_joints(topo, T)) if rigs else {}
    posed = _frame0(bd.skin(topo, S, bd.load_pose(src, pose)))
    groups = core.detect_contacts(S.rest, posed, topo.polygons, topo.parts, topo.root)
    for g in groups:
        if not g.is_ground and (drop_part_contacts or keep_part_contacts):
            g.keep = keep_part_contacts
    res = core.transfer_pose(S.rest, posed, T.rest, topo.polygons, topo.parts, topo.root, contacts=groups,
                             **pivots)
    kept = [g.pairs for g in groups if g.keep and not g.is_ground]
    pairs = np.concatenate(kept) if kept else None
    gt = _frame0(bd.ground_truth(topo, src, tgt, pose))
    m = metrics.evaluate(res.vertices, T.rest, topo.polygons, topo.parts, topo.root, ground_truth=gt,
                         contact_pairs=pairs, threshold=res.threshold)
    copy = _frame0(bd.skeletal_copy(topo, src, tgt, pose))
    mc = metrics.evaluate(copy, T.rest, topo.polygons, topo.parts, topo.root, contact_pairs=pairs,
                          threshold=res.threshold)
    return res, m, mc


def assert_bounds(m):
    assert m["max_depth_nonadjacent_mm"] <= 2.0, m
    assert m["ground_depth_mm"] <= 2.0, m
    assert m["volume_error_max_percent"] <= 2.0, m


def test_average_to_fat_arms_down_pushes_the_arms_out(topo):
    res, m, copy = transfer(topo, "average_male", "fat_male", "arms_down")
    assert copy["max_depth_nonadjacent_mm"] > 2.0  # the skeletal copy sinks the arms in
    assert_bounds(m)
    assert m["pve_mm"] <= 10.0, m
    e = res.energies
    assert e["total"][-1] < 0.2 * e["total"][0]
    assert e["repulsion"][-1] < 1e-6 and e["volume"][-1] < 1e-4


def test_fat_to_thin_arms_down(topo):
    S = bd.load_body("fat_male")
    posed = _frame0(bd.skin(topo, S, bd.load_pose("fat_male", "arms_down")))
    groups = [g for g in core.detect_contacts(S.rest, posed, topo.polygons, topo.parts, topo.root)
              if not g.is_ground]
    # the heavy body's arms hang against its belly: resting contacts, shape-driven, dropped
    assert {frozenset(g.parts) for g in groups} >= {frozenset(("belly", "upperarm.L")),
                                                     frozenset(("belly", "upperarm.R"))}
    assert groups and not any(g.pose_driven or g.keep for g in groups)
    # so by default the thin body's arms hang free, as the source's angles put them
    res, m, _ = transfer(topo, "fat_male", "thin_tall_male", "arms_down")
    assert_bounds(m)
    assert m["pve_mm"] <= 10.0, m
    # an artist who keeps them gets them on the thin body; the skeletal copy loses them
    res, m, copy = transfer(topo, "fat_male", "thin_tall_male", "arms_down", keep_part_contacts=True)
    assert_bounds(m)
    assert m["contacts_kept_percent"] >= 95.0, m
    assert copy["contacts_kept_percent"] < 50.0, copy


def test_seated_creases_stay_pose_driven(topo, monkeypatch):
    """Belly on thighs and thigh on thigh when seated were close at rest too, but they are
    flexion creases at the hips (the pose makes them), not resting contacts."""
    from bl_ext.user_default.contact_shape_transfer.core import contacts

    def pose_pairs(S, posed):
        groups = core.detect_contacts(S.rest, posed, topo.polygons, topo.parts, topo.root)
        return {frozenset(g.parts): len(g) for g in groups if g.pose_driven and not g.is_ground}

    for body in ("average_male", "fat_male"):
        S = bd.load_body(body)
        posed = _frame0(bd.skin(topo, S, bd.load_pose(body, "sitting")))
        pose = pose_pairs(S, posed)
        for pair in (("belly", "thigh.L"), ("belly", "thigh.R"), ("thigh.L", "thigh.R")):
            assert pose.get(frozenset(pair), 0) >= 10, (body, pair, pose)
        # without the crease rule they would have been resting contacts, and dropped
        with monkeypatch.context() as m:
            m.setattr(contacts, "CREASE_RADII", 0.0)
            no_crease = pose_pairs(S, posed)
        assert no_crease.get(frozenset(("belly", "thigh.L")), 0) < pose[frozenset(("belly", "thigh.L"))] / 2


def test_adult_to_child_walk(topo):
    res, m, _ = transfer(topo, "average_male", "child", "walk")
    assert_bounds(m)
    assert m["pve_mm"] <= 10.0, m


@pytest.mark.skipif(not _have("thin_tall_male", "hand_on_belly"), reason="hand_on_belly fixture not generated yet")
def test_thin_to_fat_hand_on_belly(topo):
    res, m, copy = transfer(topo, "thin_tall_male", "fat_male", "hand_on_belly")
    print("hand_on_belly kept %", m["contacts_kept_percent"], "copy", copy["contacts_kept_percent"])
    assert copy["max_depth_nonadjacent_mm"] > 20.0  # the copied hand sinks into the belly
    assert_bounds(m)
    # the rigid phase alone keeps ~30 %; the local contact step lets hand and belly give
    assert m["contacts_kept_percent"] >= 95.0, (m, copy)
    # ... a little: the shape stays close to the target's (mean offset error, mm)
    assert m["shape_error_mm"] <= 0.5, m


@pytest.mark.skipif(not _have("average_male", "hand_on_shoulder"), reason="hand_on_shoulder fixture not generated yet")
def test_adult_to_child_hand_on_shoulder(topo):
    res, m, copy = transfer(topo, "average_male", "child", "hand_on_shoulder")
    print("hand_on_shoulder kept %", m["contacts_kept_percent"], "copy", copy["contacts_kept_percent"])
    assert_bounds(m)
    assert m["contacts_kept_percent"] >= 95.0, m


@pytest.mark.skipif(not _have("fat_male", "seated_hands_on_knees"), reason="seated_hands_on_knees fixture not generated yet")
def test_heavy_seated_inner_thighs_end_apart(topo):
    """The old heavy male's inner thighs cross, each inside the other, when the fat male's
    seated pose presses them together: both skins give (the local contact step holds a
    crossing's vertices apart relative to each other); pushed each onto the other's surface
    as it was, they crossed again every round and ended 2.1 mm deep."""
    res, m, copy = transfer(topo, "fat_male", "old_heavy_male", "seated_hands_on_knees")
    assert copy["max_depth_nonadjacent_mm"] > 2.0, copy
    assert_bounds(m)
    assert m["contacts_kept_percent"] >= 95.0, m


def test_fat_to_teen_hand_on_cheek_keeps_the_hand_on_the_face(topo):
    # the fingers sink into the chin and the jaw, which are thinner than the hand: the
    # pass-through guard took every rigid step for a crossing of the head's middle and
    # refused them all (84.3 % kept, 2.2 mm deep; minimize_fast.OPPOSITE_CHORD)
    res, m, copy = transfer(topo, "fat_male", "teen_female", "hand_on_cheek")
    assert_bounds(m)
    assert m["contacts_kept_percent"] >= 95.0, (m, copy)
    assert m["contacts_kept_percent"] > copy["contacts_kept_percent"], (m, copy)


def test_heavy_seated_belly_on_the_thighs_ends_within_the_bound(topo):
    """The fat female's belly rests on her thighs when the fat male sits: two skins that
    both give settle over more repair rounds than a hand on a belly, and not monotonically
    (the best of the first four was 2.1 mm deep, belly in thigh; the local contact step
    goes on while no state is within local_max_depth, up to as many rounds again)."""
    res, m, copy = transfer(topo, "fat_male", "fat_female", "sitting")
    assert copy["max_depth_nonadjacent_mm"] > 2.0, copy
    assert_bounds(m)
    assert m["contacts_kept_percent"] >= 95.0, m


def test_fingertip_at_the_chest_and_neck_seam_ends_outside(topo):
    """A fingertip resting where the chest meets the neck was pushed out of the chest
    through its seam cap into the neck and back, round after round (0.44 mm inside at
    the end, the skeletal copy's hand 0.0 mm): its way out is through the two parts'
    skin. It now ends touching (within touch_depth), keeping its pairs."""
    res, m, copy = transfer(topo, "fat_male", "muscular_male", "hand_on_shoulder")
    assert_bounds(m)
    assert m["max_depth_nonadjacent_mm"] <= 1000.0 * core.Settings().touch_depth, m
    assert m["max_depth_nonadjacent_mm"] <= copy["max_depth_nonadjacent_mm"] + 1e-6, (m, copy)
    assert m["contacts_kept_percent"] >= 95.0, m
    assert m["contacts_kept_percent"] > copy["contacts_kept_percent"], (m, copy)


@pytest.mark.skipif(not _have("average_male", "seated_hands_on_knees"), reason="seated_hands_on_knees fixture not generated yet")
@pytest.mark.parametrize("source", ["average_male", "fat_male"])
def test_thighs_crossing_at_the_top_of_the_crease_end_touching(topo, source):
    """With the rigs' joints, the average male's seated pose presses the old thin female's
    inner thighs together: at the top of the crease two vertices cross, each the other's
    anchor, 0.26 mm inside and 4 mm behind each other's tangent plane. Their two rows asked
    for opposite changes of one difference and the rounds left them crossed (0.26 mm, the
    skeletal copy 0.0 mm; from the fat male 0.71 mm); one row apart along their skins' normals
    ends them touching."""
    res, m, copy = transfer(topo, source, "old_thin_female", "seated_hands_on_knees", rigs=True)
    assert_bounds(m)
    assert m["max_depth_nonadjacent_mm"] <= 1000.0 * core.Settings().touch_depth, m
    assert m["max_depth_nonadjacent_mm"] <= copy["max_depth_nonadjacent_mm"] + 1e-6, (m, copy)
    assert m["contacts_kept_percent"] >= 95.0, m


@pytest.mark.skipif(not _have("average_male", "hands_clasped"), reason="hands_clasped fixture not generated yet")
def test_interlocked_fingers_end_touching(topo):
    """Clasped onto the average female, the fingers of the two hands interlock: the local
    contact rounds push one finger out and its neighbour back in, round after round, and
    ended with three vertices 0.11-0.21 mm inside the other hand (the skeletal copy 0.0 mm).
    What the rounds leave is pushed out vertex by vertex (``minimize_fast._polish``)."""
    res, m, copy = transfer(topo, "average_male", "average_female", "hands_clasped", rigs=True)
    assert_bounds(m)
    assert m["max_depth_nonadjacent_mm"] <= 1000.0 * core.Settings().touch_depth, m
    assert m["max_depth_nonadjacent_mm"] <= copy["max_depth_nonadjacent_mm"] + 1e-6, (m, copy)
    assert m["contacts_kept_percent"] >= 95.0, m
