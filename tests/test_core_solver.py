# SPDX-License-Identifier: GPL-3.0-or-later
"""The solver on hand-made tubes: repulsion, kept and dropped contacts, both minimizers."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import rigid, tube
from bl_ext.user_default.contact_shape_transfer.core.collision import CollisionModel

LENGTHS = (0.3, 0.15, 0.3)


def u_tube(radius_source, radius_target, bend=np.pi / 2):
    """A three-part tube bent into a U in the x-y plane (1 m above the ground).

    Returns source rest, source posed, target rest, polygons, parts. The two arms
    of the U (p0 and p2) have their axes ~0.15 m apart.
    """
    src, polys, parts = tube.tube(LENGTHS, radius=radius_source, ring_vertices=20, rings_per_part=8)
    tgt, _, _ = tube.tube(LENGTHS, radius=radius_target, ring_vertices=20, rings_per_part=8)
    lift = np.array([0.0, 0.0, 1.0])
    src, tgt = src + lift, tgt + lift
    lay = core.part_layout(polys, parts, "p0")
    rv = np.zeros((3, 3))
    rv[1] = [0, 0, bend]
    rv[2] = [0, 0, bend]
    posed = rigid.apply(lay, src, rv, np.zeros(3), core.joints(lay, src))
    return src, posed, tgt, polys, parts


def max_depth_between(vertices, polys, parts, inner, outer):
    """Largest depth (m) of `inner` vertices inside `outer`'s closed surface, by brute force."""
    lay = core.part_layout(polys, parts, "p0")
    sv, st = core.closed_surface(lay, vertices, outer)
    idx = lay.members[lay.index(inner)]
    ins = core.inside_mask(vertices[idx], sv, st)
    if not ins.any():
        return 0.0
    from bl_ext.user_default.contact_shape_transfer.core.inside import build_tree
    tree = build_tree(sv, st)
    return max(tree.find_nearest(p.tolist())[3] for p in vertices[idx][ins])


def test_fattened_u_tube_arms_are_pushed_apart():
    src, posed, tgt, polys, parts = u_tube(0.04, 0.09)
    # copying the pose onto the fat tube makes its arms overlap by ~3 cm
    copy = rigid.apply(core.part_layout(polys, parts, "p0"), tgt,
                       np.array([[0, 0, 0], [0, 0, np.pi / 2], [0, 0, np.pi / 2]]), np.zeros(3),
                       core.joints(core.part_layout(polys, parts, "p0"), tgt))
    assert max_depth_between(copy, polys, parts, "p2", "p0") > 0.02
    res = core.transfer_pose(src, posed, tgt, polys, parts, "p0", core.Settings(max_iterations=10))
    V = res.vertices
    assert max_depth_between(V, polys, parts, "p2", "p0") <= 0.002
    assert max_depth_between(V, polys, parts, "p0", "p2") <= 0.002
    vol = core.part_volumes(core.part_layout(polys, parts, "p0"), V)
    vt = core.part_volumes(core.part_layout(polys, parts, "p0"), tgt)
    assert np.all(np.abs(vol - vt) <= 0.02 * vt)
    assert res.energies["repulsion"][-1] < 1e-6
    # start + one entry per iteration (+ the returned iterate if it was an earlier one)
    assert len(res.energies["total"]) in (res.iterations + 1, res.iterations + 2)
    assert res.seconds > 0


def _touching_case():
    """A three-link tube "arm" (p1, p2, p3) on a "trunk" p0 (radius 0.05), folded
    so that the side of the last link's tip touches the trunk's top (closest
    vertices a few mm apart). The target's trunk is thinner (0.03): with the
    source's joint angles the tip would float ~2 cm above it; three joints let
    the tip move down without turning."""
    lengths = (0.5, 0.2, 0.15, 0.18)
    src, polys, parts = tube.tube(lengths, radius=0.05, ring_vertices=20, rings_per_part=8)
    thin = lambda x: np.where(x < 0.5, 0.03, 0.05)
    tgt, _, _ = tube.tube(lengths, radius=thin, ring_vertices=20, rings_per_part=8)
    lift = np.array([0.0, 0.0, 1.0])
    src, tgt = src + lift, tgt + lift
    lay = core.part_layout(polys, parts, "p0")
    rv = np.radians([[0, 0, 0], [0, 0, 90], [0, 0, 90], [0, 0, 45]])
    posed = rigid.apply(lay, src, rv, np.zeros(3), core.joints(lay, src))
    return src, posed, tgt, polys, parts


def _arm_pairs(groups):
    return [g for g in groups if set(g.parts) == {"p0", "p3"}]


def test_contacts_are_pose_driven_groups():
    src, posed, tgt, polys, parts = _touching_case()
    s = core.Settings(contact_threshold=0.02, use_ground=False)
    groups = core.detect_contacts(src, posed, polys, parts, "p0", s)
    arm = _arm_pairs(groups)
    assert len(arm) == 1 and arm[0].pose_driven and arm[0].keep and len(arm[0]) > 0
    d = np.linalg.norm(posed[arm[0].pairs[:, 0]] - posed[arm[0].pairs[:, 1]], axis=1)
    assert np.all(d <= 0.02)
    # the same contact in the rest pose is shape-driven, dropped by default
    groups = core.detect_contacts(posed, posed, polys, parts, "p0", s)
    arm = _arm_pairs(groups)
    assert len(arm) == 1 and not arm[0].pose_driven and not arm[0].keep
    # a never-attract mask removes those vertices from every group
    mask = np.zeros(len(src), dtype=bool)
    mask[core.part_layout(polys, parts, "p0").members[3]] = True
    assert not _arm_pairs(core.detect_contacts(src, posed, polys, parts, "p0", s, never_attract=mask))


def test_kept_contact_ends_within_threshold_and_dropped_one_is_free():
    src, posed, tgt, polys, parts = _touching_case()
    t = 0.02
    s = core.Settings(contact_threshold=t, use_ground=False, max_iterations=10)
    groups = core.detect_contacts(src, posed, polys, parts, "p0", s)
    pairs = _arm_pairs(groups)[0].pairs
    kept = core.transfer_pose(src, posed, tgt, polys, parts, "p0", s, contacts=groups)
    dk = np.linalg.norm(kept.vertices[pairs[:, 0]] - kept.vertices[pairs[:, 1]], axis=1)
    assert np.mean(dk <= t) >= 0.95
    for g in groups:
        if set(g.parts) == {"p0", "p3"}:
            g.keep = False
    free = core.transfer_pose(src, posed, tgt, polys, parts, "p0", s, contacts=groups)
    df = np.linalg.norm(free.vertices[pairs[:, 0]] - free.vertices[pairs[:, 1]], axis=1)
    # without attraction the arm keeps the pose: its tip floats above the thin trunk
    assert np.median(df) > 0.02
    assert free.energies["attraction"][-1] == 0.0


def test_fast_reaches_the_paper_energy():
    src, posed, tgt, polys, parts = u_tube(0.04, 0.07)
    s = core.Settings(use_ground=False)
    fast = core.transfer_pose(src, posed, tgt, polys, parts, "p0", s)
    paper = core.transfer_pose(src, posed, tgt, polys, parts, "p0",
                               core.Settings(minimizer="paper", use_ground=False, max_iterations=300))
    assert paper.minimizer == "paper" and paper.iterations > fast.iterations
    assert fast.energies["total"][-1] <= paper.energies["total"][-1] * 1.0001
    # both lowered the energy a lot from the posed source
    for r in (fast, paper):
        assert r.energies["total"][-1] < 0.5 * r.energies["total"][0]


def test_local_contact_step_closes_a_gap_locally_without_penetration():
    from bl_ext.user_default.contact_shape_transfer.core import minimize_fast
    from bl_ext.user_default.contact_shape_transfer.core.contacts import kept_pairs
    from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel
    from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts

    src, posed, tgt, polys, parts = _touching_case()
    t = 0.02
    s = core.Settings(contact_threshold=t, use_ground=False)
    lay = core.part_layout(polys, parts, "p0")
    groups = core.detect_contacts(src, posed, polys, parts, "p0", s)
    pairs, ground = kept_pairs(groups, len(src))
    model = EnergyModel(lay, polys, tgt, s, pairs, ground, t)
    # the thin target posed with the source's joint angles: the tip floats above the trunk
    V0 = posed_by_parts(lay, src, posed, tgt)
    d0 = model.pair_distances(V0)
    assert np.mean(d0 <= t) < 0.5
    V, pen = minimize_fast.local_contact_solve(model, V0, s)
    d = model.pair_distances(V)
    assert np.mean(d <= t) >= 0.95
    assert (pen.depth.max() if len(pen.depth) else 0.0) <= 0.002
    assert max_depth_between(V, polys, parts, "p3", "p0") <= 0.002
    # local: vertices far from every pair barely move (only the volume correction,
    # which offsets whole parts along their normals)
    moved = np.linalg.norm(V - V0, axis=1)
    P = V0[np.unique(pairs)]
    far = np.min(np.linalg.norm(V0[:, None, :] - P[None, :, :], axis=2), axis=1) > 0.25
    assert far.sum() > 100 and moved[far].max() < 0.1 * moved.max()


def test_local_contact_step_leaves_pairs_beyond_its_reach():
    """Flesh gives a little, not a limb's length: pairs the rigid phase left farther apart
    than threshold + local_reach are not pulled (they stay as the rigid phase left them)."""
    from bl_ext.user_default.contact_shape_transfer.core import minimize_fast
    from bl_ext.user_default.contact_shape_transfer.core.contacts import kept_pairs
    from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel
    from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts

    src, posed, tgt, polys, parts = _touching_case()
    t = 0.02
    lay = core.part_layout(polys, parts, "p0")
    for reach in (0.0, core.Settings().local_reach):
        s = core.Settings(contact_threshold=t, use_ground=False, local_reach=reach)
        groups = core.detect_contacts(src, posed, polys, parts, "p0", s)
        pairs, ground = kept_pairs(groups, len(src))
        model = EnergyModel(lay, polys, tgt, s, pairs, ground, t)
        V0 = posed_by_parts(lay, src, posed, tgt)
        d0 = model.pair_distances(V0)
        assert np.mean(d0 <= t) < 0.5 and d0.max() < t + core.Settings().local_reach
        V, _ = minimize_fast.local_contact_solve(model, V0, s)
        if reach == 0.0:
            assert np.array_equal(V, V0)   # every pair is beyond reach: nothing is pulled
        else:
            assert np.mean(model.pair_distances(V) <= t) >= 0.95


def test_blended_volume_correction_is_smooth_across_seams():
    from bl_ext.user_default.contact_shape_transfer.core.mesh import unique_edges
    from bl_ext.user_default.contact_shape_transfer.core.volume import part_volumes, volume_correction
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import blend_weights

    rest, polys, parts = tube.tube((0.3, 0.3, 0.3), radius=0.05, ring_vertices=16, rings_per_part=8)
    lay = core.part_layout(polys, parts, "p0")
    target = part_volumes(lay, rest) * np.array([1.0, 1.15, 1.0])   # the middle part must grow
    W = blend_weights(lay, polys)
    edges = unique_edges(polys)
    jumps = {}
    for name, weights in (("per part", None), ("blended", W)):
        X = rest.copy()
        for _ in range(4):
            X = X + volume_correction(lay, X, target, lay.triangles, weights=weights)
        assert np.abs(part_volumes(lay, X) / target - 1).max() < 0.002, name
        ax = int(np.argmax(np.ptp(rest, axis=0)))   # the tube's axis
        c = rest.mean(axis=0)
        r = np.linalg.norm(np.delete(X - c, ax, axis=1), axis=1)   # radius about it
        side = np.linalg.norm(np.delete(rest - c, ax, axis=1), axis=1) > 0.04   # not the end caps
        e = edges[side[edges[:, 0]] & side[edges[:, 1]]]
        jumps[name] = np.abs(r[e[:, 0]] - r[e[:, 1]]).max()
    # per part, the radius steps by ~3.5 mm across each seam; blended, it ramps
    assert jumps["per part"] > 0.003
    assert jumps["blended"] < 0.5 * jumps["per part"]   # measured 1.6 vs 4.1 mm


def test_volume_correction_leaves_held_vertices_and_still_sets_each_volume():
    # the local contact step resets volumes around contacts: the vertices a contact holds
    # stay put and the rest of each part carries its change (the flesh a contact displaces
    # bulges elsewhere); a part held everywhere does not blow up its neighbours
    from bl_ext.user_default.contact_shape_transfer.core.volume import part_volumes, volume_correction
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import blend_weights

    rest, polys, parts = tube.tube((0.3, 0.3, 0.3), radius=0.05, ring_vertices=16, rings_per_part=8)
    lay = core.part_layout(polys, parts, "p0")
    target = part_volumes(lay, rest) * np.array([1.0, 1.1, 1.0])
    W = blend_weights(lay, polys)
    mid = lay.members[lay.index("p1")]
    held = np.zeros(len(rest), dtype=bool)
    held[mid[: len(mid) // 3]] = True     # a third of the middle part is pressed by a contact
    for weights in (None, W):
        X = rest.copy()
        for _ in range(4):
            X = X + volume_correction(lay, X, target, lay.triangles, weights=weights, fixed=held)
        assert np.array_equal(X[held], rest[held])
        assert np.abs(part_volumes(lay, X) / target - 1).max() < 0.003
        free_mid = np.setdiff1d(mid, np.flatnonzero(held))
        assert np.linalg.norm(X[free_mid] - rest[free_mid], axis=1).max() > 0.002   # moved instead
    everything = np.zeros(len(rest), dtype=bool)
    everything[mid] = True
    d = volume_correction(lay, rest, target, lay.triangles, weights=W, fixed=everything)
    assert np.all(np.isfinite(d)) and np.abs(d).max() < 0.05 and not d[mid].any()


def test_heal_seams_smooths_a_turned_joint_and_nothing_else():
    from bl_ext.user_default.contact_shape_transfer.core import minimize_fast
    from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel

    rest, polys, parts = tube.tube((0.3, 0.3, 0.3), radius=0.05, ring_vertices=16, rings_per_part=8)
    lay = core.part_layout(polys, parts, "p0")
    s = core.Settings(use_ground=False)
    model = EnergyModel(lay, polys, rest, s, np.zeros((0, 2), int), np.zeros(0, int), 0.02)
    # the last part turned rigidly by 25 degrees about its joint: a kink at that seam only
    rv = np.zeros((3, 3))
    rv[2] = np.radians([0.0, 25.0, 0.0])
    V = rigid.apply(lay, rest, rv, np.zeros(3), core.joints(lay, rest))
    H = minimize_fast.heal_seams(model, rest, V, s)
    assert model.shape.energy(H) < 0.5 * model.shape.energy(V)
    moved = np.linalg.norm(H - V, axis=1)
    ax = int(np.argmax(np.ptp(rest, axis=0)))
    far = np.abs(rest[:, ax] - rest[:, ax].min() - 0.3) < 0.1   # around the untouched first seam
    assert moved[far].max() < 1e-9
    # nothing turned: nothing to heal
    assert minimize_fast.heal_seams(model, rest, rest, s) is rest


@pytest.mark.parametrize("minimizer", ["fast", "paper"])
def test_progress_reports_each_iteration_and_cancels_without_a_result(minimizer):
    src, posed, tgt, polys, parts = u_tube(0.04, 0.09)
    settings = core.Settings(minimizer=minimizer, max_iterations=4, tolerance=0.0)
    plain = core.transfer_pose(src, posed, tgt, polys, parts, "p0", settings)
    seen = []
    watched = core.transfer_pose(src, posed, tgt, polys, parts, "p0", settings,
                                 progress=lambda k, n: seen.append((k, n)) and False)
    assert seen == [(k, 4) for k in range(1, plain.iterations + 1)]
    assert np.array_equal(watched.vertices, plain.vertices)  # watching changes nothing
    calls = []
    with pytest.raises(core.errors.Cancelled):
        core.transfer_pose(src, posed, tgt, polys, parts, "p0", settings,
                           progress=lambda k, n: calls.append(k) or k >= 2)
    assert calls == [1, 2]  # stopped before iteration 2 ran
    assert core.Cancelled is core.errors.Cancelled  # one class for the whole core


def test_rigid_steps_leave_flexion_crease_overlaps_to_the_local_step():
    # belly flesh inside a thigh near the hips (both border the hips) is a crease overlap: the
    # rigid steps do not turn the leg out of it; a hand inside the belly is not, nor is belly
    # flesh inside the thigh far from the hips
    from types import SimpleNamespace

    from bl_ext.user_default.contact_shape_transfer.core import body_data as bd, minimize_fast, parts
    from bl_ext.user_default.contact_shape_transfer.core.collision import Penetrations

    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    V = bd.load_body("fat_male").rest
    model = SimpleNamespace(layout=lay, collision=CollisionModel(lay))
    belly, thigh, hips, hand = (lay.index(n) for n in ("belly", "thigh.L", "hips", "hand.L"))
    seams = parts.seam_joints(V, parts.seam_vertices(lay))

    def nearest_to(part, point):
        m = lay.members[part]
        return int(m[np.argmin(np.linalg.norm(V[m] - point, axis=1))])

    (jb, _), (jt, _) = seams[(belly, hips)], seams[(thigh, hips)]
    near_belly, near_thigh = nearest_to(belly, jb), nearest_to(thigh, jt)
    far_thigh = lay.members[thigh][np.argmin(V[lay.members[thigh], 2])]   # at the knee
    a_hand = lay.members[hand][0]
    pen = Penetrations(vertex=np.array([near_belly, near_belly, a_hand]),
                       part=np.array([thigh, thigh, belly]),
                       nearest=V[[near_thigh, far_thigh, near_belly]],
                       depth=np.array([0.05, 0.05, 0.03]))
    kept = minimize_fast.rigid_penetrations(model, V, pen)
    assert kept.vertex.tolist() == [near_belly, a_hand]
    assert kept.part.tolist() == [thigh, belly]
    assert np.allclose(kept.nearest, V[[far_thigh, near_belly]])


def test_the_local_contact_step_heals_the_turned_seams_in_its_first_round():
    """The seams the rigid steps turned are healed by the local contact step's first round
    (one local solve over both regions, issue 16), not by a solve, a volume correction and
    an inside query of their own; with nothing to push or pull they are healed alone."""
    from bl_ext.user_default.contact_shape_transfer.core import minimize_fast
    from bl_ext.user_default.contact_shape_transfer.core.contacts import kept_pairs
    from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel
    from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts

    src, posed, tgt, polys, parts = _touching_case()
    t = 0.02
    s = core.Settings(contact_threshold=t, use_ground=False)
    lay = core.part_layout(polys, parts, "p0")
    groups = core.detect_contacts(src, posed, polys, parts, "p0", s)
    pairs, ground = kept_pairs(groups, len(src))
    model = EnergyModel(lay, polys, tgt, s, pairs, ground, t)
    V0 = posed_by_parts(lay, src, posed, tgt)
    # the arm's first link alone turned by 12 degrees about its joint: a kink at both of its
    # seams, away from the contact (the tip stays where it was)
    c = core.joints(lay, V0)[1]
    R = tube.rotation_matrix([0.0, 1.0, 0.0], np.radians(12.0))
    V1 = V0.copy()
    m = lay.members[1]
    V1[m] = (V0[m] - c) @ R.T + c
    heal = minimize_fast.seam_region(model, V0, V1, s)
    assert heal is not None
    solves = []
    solve_local = model.shape.solve_local
    model.shape.solve_local = lambda *a, **k: solves.append(1) or solve_local(*a, **k)
    V, pen = minimize_fast.local_contact_solve(model, V1, s, heal=heal)
    rounds = len(solves)
    assert np.mean(model.pair_distances(V) <= t) >= 0.95
    assert (pen.depth.max() if len(pen.depth) else 0.0) <= 0.002
    # the seam region moved (healed) in the same solves as the contacts
    assert model.shape.energy(V) < 0.5 * model.shape.energy(V1)
    solves.clear()
    model.shape.solve_local = solve_local
    alone = minimize_fast.heal_seams(model, V0, V1, s)
    model.shape.solve_local = lambda *a, **k: solves.append(1) or solve_local(*a, **k)
    minimize_fast.local_contact_solve(model, alone, s)
    assert rounds <= len(solves)               # healing first took a solve more, or as many
    # nothing to push or pull (no pairs): the seams are healed alone, as heal_seams does
    model.pairs = np.zeros((0, 2), dtype=np.int64)
    model.shape.solve_local = solve_local
    W, _ = minimize_fast.local_contact_solve(model, V1, s, pen=model.collision.penetrations(V1), heal=heal)
    ref = minimize_fast._set_volumes(model, minimize_fast.heal_seams(model, V0, V1, s), s)
    assert np.array_equal(W, ref)
