# SPDX-License-Identifier: GPL-3.0-or-later
"""The rigs' joints as the limbs' pivots (core.pivots; docs/solver.md)."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import errors, metrics
from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts
from bl_ext.user_default.contact_shape_transfer.core.parts import joints
from bl_ext.user_default.contact_shape_transfer.core.pivots import rig_pivots


@pytest.fixture(scope="module")
def topo():
    return bd.load_topology()


@pytest.fixture(scope="module")
def layout(topo):
    return core.part_layout(topo.polygons, topo.parts, topo.root)


def _pivots(topo, layout, body, heads=None):
    return rig_pivots(layout, body.rest, body.bone_heads if heads is None else heads, topo.bone_parents,
                      topo.weights, topo.bone_names)


def test_each_limb_gets_the_head_of_the_bone_it_turns_about(topo, layout):
    body = bd.load_body("short_stocky_male")
    pv = _pivots(topo, layout, body)
    bone = {layout.names[q]: topo.bone_names[pv.bones[q]] for q in range(layout.n_parts) if pv.bones[q] >= 0}
    assert pv.count == layout.n_parts - 1 and not pv.refused
    # the arm turns about upperarm01 (the preset's joint), not shoulder01 (the bone entering
    # the part: it holds most of the deltoid), the thigh not about its twist bone upperleg02
    assert bone["upperarm.L"] == "upperarm01.L" and bone["thigh.R"] == "upperleg01.R"
    assert bone["shin.L"] == "lowerleg01.L" and bone["hand.R"] == "wrist.R"
    # his rig's knee is far above the knee's seam: the reason the rig is read at all
    q = layout.names.index("shin.L")
    assert np.linalg.norm(pv.points[q] - joints(layout, body.rest)[q]) > 0.06


def test_a_rig_away_from_its_mesh_gives_no_pivot_and_says_why(topo, layout):
    body = bd.load_body("average_male")
    pv = _pivots(topo, layout, body, heads=body.bone_heads + np.array([0.0, 1.0, 0.0]))
    assert pv.count == 0
    assert len(pv.refused) == layout.n_parts - 1
    assert any("thigh.L" in line and "seam radii" in line for line in pv.refused)


def _knee_raise(topo):
    src, tgt = bd.load_body("average_male"), bd.load_body("short_stocky_male")
    posed = bd.skin(topo, src, bd.load_pose("average_male", "knee_raise"))
    gt = bd.ground_truth(topo, "average_male", "short_stocky_male", "knee_raise")
    return src, tgt, (posed[0] if posed.ndim == 3 else posed), (gt[0] if gt.ndim == 3 else gt)


def test_with_both_rigs_the_start_bends_where_the_targets_rig_does(topo, layout):
    # the ground truth of a contact-free pose is the Target posed by its own rig with the
    # Source's joint angles: a start about both rigs' joints lands within a few mm of it,
    # about the seams it bends his knee 4 edge rings too low
    src, tgt, posed, gt = _knee_raise(topo)
    both = (_pivots(topo, layout, src).points, _pivots(topo, layout, tgt).points)
    seams = metrics.pve(posed_by_parts(layout, src.rest, posed, tgt.rest, 0.0), gt)
    rigs = metrics.pve(posed_by_parts(layout, src.rest, posed, tgt.rest, 0.0, pivots=both), gt)
    assert seams > 10.0 and rigs < 3.0, (seams, rigs)
    # a part only one rig gives a joint keeps the seam rule (a joint without its partner on
    # the other body would be offset by a gap measured somewhere else)
    one = (np.full_like(both[0], np.nan), both[1])
    assert np.array_equal(posed_by_parts(layout, src.rest, posed, tgt.rest, 0.0, pivots=one),
                          posed_by_parts(layout, src.rest, posed, tgt.rest, 0.0))


def test_the_rigs_put_the_short_stocky_knee_raise_within_the_pve_bound(topo, layout):
    src, tgt, posed, gt = _knee_raise(topo)
    pve = {}
    for label, kw in (("seams", {}), ("rigs", {"source_pivots": bd.rig_joints(topo, src),
                                              "target_pivots": bd.rig_joints(topo, tgt)})):
        res = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root, **kw)
        m = metrics.evaluate(res.vertices, tgt.rest, topo.polygons, topo.parts, topo.root, ground_truth=gt)
        assert m["max_depth_nonadjacent_mm"] <= 2.0 and m["volume_error_max_percent"] <= 2.0, (label, m)
        pve[label] = m["pve_mm"]
    assert pve["seams"] > 10.0 and pve["rigs"] <= 5.0, pve


def test_pivots_are_checked_before_any_work(topo):
    src = bd.load_body("average_male")
    with pytest.raises(errors.InputTypeError, match="source_pivots: 'knee' is not one of the 17 parts"):
        core.transfer_pose(src.rest, src.rest, src.rest, topo.polygons, topo.parts, topo.root,
                           source_pivots={"knee": (0.0, 0.0, 0.5)}, target_pivots={})
    with pytest.raises(errors.TransferError):
        core.transfer_pose(src.rest, src.rest, src.rest, topo.polygons, topo.parts, topo.root,
                           target_pivots={"shin.L": (0.0, float("nan"), 0.5)})


def test_an_animation_with_a_joint_only_one_rig_has_keeps_that_part_on_its_seam(topo, layout):
    src, tgt = bd.load_body("average_male"), bd.load_body("child")
    walk = bd.skin(topo, src, bd.load_pose("average_male", "walk"))[:2]
    source, target = bd.rig_joints(topo, src), bd.rig_joints(topo, tgt)
    del source["shin.L"]            # the Target's rig has a knee, the Source's none
    res = core.transfer_animation(src.rest, walk, tgt.rest, topo.polygons, topo.parts, topo.root,
                                  source_pivots=source, target_pivots=target)
    assert len(res.frames) == 2 and np.isfinite(np.asarray(res.frames)).all()
    # the knee the Source's rig lacks is not used: the same frames as with neither rig's knee
    del target["shin.L"]
    neither = core.transfer_animation(src.rest, walk, tgt.rest, topo.polygons, topo.parts, topo.root,
                                      source_pivots=source, target_pivots=target)
    assert np.array_equal(np.asarray(res.frames), np.asarray(neither.frames))
