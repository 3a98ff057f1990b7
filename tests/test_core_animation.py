# SPDX-License-Identifier: GPL-3.0-or-later
"""Animation transfer: warm starts, planted feet, the temporal filter, cancel, contact frames."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import animation, body_data, metrics, rigid, tube
from bl_ext.user_default.contact_shape_transfer.core.temporal_filter import lowpass, smooth_corrections


# --- hand-made sequences ------------------------------------------------------------------

def bending_u(frames=7, lift=1.0):
    """A three-part tube (p0-p1-p2) whose joints bend from straight to a U and back,
    over ``frames`` frames; returns rest, frames (f, n, 3), polygons, parts, bend angles."""
    rest, polys, parts = tube.tube((0.3, 0.06, 0.3), radius=0.04, ring_vertices=16, rings_per_part=6)
    rest = rest + [0.0, 0.0, lift]
    lay = core.part_layout(polys, parts, "p0")
    bends = np.pi / 2 * np.sin(np.linspace(0.0, np.pi, frames))
    out = []
    for b in bends:
        rv = np.zeros((3, 3))
        rv[1] = rv[2] = [0, 0, b]
        out.append(rigid.apply(lay, rest, rv, np.zeros(3), core.joints(lay, rest)))
    return rest, np.stack(out), polys, parts, bends


def test_contact_groups_carry_the_frames_where_they_occur():
    rest, F, polys, parts, _ = bending_u(frames=9)
    # the tube also sinks towards the ground and rises again
    heights = np.array([0.3, 0.2, 0.1, 0.05, 0.045, 0.05, 0.1, 0.2, 0.3])
    F = F - [0, 0, 1.0] + heights[:, None, None]
    t = 0.025    # the arms come within 20-22 mm on frames 3-5 only
    s = core.Settings(contact_threshold=t)
    groups = animation.detect_animation_contacts(rest, F, polys, parts, "p0", s)
    lay = core.part_layout(polys, parts, "p0")
    a, b = lay.members[0], lay.members[2]
    # brute force: frames where some p0 vertex is within t of some p2 vertex
    close = [bool((np.linalg.norm(V[a][:, None] - V[b][None], axis=2) <= t).any()) for V in F]
    expect = np.flatnonzero(close)
    assert expect.tolist() == [3, 4, 5]
    arm = [g for g in groups if set(g.parts) == {"p0", "p2"}]
    assert len(arm) == 1 and arm[0].pose_driven and arm[0].keep
    assert arm[0].frames.tolist() == expect.tolist()
    assert arm[0].ranges() == [(int(expect[0]), int(expect[-1]))]
    for f in range(len(F)):
        pr = arm[0].pairs_at(f)
        assert (len(pr) > 0) == (f in expect)
        if len(pr):
            assert np.all(np.linalg.norm(F[f][pr[:, 0]] - F[f][pr[:, 1]], axis=1) <= t)
    # ground contacts: frames whose lowest vertex is within t of z = 0
    ground = [g for g in groups if g.is_ground]
    gframes = sorted({int(f) for g in ground for f in g.frames})
    assert gframes == np.flatnonzero(F[:, :, 2].min(axis=1) <= t).tolist() == [3, 4, 5]
    # dropping a group drops it on every frame
    for g in arm:
        g.keep = False
    for f in range(len(F)):
        pairs, _ = animation._frame_contacts(groups, f, lay.n_vertices)
        assert len(pairs) == 0


def test_cancel_returns_the_frames_done_marked_partial():
    rest, F, polys, parts, _ = bending_u(frames=5)
    target, _, _ = tube.tube((0.3, 0.06, 0.3), radius=0.045, ring_vertices=16, rings_per_part=6)
    target = target + [0.0, 0.0, 1.0]
    s = core.Settings(use_ground=False, max_iterations=3)
    seen = []

    def stop_after_second(i, n):
        seen.append((i, n))
        return i == 1

    res = core.animation.transfer_animation(rest, F, target, polys, parts, "p0", s, progress=stop_after_second,
                                            filter_strength=0.0)
    assert seen == [(0, 5), (1, 5)]
    assert res.partial and res.frames_done == 2 and res.frame_count == 5
    assert res.frames.shape == (2, len(rest), 3) and len(res.seconds) == len(res.energies) == 2

    def raise_at_third(i, n):
        if i == 2:
            raise animation.Cancelled()

    res2 = core.animation.transfer_animation(rest, F, target, polys, parts, "p0", s, progress=raise_at_third,
                                             filter_strength=0.0)
    assert res2.partial and res2.frames_done == 3
    # the frames done are the real solutions (the same as in the run cancelled earlier)
    assert np.allclose(res2.frames[:2], res.frames, atol=1e-9)
    full = core.animation.transfer_animation(rest, F, target, polys, parts, "p0", s, filter_strength=0.5)
    assert not full.partial and full.frames_done == 5 and full.frames.shape[0] == 5
    # the filter ran as a post-pass over the solved frames
    assert full.unfiltered is not None and np.allclose(full.unfiltered[:3], res2.frames, atol=1e-9)
    assert not np.allclose(full.frames, full.unfiltered)


# --- the filter ---------------------------------------------------------------------------

def noisy_sequence(f=60, n=40, noise=0.002, seed=1):
    rng = np.random.default_rng(seed)
    t = np.arange(f)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, (1, n, 3))
    clean = 0.1 * np.sin(2 * np.pi * t / 40.0 + phase) + 0.01 * t * np.array([1.0, 0.0, 0.0])
    return clean, clean + rng.normal(0.0, noise, clean.shape)


def test_filter_at_zero_is_identity_and_positive_reduces_jitter():
    clean, noisy = noisy_sequence()
    assert np.array_equal(lowpass(noisy, 0.0), noisy)
    assert np.array_equal(smooth_corrections(clean, noisy, 0.0), noisy)
    out = lowpass(noisy, 0.9)
    assert metrics.jitter(noisy) > 2.5 * metrics.jitter(clean)
    assert metrics.jitter(out) < 1.3 * metrics.jitter(clean)
    # zero phase: it removes the noise without lagging the motion
    assert np.abs(out - clean).mean() < 0.6 * np.abs(noisy - clean).mean()
    lag = [np.abs(np.roll(out, k, axis=0)[5:-5] - clean[5:-5]).mean() for k in (-1, 0, 1)]
    assert np.argmin(lag) == 1
    # filtering the correction keeps the source's own motion; held vertices stay put
    hold = np.zeros(noisy.shape[:2], dtype=bool)
    hold[:, :5] = True
    sm = smooth_corrections(clean, noisy, 0.9, hold=hold)
    assert np.allclose(sm[:, :5], noisy[:, :5], rtol=0, atol=1e-12)
    assert metrics.jitter(sm[:, 5:]) < 1.3 * metrics.jitter(clean[:, 5:])
    with pytest.raises(core.TransferError):
        lowpass(noisy, 1.5)


# --- real bodies: a few walk frames, average male -> fat male ------------------------------

@pytest.fixture(scope="module")
def walk_frames():
    topo = body_data.load_topology()
    src = body_data.load_body("average_male")
    tgt = body_data.load_body("fat_male")
    # frames 4-8: the left foot lands while the right one stands
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[4:9]
    warm = animation.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root)
    cold = animation.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root,
                                        warm_start=False)
    return topo, P, warm, cold


def test_warm_start_needs_fewer_iterations_than_cold(walk_frames):
    topo, P, warm, cold = walk_frames
    assert cold.iterations[1:].min() > warm.iterations[1:].max()
    for t in range(1, len(P)):
        ew, ec = warm.energies[t]["total"], cold.energies[t]["total"]
        # the warm start is closer to a solution than the cold one, although its total also
        # holds the animation terms (pins, clearance) that the cold frames do not have.
        # (Once the cold start carried the source's joint offsets, it came within 2-5x of
        # the warm one; the totals after iterations are not comparable: the clearance term
        # lifts a swinging foot at some cost in shape energy, which the cold frames skip.)
        assert ew[0] < ec[0]


def test_a_warm_frame_does_not_end_far_worse_than_it_started():
    # The fast minimizer returns its lowest-energy state, the start included: on walk
    # frame 1 (average male -> fat male) one warm iteration's rigid steps took Eq. 1 from
    # 2.8e-4 to 7.2e-4, and that was returned. The start is now a candidate; what follows
    # it (push-outs of its shallow penetrations, the local contact step) may add a little.
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("fat_male")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[:2]
    res = animation.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root,
                                       filter_strength=0.0)
    E = res.energies[1]["total"]
    assert E[-1] <= 1.5 * E[0], E


def test_planted_feet_do_not_slide(walk_frames):
    topo, P, warm, cold = walk_frames
    for t in range(1, len(P)):
        pv = warm.pinned[t]
        if not len(pv):
            continue
        # pinned vertices moved (horizontally) as the source's do, within twice the
        # 0.5 mm tolerance (a penalty lands a little outside it)
        moved = (warm.frames[t][pv] - warm.frames[t - 1][pv])[:, :2]
        src_moved = (P[t][pv] - P[t - 1][pv])[:, :2]
        assert np.linalg.norm(moved - src_moved, axis=1).max() <= 0.001
    assert sum(len(p) for p in warm.pinned) > 100
    sk = warm.sequence_metrics()["foot_skating_mm_per_frame"]
    assert sk is not None and sk <= 2.0
    for m in warm.metrics:
        assert m["ground_depth_mm"] <= 2.0
        assert m["skating_max_mm"] is None or m["skating_max_mm"] <= 4.0


def test_filtered_run_keeps_part_volumes():
    """Planted vertices hold their place while the filter moves their neighbours; at the
    run's stance handover (frame 4) that once changed foot.L's volume by 6 %."""
    topo = body_data.load_topology()
    src = body_data.load_body("average_male")
    tgt = body_data.load_body("child")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "run"))[:7]
    r = core.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root)
    assert r.unfiltered is not None  # the filter ran
    layout = core.part_layout(topo.polygons, topo.parts, topo.root)
    target = core.part_volumes(layout, tgt.rest)
    worst = max(np.abs(core.part_volumes(layout, frame) / target - 1).max() for frame in r.frames)
    assert worst < 0.01, worst
    assert r.sequence_metrics()["foot_skating_mm_per_frame"] < 2.0


# --- the start and the root travel on real bodies --------------------------------------------

def test_parts_start_keeps_the_sources_joint_offsets_on_a_run_frame():
    """A skinned source's parent and child part fits disagree at the joint (a bent knee
    by 1-3 cm); the start carries that offset, so limbs stay where the source put them.
    Chaining the parts exactly at the joints gave 12.6 mm mean error here (3.8 mm now)."""
    from bl_ext.user_default.contact_shape_transfer.core.initial import posed_by_parts
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import blend_weights

    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("muscular_male")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "run"))[:8:3]
    gt = body_data.ground_truth(topo, "average_male", "muscular_male", "run")[:8:3]
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    W = blend_weights(lay, topo.polygons)
    errs = [metrics.pve(posed_by_parts(lay, src.rest, P[f], tgt.rest, 0.0, W), gt[f]) for f in range(len(P))]
    assert max(errs) < 6.0, errs
    # the offsets do it, not the seam blending (which only closes the seams)
    unblended = [metrics.pve(posed_by_parts(lay, src.rest, P[f], tgt.rest, 0.0), gt[f]) for f in range(len(P))]
    assert max(unblended) < 6.0, unblended


def test_root_travel_is_scaled_to_the_targets_hip_height():
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("child")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "run"))[:7]
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    root = lay.members[lay.root]

    def hip(X):
        return X[root, 2].mean() - X[:, 2].min()

    k = hip(tgt.rest) / hip(src.rest)
    assert 0.5 < k < 0.8
    args = (src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root)
    opts = dict(filter_strength=0.0, warm_iterations=1)
    scaled = animation.transfer_animation(*args, **opts)
    kept = animation.transfer_animation(*args, scale_root_motion=False, **opts)
    src_travel = P[-1][root, :2].mean(axis=0) - P[0][root, :2].mean(axis=0)
    assert np.linalg.norm(src_travel) > 0.15   # a run covers ground
    for res, factor in ((scaled, k), (kept, 1.0)):
        F = np.asarray(res.frames)
        travel = F[-1][root, :2].mean(axis=0) - F[0][root, :2].mean(axis=0)
        assert np.linalg.norm(travel - factor * src_travel) < 0.1 * np.linalg.norm(src_travel), (travel, src_travel)
    # a later chunk measured from the first chunk's origin lands where the single run does
    origin = P[0][root].mean(axis=0)
    tail = animation.transfer_animation(src.rest, P[3:], tgt.rest, topo.polygons, topo.parts, topo.root,
                                        root_origin=origin, **opts)
    c_single = np.asarray(scaled.frames)[3][root, :2].mean(axis=0)
    c_tail = np.asarray(tail.frames)[0][root, :2].mean(axis=0)
    assert np.linalg.norm(c_single - c_tail) < 0.02
    with pytest.raises(core.TransferError, match="root_origin"):
        animation.transfer_animation(*args, root_origin=(0.0, np.nan, 0.0), **opts)


def test_contact_detection_over_frames_reports_progress_and_cancels():
    rest, F, polys, parts, _ = bending_u(frames=5)
    s = core.Settings(contact_threshold=0.025)
    seen = []
    groups = core.detect_animation_contacts(rest, F, polys, parts, "p0", s,
                                            progress=lambda i, n: seen.append((i, n)) and False)
    assert seen == [(i, 5) for i in range(5)]
    plain = core.detect_animation_contacts(rest, F, polys, parts, "p0", s)
    assert groups and [(g.parts, g.pairs.tolist()) for g in groups] == [(g.parts, g.pairs.tolist()) for g in plain]
    calls = []
    with pytest.raises(core.Cancelled):
        core.detect_animation_contacts(rest, F, polys, parts, "p0", s,
                                       progress=lambda i, n: calls.append(i) or i >= 1)
    assert calls == [0, 1]


# --- the warm start's carried correction ---------------------------------------------------

def _walker(angle_deg=6.0):
    """The average male's rest as a frame's cold start, a 'result' of it tilted by
    ``angle_deg`` about x (pitch) through its hips and lowered 1 cm, and the topology."""
    from scipy.spatial.transform import Rotation

    topo = body_data.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    cold = body_data.load_body("average_male").rest
    hips = cold[lay.members[lay.root]].mean(axis=0)
    tilt = Rotation.from_euler("x", angle_deg, degrees=True).as_matrix()
    result = (cold - hips) @ tilt.T + hips - [0.0, 0.0, 0.01]
    return topo, lay, cold, result


def test_the_warm_start_carries_a_correction_along_the_frames_travel():
    """A cold start that only walked on (31 mm along -y: the CMU walk's stride per frame at
    30 fps) gets the previous result moved by exactly that travel. Carrying the fitted part
    alignments x -> R x + b themselves turned the travel by the correction's rotation: a
    6 degree hips tilt lowered the start by 3 mm a frame, and onto the fat female the walk
    sank 33 cm over the clip (14.9 mm deep, jitter 2.1x the source's)."""
    from bl_ext.user_default.contact_shape_transfer.core.mesh import frame_anchors
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import WarmStart

    topo, lay, cold, result = _walker()
    start = WarmStart(lay, topo.polygons, lay.triangles, frame_anchors(lay.n_vertices, topo.polygons))
    travel = np.array([0.0, -0.031, 0.0])
    V = start(cold, result, cold + travel, relax=0.0)
    assert np.abs(V - (result + travel)).max() < 1e-9
    # ... and a long walk too (a 4 m clip), not only a step
    V = start(cold, result, cold + 130 * travel, relax=0.0)
    assert np.abs(V - (result + 130 * travel)).max() < 1e-9


def test_the_warm_start_relaxes_the_height_but_not_the_travel():
    """relax gives that share of the carried correction back to the cold start each frame:
    the articulation and the root's height (nothing else pulls a body that sank back up),
    not the root's travel over the ground (the target's own stride)."""
    from bl_ext.user_default.contact_shape_transfer.core.mesh import frame_anchors
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import WarmStart

    topo, lay, cold, _ = _walker()
    start = WarmStart(lay, topo.polygons, lay.triangles, frame_anchors(lay.n_vertices, topo.polygons))
    offset = np.array([0.02, -0.05, -0.04])     # the result stands 4 cm lower, 5 cm behind
    root = lay.members[lay.root]
    V = start(cold, cold + offset, cold, relax=0.1)
    moved = V[root].mean(axis=0) - cold[root].mean(axis=0)
    assert np.allclose(moved[:2], offset[:2], atol=1e-9)
    assert np.isclose(moved[2], 0.9 * offset[2], atol=1e-9)


def test_a_shorter_heavy_target_starts_each_frame_with_its_feet_planted():
    """The cold start follows the source's root travel scaled to the target's legs, so its
    planted foot slides by (1 - scale) x that travel; the warm start moves each pinned part
    onto its pins. Without that, once the carried correction fit so well that one warm
    iteration could not lower its energy, the start was returned with the feet 1.8-2.2 mm
    off their pins: the walk onto the obese female skated 1.59 mm/frame (0.31 before the
    warm start's carry was fixed, 0.24 with both)."""
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body("obese_female")
    P = body_data.skin(topo, src, body_data.load_pose("average_male", "walk"))[:6]
    res = animation.transfer_animation(src.rest, P, tgt.rest, topo.polygons, topo.parts, topo.root)
    assert sum(len(p) for p in res.pinned) > 300
    for t in range(1, len(P)):
        pv = res.pinned[t]
        moved = (res.frames[t][pv] - res.frames[t - 1][pv])[:, :2]
        assert np.linalg.norm(moved - (P[t][pv] - P[t - 1][pv])[:, :2], axis=1).mean() <= 0.0005, t
    assert res.sequence_metrics()["foot_skating_mm_per_frame"] <= 0.6


def test_part_alignments_recover_each_parts_own_rigid_motion():
    """The per-part alignments (all parts at once since session 8) are the least-squares
    rigid fits: a body whose every part is moved by its own rotation and offset (plus a
    little noise) gets those motions back, and they equal a per-part Kabsch fit."""
    from bl_ext.user_default.contact_shape_transfer.core.warm_start import part_alignments

    topo = body_data.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    rest = body_data.load_body("fat_female").rest
    rng = np.random.default_rng(16)
    Rt = rigid.rotvec_to_matrix(rng.normal(scale=0.6, size=(lay.n_parts, 3)))
    bt = rng.normal(scale=0.3, size=(lay.n_parts, 3))
    moved = np.einsum("nij,nj->ni", Rt[lay.label], rest) + bt[lay.label]
    R, b = part_alignments(lay, rest, moved)
    assert np.abs(R - Rt).max() < 1e-9 and np.abs(b - bt).max() < 1e-9
    noisy = moved + rng.normal(scale=2e-3, size=moved.shape)
    R, b = part_alignments(lay, rest, noisy)
    for q, idx in enumerate(lay.members):
        cs, ct = rest[idx].mean(axis=0), noisy[idx].mean(axis=0)
        U, _, Vt = np.linalg.svd((rest[idx] - cs).T @ (noisy[idx] - ct))
        d = np.sign(np.linalg.det(Vt.T @ U.T))
        Rq = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
        assert np.abs(R[q] - Rq).max() < 1e-9 and np.abs(b[q] - (ct - Rq @ cs)).max() < 1e-9
