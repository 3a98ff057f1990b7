# SPDX-License-Identifier: GPL-3.0-or-later
"""The fast minimizer's rigid steps: a trust region by damping, and no step that carries a
part through another (issue 12; docs/solver.md, "Continuity under tiny perturbations")."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import minimize_fast, rigid, tube
from bl_ext.user_default.contact_shape_transfer.core.energy import EnergyModel


def part_angles(delta):
    return np.linalg.norm(delta[:-3].reshape(-1, 3), axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_damped_step_is_the_least_damped_one_within_the_trust_region(seed):
    rng = np.random.default_rng(seed)
    n = 3 * 4 + 3
    J = rng.normal(size=(40, n)) * np.r_[np.full(n - 1, 1.0), 1e-4]   # a direction the rows barely see
    A = rng.normal(size=(n, n))
    M = 1e-4 * (A @ A.T + n * np.eye(n))
    H, g = J.T @ J, J.T @ rng.normal(size=40)
    lam, bound = 0.05, 0.25
    d, lam2 = minimize_fast._damped_step(H, M, g, lam, bound)
    assert lam2 >= lam
    assert np.allclose(d, -np.linalg.solve(H + lam2 * M + 1e-12 * np.eye(n), g), rtol=1e-8, atol=1e-12)
    assert part_angles(d).max() <= bound * (1 + 1e-9)
    if lam2 > lam:
        # the trust region is active: the step fills it, and less damping leaves it
        assert part_angles(d).max() > 0.999 * bound
        less = -np.linalg.solve(H + 0.99 * lam2 * M + 1e-12 * np.eye(n), g)
        assert part_angles(less).max() > bound
    # a short enough step is the damped Gauss-Newton step itself
    d3, lam3 = minimize_fast._damped_step(H, M, g * 1e-6, lam, bound)
    assert lam3 == lam and np.allclose(d3, -np.linalg.solve(H + lam * M + 1e-12 * np.eye(n), g * 1e-6))


def test_a_one_sided_push_step_reaches_the_deepest_row():
    # one part pushed straight up out of a surface: rows r_i - t_z (depths 1..8 mm), the
    # plain step lifts it by their mean, the one-sided one until none is left inside
    depth = np.linspace(0.001, 0.008, 8)
    n = 3 + 3
    J = np.zeros((len(depth), n))
    J[:, -1] = -1.0
    M = 1e-6 * np.eye(n)
    H, g = J.T @ J, J.T @ depth
    plain, _ = minimize_fast._damped_step(H, M, g, 1.0, 0.25)
    assert plain[-1] == pytest.approx(depth.mean(), rel=1e-4)
    Li = minimize_fast._metric_inverse(M)
    d, lam = minimize_fast._push_step(J, depth, np.ones(len(depth), dtype=bool), H, g, M, 1.0, 0.25, Li)
    assert lam == 1.0 and d[-1] == pytest.approx(depth.max(), rel=1e-4)
    # rows that are not push rows stay equations: with a pin row at t_z = 0 the step is the
    # minimiser of sum over the rows still inside (d_i - t)^2 + t^2 (6, 7, 8 mm -> 5.25 mm)
    Jp = np.vstack([J, -J[:1]])
    rp = np.r_[depth, 0.0]
    hinge = np.r_[np.ones(len(depth), dtype=bool), False]
    d, _ = minimize_fast._push_step(Jp, rp, hinge, Jp.T @ Jp, Jp.T @ rp, M, 1.0, 0.25, Li)
    inside = depth > d[-1]
    assert d[-1] == pytest.approx(depth[inside].sum() / (inside.sum() + 1), rel=1e-4)
    assert d[-1] == pytest.approx(0.00525, rel=1e-3)


@pytest.fixture(scope="module")
def u_tube():
    # arms p0 and p2 parallel along x, axes 0.15 m apart, 6 cm thick (as in test_core_unmet)
    src, polys, parts = tube.tube((0.3, 0.15, 0.3), radius=0.03, ring_vertices=20, rings_per_part=8)
    src = src + [0.0, 0.0, 1.0]
    lay = core.part_layout(polys, parts, "p0")
    rv = np.zeros((3, 3))
    rv[1] = rv[2] = [0, 0, np.pi / 2]
    posed = rigid.apply(lay, src, rv, np.zeros(3), core.joints(lay, src))
    s = core.Settings(contact_threshold=0.01, use_ground=False)
    model = EnergyModel(lay, polys, src, s, np.zeros((0, 2), np.int64), np.zeros(0, np.int64), 0.01)
    return model, posed


def trial(model, V, angle):
    """p2 (the far arm) turned about its joint towards p0 by ``angle``: (verdict, V after,
    penetrations after)."""
    lay, cm = model.layout, model.collision
    p = lay.n_parts
    c = core.joints(lay, V)
    delta = np.zeros(3 * p + 3)
    delta[3 * 2 + 2] = angle
    I, z = np.tile(np.eye(3), (p, 1, 1)), np.zeros((p, 3))
    snap = cm.snapshot(V)
    pen = cm.penetrations(V, snap=snap, transforms=(I, z))
    R, o = rigid.part_transforms(lay, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
    Vn = rigid.apply(lay, V, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
    pn = cm.penetrations(Vn, snap=snap, transforms=(R, o))
    return minimize_fast.passes_through(model, snap, V, Vn, delta, c, I, z, pen, pn), Vn, pn


def test_a_step_that_swings_an_arm_through_the_other_is_refused(u_tube):
    model, V = u_tube
    lay = model.layout
    p2 = lay.members[2]
    refused, Vn, pn = trial(model, V, 0.8)     # the tip travels ~20 cm, through the 6 cm arm
    # some of the far arm's vertices went all the way through p0 (radius 3 cm about y = 0)
    through = (V[p2, 1] > 0.03) & (Vn[p2, 1] < -0.03) & (Vn[p2, 0] > 0.0) & (Vn[p2, 0] < 0.3)
    assert through.any()
    assert refused


@pytest.mark.parametrize("angle", [0.2, 0.45])
def test_a_step_that_stops_short_of_the_middle_is_not(u_tube, angle):
    model, V = u_tube
    refused, Vn, pn = trial(model, V, angle)
    inside = pn.vertex[pn.part == 0]
    if angle == 0.2:
        assert not len(inside)                 # clear of the other arm
    else:
        # inside the other arm, but less than half its thickness: the repulsion pushes back
        assert len(inside) and 0.005 < pn.depth[pn.part == 0].max() < 0.03
    assert not refused


def test_a_trial_refused_by_its_other_rows_is_refused_without_its_inside_query(monkeypatch):
    """A rigid trial whose rows other than the penetrations' (pairs, ground, pins) already
    refuse it is refused without an inside query (issue #16, docs/mocap.md "Session 13"):
    the same frames bit for bit as with every trial queried, and fewer trial queries. Two
    warm walk frames onto the fat female, unfiltered."""
    from bl_ext.user_default.contact_shape_transfer.core import animation, body_data, collision

    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_female")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[:3]
    real = collision.CollisionModel.penetrations
    trials = [0]

    def counting(self, V, *args, **kwargs):
        if kwargs.get("transforms") is not None:
            trials[0] += 1
        return real(self, V, *args, **kwargs)

    monkeypatch.setattr(collision.CollisionModel, "penetrations", counting)

    def bake():
        trials[0] = 0
        res = animation.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root,
                                           filter_strength=0.0)
        return np.asarray(res.frames), trials[0]

    fast, n_fast = bake()
    monkeypatch.setattr(minimize_fast, "_refused_without_penetrations", lambda *args: False)
    every, n_every = bake()
    assert np.array_equal(fast, every)
    assert n_fast < n_every, (n_fast, n_every)
