# SPDX-License-Identifier: GPL-3.0-or-later
"""The fast minimizer's outer iterations stop once an iterate meets the contact terms, and
only then."""

import numpy as np

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data, metrics, minimize_fast
from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel


def _arms_down():
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("child")
    posed = body_data.skin(topo, src, body_data.load_pose("average_male", "arms_down"))
    return topo, src, tgt, posed


def test_a_pose_whose_contacts_are_met_stops_early_and_ends_where_the_full_budget_does():
    topo, src, tgt, posed = _arms_down()
    early = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root)
    assert early.iterations == minimize_fast.MIN_ITERATIONS
    # tolerance 0 turns every early stop off: the whole budget runs
    full = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root,
                              settings=core.Settings(tolerance=0.0))
    assert full.iterations == core.Settings().iterations() > early.iterations
    ev = metrics.Evaluator(tgt.rest, topo.polygons, topo.parts, topo.root)
    a, b = ev(early.vertices), ev(full.vertices)
    for m in (a, b):
        assert m["max_depth_nonadjacent_mm"] <= 2.0 and m["ground_depth_mm"] <= 2.0
        assert m["volume_error_max_percent"] <= 2.0
    # the iterations left would only have traded shape energy against contacts already met
    gap = np.linalg.norm(np.asarray(early.vertices) - np.asarray(full.vertices), axis=1)
    assert gap.mean() <= 0.002, gap.mean()


def test_contacts_are_not_met_while_a_kept_pair_is_apart_or_a_vertex_deep():
    topo, src, tgt, posed = _arms_down()
    layout = core.part_layout(topo.polygons, topo.parts, topo.root)
    s = core.Settings()
    hand = layout.members[layout.index("hand.L")]
    belly = layout.members[layout.index("belly")]
    V = tgt.rest.copy()
    none = np.zeros(0, dtype=np.int64)
    model = EnergyModel(layout, topo.polygons, tgt.rest, s, np.zeros((0, 2), dtype=np.int64), none, 0.017)
    assert minimize_fast._contact_state(model, V, model.collision.penetrations(V), s).met()
    # a kept pair 20 cm apart: 1 of 1 pairs outside the threshold
    model.pairs = np.array([[hand[0], belly[0]]])
    assert not minimize_fast._contact_state(model, V, model.collision.penetrations(V), s).met()
    model.pairs = np.zeros((0, 2), dtype=np.int64)
    # the hand moved into the belly
    deep = V.copy()
    deep[hand] += V[belly].mean(axis=0) - V[hand].mean(axis=0)
    assert not minimize_fast._contact_state(model, deep, model.collision.penetrations(deep), s).met()
    # below the ground
    low = V - [0.0, 0.0, 0.005]
    assert not minimize_fast._contact_state(model, low, model.collision.penetrations(low), s).met()


def test_contacts_are_met_with_95_percent_of_the_pairs_within_and_nothing_2_mm_deep():
    State = minimize_fast.ContactState
    assert State(257, 270, 58, 60, 0.0015).met() and not State(255, 270, 58, 60, 0.0015).met()
    assert not State(257, 270, 56, 60, 0.0015).met()     # the ground's kept vertices count too
    assert not State(270, 270, 60, 60, 0.0021).met()


def test_an_iterate_short_of_its_contacts_goes_on_though_it_kept_no_more_pairs(monkeypatch):
    """Average male -> fat male, hand on belly: about 47 % of the 270 pairs within the threshold
    after each of the first iterations. A rule that also stopped when an iteration brought no
    more pairs within (session 12) stopped it after 2; on bodies the bench does not have, such
    stops lost contacts the full budget keeps (a tall heavy male, arms crossed: 93.9 % kept
    instead of 100 %; docs/solver.md)."""
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_male")
    posed = body_data.skin(topo, src, body_data.load_pose("average_male", "hand_on_belly"))
    met = []
    orig = minimize_fast._contact_state

    def spy(model, V, pen, s):
        state = orig(model, V, pen, s)
        met.append(state.met())
        return state

    monkeypatch.setattr(minimize_fast, "_contact_state", spy)
    r = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root)
    assert met and not any(met)
    assert r.iterations > minimize_fast.MIN_ITERATIONS
