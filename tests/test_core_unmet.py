# SPDX-License-Identifier: GPL-3.0-or-later
"""Kept contacts the solver cannot keep are reported (which group, how far), not dropped silently."""

import numpy as np

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import metrics, rigid, tube
from bl_ext.user_default.contact_shape_transfer.core.contacts import ContactGroup


def test_unmet_contacts_lists_kept_groups_below_the_share_with_their_distances():
    V = np.zeros((6, 3))
    V[1] = [0.005, 0, 0]        # pair (0, 1): 5 mm
    V[2] = [0.030, 0, 0]        # pair (0, 2): 30 mm
    V[3, 2] = 0.002             # ground vertex 2 mm up
    V[4, 2] = 0.050             # ground vertex 50 mm up
    V[5] = [0.001, 0, 0]
    groups = [ContactGroup(("a", "b"), np.array([[0, 1], [0, 2]]), True, True),     # 50 % kept
              ContactGroup(("a", "c"), np.array([[0, 5]]), True, True),             # kept
              ContactGroup(("a", "d"), np.array([[0, 2]]), True, False),            # not asked for
              ContactGroup(("foot", "ground"), np.array([[3, -1], [4, -1]]), False, True),   # touches
              ContactGroup(("toe", "ground"), np.array([[4, -1]]), False, True)]            # off it
    out = metrics.unmet_contacts(V, groups, threshold=0.01)
    assert [u["parts"] for u in out] == ["toe-ground", "a-b"]      # farthest first
    ground, ab = out
    assert ground["kept_percent"] == 0.0 and np.isclose(ground["closest_mm"], 50.0)
    assert ab["pairs"] == 2 and np.isclose(ab["closest_mm"], 5.0) and np.isclose(ab["farthest_mm"], 30.0)
    assert np.isclose(ab["median_mm"], 17.5) and ab["threshold_mm"] == 10.0
    assert metrics.unmet_contacts(V, groups, threshold=0.06) == []


def test_transfer_reports_a_contact_it_cannot_keep_without_penetration():
    # a U-shaped tube: its arms are parallel, 0.15 m apart; pairs join the arms' outer
    # sides, which cannot meet without one arm passing through the other
    lengths = (0.3, 0.15, 0.3)
    src, polys, parts = tube.tube(lengths, radius=0.03, ring_vertices=20, rings_per_part=8)
    src = src + [0.0, 0.0, 1.0]
    lay = core.part_layout(polys, parts, "p0")
    rv = np.zeros((3, 3))
    rv[1] = rv[2] = [0, 0, np.pi / 2]
    posed = rigid.apply(lay, src, rv, np.zeros(3), core.joints(lay, src))
    p0, p2 = lay.members[0], lay.members[2]
    mid = posed[:, 1].mean()
    outer0 = p0[np.argsort(posed[p0, 1])[:10]] if posed[p0, 1].mean() < mid else p0[np.argsort(-posed[p0, 1])[:10]]
    outer2 = p2[np.argsort(posed[p2, 1])[:10]] if posed[p2, 1].mean() < mid else p2[np.argsort(-posed[p2, 1])[:10]]
    far = ContactGroup(("p0", "p2"), np.stack([outer0, outer2], axis=1), True, True)
    s = core.Settings(contact_threshold=0.01, use_ground=False, max_iterations=4)
    res = core.transfer_pose(src, posed, src, polys, parts, "p0", s, contacts=[far])
    assert [u["parts"] for u in res.unmet_contacts] == ["p0-p2"]
    u = res.unmet_contacts[0]
    assert u["kept_percent"] < 95.0 and u["closest_mm"] > 100.0 and u["threshold_mm"] == 10.0
    d = np.linalg.norm(res.vertices[outer0] - res.vertices[outer2], axis=1) * 1000
    assert np.isclose(u["farthest_mm"], d.max())
    # without the impossible group nothing is reported
    assert core.transfer_pose(src, posed, src, polys, parts, "p0", s, contacts=[]).unmet_contacts == []
