# SPDX-License-Identifier: GPL-3.0-or-later
"""Contact poses solved per body with a small arm IK (scipy least_squares).

Per arm 8 DoF: upper-arm rotation (3, composed onto the base pose), elbow hinge (1),
forearm twist (1), wrist rotation (3). Residuals: one palm vertex onto a surface point
(1 mm outside it), the palm normal against the surface normal, hand vertices kept out of
the body, forearm/upper arm kept >= 1 cm clear of it, a mild pull to the start.

"The body" for one arm is the posed skin with that arm's own vertices moved far out
sideways (``ArmIK.body_surface``): still a closed mesh, so signed distances (nearest face
normal) and ray-parity inside tests are both valid on it.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import fixtures_poses as fp


def _bd():
    import sys
    return sys.modules["_body_data"]


class ArmIK:
    def __init__(self, topo, body, side, rig):
        bd = _bd()
        self.topo, self.body, self.side = topo, body, side
        self.rig = fp.Rig(topo.bone_names, body.bone_heads, body.bone_tails)
        self.ref_rig = rig
        ix = self.rig.index
        self.b_up, self.b_el = ix[f"upperarm01.{side}"], ix[f"lowerarm01.{side}"]
        self.b_tw, self.b_wr = ix[f"lowerarm02.{side}"], ix[f"wrist.{side}"]
        self.el_axis = self.rig.elbow_axis(side)
        self.tw_axis = self.rig.dir(f"lowerarm02.{side}")
        P = topo.parts
        self.arm = np.concatenate([P[f"upperarm.{side}"], P[f"forearm.{side}"], P[f"hand.{side}"]])
        hand = P[f"hand.{side}"]
        rest = body.rest
        # palm: hand vertices near the metacarpals on the side of the hand's flat normal
        mc = np.array([body.bone_heads[ix[f"metacarpal{k}.{side}"]] for k in range(1, 5)]
                      + [body.bone_tails[ix[f"metacarpal{k}.{side}"]] for k in range(1, 5)])
        centre = mc.mean(0)
        near = hand[np.linalg.norm(rest[hand] - centre, axis=1) < 0.045 * body.height / 1.73]
        X = rest[near] - rest[near].mean(0)
        normal = np.linalg.svd(X, full_matrices=False)[2][2]
        # the palm faces the body's midline and down in the A-pose
        inward = np.array([-1.0 if side == "L" else 1.0, 0.0, -1.0])
        if normal @ inward < 0:
            normal = -normal
        self.palm_normal = normal
        off = (rest[near] - centre) @ normal
        self.palm = near[off > np.percentile(off, 60)]
        self.palm_contact = self.palm[np.argmin(np.linalg.norm(
            rest[self.palm] - rest[self.palm].mean(0), axis=1))]
        # vertices checked against the body: hand (all), forearm, distal upper arm
        up = P[f"upperarm.{side}"]
        sh = body.bone_heads[self.b_up]
        ulen = np.linalg.norm(body.bone_tails[ix[f"upperarm02.{side}"]] - sh)
        distal_up = up[np.linalg.norm(rest[up] - sh, axis=1) > 0.45 * ulen]
        self.hand = hand
        self.limb = np.concatenate([P[f"forearm.{side}"], distal_up])
        # the solver checks a subset (every 3rd hand vertex, all palm vertices, every 2nd limb one)
        self.hand_check = np.union1d(hand[::3], self.palm)
        self.check = np.concatenate([self.hand_check, self.limb[::2]])
        self.palm_in_hand = np.flatnonzero(np.isin(self.hand_check, self.palm))
        self.Wc = topo.weights[self.check]
        self._bd = bd

    # --- kinematics
    def rotations(self, base, x):
        rot = base.copy()
        rot[0, self.b_up] = fp.compose(x[0:3], base[0, self.b_up])
        rot[0, self.b_el] = fp.compose(x[3] * self.el_axis, base[0, self.b_el])
        rot[0, self.b_tw] = x[4] * self.tw_axis
        rot[0, self.b_wr] = x[5:8]
        return rot

    def pose_check(self, rot, root):
        bd = self._bd
        G = bd.bone_transforms(self.topo.bone_parents, self.body.bone_heads, rot, root)
        pts = bd.skin_vertices(self.Wc, self.body.rest[self.check], G)[0]
        n = G[0, self.b_wr, :, :3] @ self.palm_normal
        return pts, n

    def body_surface(self, rot, root, geo):
        """The closed 'body' for this arm: posed skin with this arm's vertices in its A-pose
        moved 2 m outward, so the seam quads make a thin tube sideways from the armpit ring
        and the arm's posed vertices can be tested against everything else."""
        bd = self._bd
        V = bd.skin(self.topo, self.body, bd.Pose("s", self.body.name, rot, root, True))
        rot0 = rot.copy()
        rot0[:, [self.b_up, self.b_el, self.b_tw, self.b_wr]] = 0.0
        V0 = bd.skin(self.topo, self.body, bd.Pose("s", self.body.name, rot0, root, True))
        Vt = V.copy()
        Vt[self.arm] = V0[self.arm] + np.array([2.0 if self.side == "L" else -2.0, 0.0, 0.0])
        closed = geo.Surface(Vt, geo.tris_of(self.topo.polygons))
        arm_parts = [self.topo.part_names.index(f"{p}.{self.side}") for p in ("upperarm", "forearm", "hand")]
        opened = geo.open_surface(V, self.topo.polygons, self.topo.labels(), arm_parts)
        return closed, opened, V

    # multi-start grid (degrees): upper-arm flexion (forward; negative = backward), swing
    # across the body (about the vertical), elbow bend. ``behind`` (the hand on the lower
    # back) swaps it for upper arms extended backward and rotated inward, ``low`` (a hand on
    # the own thigh) for arms near their hanging start.
    START_GRID = dict(front=((20.0, 50.0, 80.0), (0.0, 35.0), (30.0, 80.0)),
                      behind=((-20.0, -40.0), (60.0, 90.0), (80.0, 110.0)),
                      low=((0.0, 15.0), (0.0, 20.0), (0.0, 30.0)))
    start_grid = "front"
    limb_margin = 0.01   # metres the forearm / distal upper arm are pushed clear (not the acceptance)
    # "full": a 25-evaluation solve from every start guess, then the best refined; "best":
    # only the guess with the lowest starting cost is refined (the issue-15 poses: a tenth
    # of the time on the shared machine; a case it leaves unclean is dropped all the same)
    multistart = "full"

    def starts(self):
        """Initial guesses: upper arm raised forward and across by a few amounts, elbow bent."""
        inward = 1.0 if self.side == "R" else -1.0   # +Z swings the forward right arm across
        out = []
        flexes, adds, elbows = self.START_GRID[self.start_grid]
        for flex in flexes:
            for add in adds:
                for elbow in elbows:
                    r = fp.compose(np.radians(add) * inward * fp.UP,
                                   np.radians(flex) * np.array([-1.0, 0.0, 0.0]))
                    out.append(np.concatenate([r, [np.radians(elbow), 0.0, 0.0, 0.0, 0.0]]))
        return out

    up_limit = np.pi   # bound on each upper-arm rotation-vector component (rad)
    # the closed 'body' (``body_surface``) of the current solve: a negative nearest-face
    # distance counts only if ray parity on it agrees (set by ``solve_pose``; None: no check)
    closed = None
    normal_weight = None   # of the palm-normal residual (None: 0.2 for a point target, else 0.02)
    parity = True   # solve_pose sets ``closed`` (False: the sessions 1-7 solver, nearest face only)
    twist_limit = np.radians(90.0)   # forearm twist bound (rad)

    def solve(self, base, root, target, target_normal, surf, x0=None, max_nfev=200, free=False):
        """``free``: the target is a point in space (hand to hand: the first hand goes to a
        point, the second onto it): the palm centre goes to ``target`` itself instead of
        onto the nearest surface, the palm still faces ``-target_normal``."""
        if x0 is None and self.multistart == "best":   # refine the best guess only
            costs = [float(np.sum(self._residuals(base, root, target, target_normal, surf, g, free)(g) ** 2))
                     for g in self.starts()]
            x0 = self.starts()[int(np.argmin(costs))]
        if x0 is None:   # multi-start: a short solve from each guess, then refine the best
            best = None
            for guess in self.starts():
                x = self.solve(base, root, target, target_normal, surf, guess, max_nfev=25, free=free)
                if best is None or self.last.cost < best[1]:
                    best = (x, self.last.cost)
            x0 = best[0]
        x0 = np.zeros(8) if x0 is None else x0
        residuals = self._residuals(base, root, target, target_normal, surf, x0, free)
        tw = self.twist_limit
        lo = np.array([-self.up_limit] * 3 + [np.radians(-40), -tw] + [-1.2] * 3)
        hi = np.array([self.up_limit] * 3 + [np.radians(100), tw] + [1.2] * 3)
        res = least_squares(residuals, np.clip(x0, lo, hi), bounds=(lo, hi),
                            diff_step=1e-3, max_nfev=max_nfev, x_scale=1.0)
        self.last = res
        return res.x

    def _residuals(self, base, root, target, target_normal, surf, x0, free):
        nh, nl = len(self.hand_check), len(self.limb[::2])
        T = np.eye(3) - np.outer(target_normal, target_normal)

        def residuals(x):
            rot = self.rotations(base, x)
            pts, n = self.pose_check(rot, root)
            sd, _, _ = surf.signed_distance(pts, max_dist=0.05)
            sd = _parity_sign(sd, pts, self.closed)
            palm_sd = sd[self.palm_in_hand].copy()
            far = np.flatnonzero(~np.isfinite(palm_sd))   # beyond 5 cm (or an open rim): look further
            if len(far):
                palm_sd[far] = surf.signed_distance(pts[self.palm_in_hand[far]], max_dist=0.5)[0]
            sd = np.minimum(sd, 0.05)
            palm_sd = np.minimum(palm_sd, 0.5)   # inf = no opinion (beyond 0.5 m or an open rim)
            c = pts[self.palm_in_hand].mean(0)
            if free:                                         # palm centre on the point
                r_tan, r_gap = 3.0 * (c - target), np.zeros(1)
            else:
                r_tan = 1.0 * (T @ (c - target))             # palm centred on the target
                r_gap = 3.0 * np.atleast_1d(palm_sd.min() - 0.0005)  # nearest palm vertex touches
            # palm faces the surface (10x firmer for a point target: a hand to meet)
            w_nrm = self.normal_weight or (0.2 if free else 0.02)
            r_nrm = w_nrm * (n + target_normal)
            r_hand = 3.0 * np.maximum(0.0, -sd[:nh])          # hand stays outside
            r_limb = 1.0 * np.maximum(0.0, self.limb_margin - sd[nh:nh + nl])  # arm clear
            r_reg = 0.01 * (x - x0)
            return np.concatenate([r_tan, r_gap, r_nrm, r_hand, r_limb, r_reg])
        return residuals


def _parity_sign(sd, pts, closed):
    """``sd`` with the sign of each negative distance confirmed by ray parity on the closed
    body: the nearest face's normal is wrong where the nearest point lies on an edge or a
    vertex between faces facing apart (thin fingers and toes, LBS folds at a bent knee); the
    contact-free clearance had -234 mm from it (the tall thin female's squat)."""
    if closed is None:
        return sd
    neg = np.flatnonzero(np.isfinite(sd) & (sd < 0))
    if len(neg):
        sd = sd.copy()
        out = neg[~closed.inside(pts[neg])]
        sd[out] = -sd[out]
    return sd


class LegIK(ArmIK):
    """The same solver on a leg (legs crossed, issue 15): hip rotation (3, composed onto
    the base), knee hinge (1), shin twist (1, within 15 deg), ankle (3). The "palm" is a
    patch on the back of the distal thigh (the hollow of the knee that rests on the other
    thigh), the "hand" the distal half of the thigh (at most 8 mm deep), the "limb" the
    shin and foot (at most 3 mm inside anything): the same acceptance, ``CLEAN``.
    ``side`` is "leg.L" or "leg.R"."""

    # thigh lift, swing across, knee: the knee also opens (negative) from the seated 88 deg:
    # a thigh lifted by 20-35 deg with the knee kept bent swings the shin back into the
    # other knee (the first grid, knee 0/+20 only: shin/foot 29-85 mm "inside")
    START_GRID = dict(front=((20.0, 35.0), (20.0, 35.0), (-40.0, -20.0, 0.0)))
    twist_limit = np.radians(15.0)
    up_limit = 1.5

    def __init__(self, topo, body, side, rig):   # noqa: D107 (no ArmIK.__init__: other bones)
        bd = _bd()
        s = side.split(".")[1]
        self.topo, self.body, self.side, self.leg = topo, body, side, s
        self.rig = fp.Rig(topo.bone_names, body.bone_heads, body.bone_tails)
        self.ref_rig = rig
        ix = self.rig.index
        self.b_up, self.b_el = ix[f"upperleg01.{s}"], ix[f"lowerleg01.{s}"]
        self.b_tw, self.b_wr = ix[f"lowerleg02.{s}"], ix[f"foot.{s}"]
        self.el_axis = self.rig.flex_axis(f"lowerleg01.{s}", -fp.FRONT)
        self.tw_axis = self.rig.dir(f"lowerleg02.{s}")
        self.lift_axis = self.rig.flex_axis(f"upperleg01.{s}")
        P = topo.parts
        self.parts = [f"thigh.{s}", f"shin.{s}", f"foot.{s}"]
        self.arm = np.concatenate([P[p] for p in self.parts])
        rest = body.rest
        th = P[f"thigh.{s}"]
        self.hand = th[rest[th, 2] < np.median(rest[th, 2])]           # distal half
        c0 = _along(rest, th, P[f"shin.{s}"], 0.8, np.array([0.0, 1.0, 0.0]))
        self.palm = self.hand[np.linalg.norm(rest[self.hand] - rest[c0], axis=1) < 0.04 * body.height / 1.73]
        self.palm_contact = c0
        self.palm_normal = np.array([0.0, 1.0, 0.0])                   # the back of the thigh
        self.limb = np.concatenate([P[f"shin.{s}"], P[f"foot.{s}"]])
        self.hand_check = np.union1d(self.hand[::3], self.palm)
        self.check = np.concatenate([self.hand_check, self.limb[::2]])
        self.palm_in_hand = np.flatnonzero(np.isin(self.hand_check, self.palm))
        self.Wc = topo.weights[self.check]
        self._bd = bd

    def rotations(self, base, x):
        rot = base.copy()
        rot[0, self.b_up] = fp.compose(x[0:3], base[0, self.b_up])
        rot[0, self.b_el] = fp.compose(x[3] * self.el_axis, base[0, self.b_el])
        rot[0, self.b_tw] = x[4] * self.tw_axis
        rot[0, self.b_wr] = fp.compose(x[5:8], base[0, self.b_wr])
        return rot

    def pose_check(self, rot, root):
        bd = self._bd
        G = bd.bone_transforms(self.topo.bone_parents, self.body.bone_heads, rot, root)
        pts = bd.skin_vertices(self.Wc, self.body.rest[self.check], G)[0]
        return pts, G[0, self.b_up, :, :3] @ self.palm_normal

    def body_surface(self, rot, root, geo):
        """As ArmIK's, the leg's unposed vertices moved 2 m down (a tube below the hip)."""
        bd = self._bd
        V = bd.skin(self.topo, self.body, bd.Pose("s", self.body.name, rot, root, True))
        rot0 = rot.copy()
        rot0[:, [self.b_up, self.b_el, self.b_tw, self.b_wr]] = 0.0
        V0 = bd.skin(self.topo, self.body, bd.Pose("s", self.body.name, rot0, root, True))
        Vt = V.copy()
        Vt[self.arm] = V0[self.arm] + np.array([0.0, 0.0, -2.0])
        closed = geo.Surface(Vt, geo.tris_of(self.topo.polygons))
        parts = [self.topo.part_names.index(p) for p in self.parts]
        opened = geo.open_surface(V, self.topo.polygons, self.topo.labels(), parts)
        return closed, opened, V

    def starts(self):
        """Thigh lifted and swung toward the other leg by a few amounts, knee bent more."""
        across = -1.0 if self.leg == "L" else 1.0   # -Z swings the forward left thigh inward
        out = []
        lifts, adds, knees = self.START_GRID["front"]
        for lift in lifts:
            for add in adds:
                for knee in knees:
                    r = fp.compose(np.radians(add) * across * fp.UP, np.radians(lift) * self.lift_axis)
                    out.append(np.concatenate([r, [np.radians(knee), 0.0, 0.0, 0.0, 0.0]]))
        return out


class AnkleIK(LegIK):
    """A leg crossed ankle-on-knee ("figure four", issue 15): the outer side of the distal
    shin rests on the other thigh near its knee. The same bones and solver as ``LegIK``;
    the "palm" is a patch on the lateral side of the shin above the ankle, the "hand" the
    distal half of the shin and the foot (at most 8 mm deep), the "limb" the distal half of
    the thigh and the proximal half of the shin (at most 3 mm inside anything). ``side``
    is "ankle.L" or "ankle.R".

    Why not thigh over thigh (``LegIK``, the first legs_crossed): with the hollow of the
    knee on the other thigh near its knee, the crossing thigh starts at hip height and
    rises over the other thigh along its whole length (their axes are 0.18 m apart at the
    hips, two radii are 0.15 m): its distal half sinks 33-58 mm into the other thigh
    (parity-confirmed), more than the 8 mm a hand may; soft thighs flatten there."""

    START_GRID = dict(front=((15.0, 30.0), (60.0, 80.0), (10.0, 30.0)))
    twist_limit = np.radians(15.0)
    up_limit = 2.0

    def __init__(self, topo, body, side, rig):   # noqa: D107
        super().__init__(topo, body, "leg." + side.split(".")[1], rig)
        self.side = side
        s, rest, P = self.leg, body.rest, topo.parts
        out = np.array([1.0 if s == "L" else -1.0, 0.0, 0.0])
        sh, th = P[f"shin.{s}"], P[f"thigh.{s}"]
        # (0.85 along with a 4 cm patch, 16 vertices: the patch stayed 7.1 mm off while
        # the rest of the distal shin sank 10.1 mm into the other thigh, average male)
        c0 = _along(rest, sh, P[f"foot.{s}"], 0.8, out)
        self.palm_contact = c0
        self.palm = sh[np.linalg.norm(rest[sh] - rest[c0], axis=1) < 0.06 * body.height / 1.73]
        self.palm_normal = out                                          # the outer ankle
        z = rest[sh, 2]
        self.hand = np.concatenate([sh[z < np.median(z)], P[f"foot.{s}"]])
        zt = rest[th, 2]
        self.limb = np.concatenate([th[zt < np.median(zt)], sh[z >= np.median(z)]])
        self.hand_check = np.union1d(self.hand[::3], self.palm)
        self.check = np.concatenate([self.hand_check, self.limb[::2]])
        self.palm_in_hand = np.flatnonzero(np.isin(self.hand_check, self.palm))
        self.Wc = topo.weights[self.check]

    def pose_check(self, rot, root):
        bd = self._bd
        G = bd.bone_transforms(self.topo.bone_parents, self.body.bone_heads, rot, root)
        pts = bd.skin_vertices(self.Wc, self.body.rest[self.check], G)[0]
        return pts, G[0, self.b_el, :, :3] @ self.palm_normal

    def starts(self):
        """Thigh lifted, turned out (the shin swings across, toward the other knee) and
        spread (the knee out), knee bent further."""
        sgn = 1.0 if self.leg == "L" else -1.0
        out = []
        lifts, turns, knees = self.START_GRID["front"]
        for lift in lifts:
            for turn in turns:
                for knee in knees:
                    r = fp.compose(np.radians(25.0) * sgn * fp.UP,              # knee out
                                   np.radians(turn) * sgn * np.array([0.0, 1.0, 0.0]),  # shin across
                                   np.radians(lift) * self.lift_axis)
                    out.append(np.concatenate([r, [np.radians(knee), 0.0, 0.0, 0.0, 0.0]]))
        return out


def make_ik(topo, body, side, rig):
    """ArmIK for "L"/"R", LegIK for "leg.L"/"leg.R", AnkleIK for "ankle.L"/"ankle.R"."""
    if side.startswith("ankle"):
        return AnkleIK(topo, body, side, rig)
    return (LegIK if side.startswith("leg") else ArmIK)(topo, body, side, rig)


def measure(topo, body, side, rot, root, geo):
    """Palm gap and hand depth (mm) on the closed 'body' of one arm, by ray parity too."""
    bd = _bd()
    ik = make_ik(topo, body, side, None)
    V = bd.skin(topo, body, bd.Pose("m", body.name, rot, root, True))
    closed, surf, _ = ik.body_surface(rot, root, geo)
    sd, _, _ = surf.signed_distance(V[ik.hand], max_dist=0.3)
    inside = closed.inside(V[ik.hand])
    # palm and limb: a negative distance only where ray parity agrees (``_parity_sign``;
    # the hand's depth above is parity-based already)
    sdp = _parity_sign(surf.signed_distance(V[ik.palm], max_dist=0.3)[0], V[ik.palm], closed)
    sdl = _parity_sign(surf.signed_distance(V[ik.limb], max_dist=0.3)[0], V[ik.limb], closed)
    depth = float(max(0.0, -sd[inside].min())) if inside.any() else 0.0
    return dict(palm_gap_mm=1000 * float(sdp.min()), hand_depth_mm=1000 * depth,
                hand_inside=int(inside.sum()), limb_clearance_mm=1000 * float(sdl.min()))


def _snap(V, idx, point):
    return idx[np.argmin(np.linalg.norm(V[idx] - point, axis=1))]


def _along(V, idx, toward, frac, dirn):
    """Vertex of part ``idx`` at fraction ``frac`` along its long axis (0 = the end away
    from part ``toward``), extreme along ``dirn``."""
    X = V[idx]
    c = X.mean(0)
    axis = np.linalg.svd(X - c, full_matrices=False)[2][0]
    if (V[toward].mean(0) - c) @ axis < 0:
        axis = -axis
    t = (X - c) @ axis
    tn = (t - t.min()) / (t.max() - t.min())
    band = idx[np.abs(tn - frac) < 0.08]
    return band[np.argmax(V[band] @ dirn)]


def solve_pose(topo, body, pose_name, base, rig, geo, targets, x_init=None, options=None):
    """targets: list of (side, function(V_posed) -> target vertex index, or a
    (point, outward normal) pair for a target in space), solved in turn, repeated for two
    rounds so that mutually dependent arms settle. ``options``: ArmIK attributes for this
    pose (``start_grid``, ``limb_margin``), and ``rounds`` / ``stop_clean``."""
    bd = _bd()
    rot = base.copy()
    options = dict(options or {})
    rounds = options.pop("rounds", 2 if len(targets) > 1 else 1)
    # "stop_clean": no further round once a round's result passes ``is_clean`` (issue 15:
    # the second round of a two-hand pose doubles a solve of 5-20 minutes on a shared machine)
    stop_clean = options.pop("stop_clean", False)
    iks = {s: make_ik(topo, body, s, rig) for s, _ in targets}
    for ik in iks.values():
        for k, v in options.items():
            setattr(ik, k, v)
    xs = dict(x_init) if x_init else {s: None for s, _ in targets}
    for r in range(rounds):
        if r and stop_clean and is_clean(_measure_all(topo, body, targets, rot, geo)):
            break   # the previous round is clean already: another one only costs time
        for side, pick in targets:
            ik = iks[side]
            root = bd.ground_root_translation(topo, body, rot)
            V = bd.skin(topo, body, bd.Pose("t", body.name, rot, root, True))
            closed, surf, Vb = ik.body_surface(rot, root, geo)
            ik.closed = closed if ik.parity else None
            vi = pick(V)
            free = isinstance(vi, tuple) and vi[2:] != ("touch",)
            if isinstance(vi, tuple):   # a point and the outward normal the palm faces against
                # (point, normal): the palm centre onto the point; (point, normal, "touch"):
                # centred on it along the surface, the nearest palm vertex touching
                loc, nrm = np.asarray(vi[0])[None], np.asarray(vi[1])[None]
            else:
                _, nrm, loc = surf.signed_distance(Vb[vi][None], max_dist=0.1)
            arm_bones = [ik.b_up, ik.b_el, ik.b_tw, ik.b_wr]
            base_side = rot.copy()           # the other arm as solved so far
            base_side[:, arm_bones] = base[:, arm_bones]
            x = ik.solve(base_side, root, loc[0], nrm[0], surf, x0=xs[side], free=free)
            xs[side] = x
            rot = ik.rotations(base_side, x)
    root = bd.ground_root_translation(topo, body, rot)
    return rot, root, _measure_all(topo, body, targets, rot, geo), xs


def _measure_all(topo, body, targets, rot, geo):
    """``measure`` of every solved limb, keys suffixed with its side."""
    root = _bd().ground_root_translation(topo, body, rot)
    info = {}
    for side, _ in targets:
        m = measure(topo, body, side, rot, root, geo)
        info.update({f"{k}_{side}": v for k, v in m.items()})
    return info


CROSSED_FRACS = ((0.8, 0.45), (0.9, 0.55), (0.65, 0.4), (0.8, 0.45), (0.6, 0.45))   # tried in turn until clean
# Variants 3 and 4 (issue 15): with the first three the right palm stopped 8-27 mm short of
# the left upper arm on five of seven bodies (the left forearm, crossing above, starts at
# the left elbow, next to the right palm's spot). 3: the first spot with the forearms
# pushed only 3 mm (not 1 cm) apart and a third round (crossed forearms lie on each other);
# 4: the same, the right palm higher up the left upper arm (0.6) and both palms on the
# outer side (lateral weight 1.2 against the front). The acceptance (CLEAN) is unchanged.
CROSSED_LATERAL = (0.6, 0.6, 0.6, 0.6, 1.2)
CROSSED_OPTIONS = ({}, {}, {}, {"limb_margin": 0.003, "rounds": 3}, {"limb_margin": 0.003, "rounds": 3})


def pose_targets(topo, body, pose_name, variant=0):
    """(base rotation builder, [(side, pick)]) for each contact pose."""
    P = topo.parts
    H = {n: i for i, n in enumerate(topo.bone_names)}
    heads, tails = body.bone_heads, body.bone_tails
    s = body.height / 1.73

    def belly_pick(V):
        idx = P["belly"]
        z = V[idx, 2]
        zc = 0.5 * (z.min() + z.max())
        band = idx[(np.abs(V[idx, 0] + 0.02 * s) < 0.02 * s) & (np.abs(z - zc) < 0.25 * (z.max() - z.min()))]
        return band[np.argmin(V[band, 1])]

    def shoulder_pick(V):
        q = heads[H["upperarm01.L"]] + np.array([-0.035, -0.045, 0.045]) * s
        return _snap(V, np.concatenate([P["chest"], P["upperarm.L"]]), q)

    def upperarm_pick(other, frac, lateral=0.6):
        out = np.array([1.0 if other == "L" else -1.0, 0.0, 0.0])
        return lambda V: _along(V, P[f"upperarm.{other}"], P[f"forearm.{other}"], frac,
                                np.array([0.0, -1.0, 0.0]) + lateral * out)

    def thigh_pick(side):
        return lambda V: _along(V, P[f"thigh.{side}"], P[f"shin.{side}"], 0.6,
                                np.array([0.0, 0.0, 1.0]))

    if pose_name == "hand_on_belly":
        return [("R", belly_pick)]
    if pose_name == "hand_on_shoulder":
        return [("R", shoulder_pick)]
    if pose_name == "arms_crossed":
        # the right forearm crosses low (hand near the left elbow), the left one above it
        fr, fl = CROSSED_FRACS[variant]
        lateral = CROSSED_LATERAL[variant]
        return [("R", upperarm_pick("L", fr, lateral)), ("L", upperarm_pick("R", fl, lateral))]
    if pose_name == "sitting":
        return [("L", thigh_pick("L")), ("R", thigh_pick("R"))]
    raise KeyError(pose_name)


# a solution is clean when the palm touches (gap <= 5 mm), the hand is at most 8 mm deep
# (set after seeing 6.0 mm on the average male arms_crossed) and the forearm / distal upper arm are not more than 3 mm inside anything
CLEAN = dict(palm_gap_mm=5.0, hand_depth_mm=8.0, limb_clearance_mm=-3.0,
             # the hand of an arm no target moves touches nothing (a one-arm pose; what
             # tests/test_body_data.py asserts; recorded by fixtures_check since issue 15)
             free_hand_inside=0)


def is_clean(info):
    for k, v in info.items():
        stem = k.rsplit("_", 1)[0]
        if stem == "palm_gap_mm" and v > CLEAN[stem]:
            return False
        if stem == "hand_depth_mm" and v > CLEAN[stem]:
            return False
        if stem == "limb_clearance_mm" and v < CLEAN[stem]:
            return False
        if stem == "free_hand_inside" and v > CLEAN[stem]:
            return False
    return True


def badness(info):
    """Sum of the violations of CLEAN (mm)."""
    out = 0.0
    for k, v in info.items():
        stem = k.rsplit("_", 1)[0]
        if stem in ("palm_gap_mm", "hand_depth_mm"):
            out += max(0.0, v - CLEAN[stem])
        elif stem == "limb_clearance_mm":
            out += max(0.0, CLEAN[stem] - v)
        elif stem == "free_hand_inside":
            out += max(0.0, v - CLEAN[stem])
    return out


def make_contact_poses(topo, bodies, rig, down, save_pose, geo, poses=None, log=print,
                       drop=None, crossed_first=0, warm=None):
    """Solve, check and save each contact pose per body. ``drop(body, pose)`` is called for
    arms_crossed solutions that are not clean (they are not saved). ``warm(pose)``: IK
    parameters to start the first body from (else it gets a multi-start)."""
    poses = poses or ("hand_on_belly", "hand_on_shoulder", "arms_crossed", "sitting")
    results = {}
    for pname in poses:
        x_ref = warm(pname) if warm else None
        order = sorted(bodies.values(), key=lambda b: b.name != "average_male")
        for b in order:   # the average male first; the others start from its solution
            t = time.time()
            base = fp.arms_down(rig, down)
            if pname == "sitting":
                base = fp.sitting_legs(rig, base)
            v0 = crossed_first if pname == "arms_crossed" else 0
            opts = CROSSED_OPTIONS[v0] if pname == "arms_crossed" else None
            rot, root, info, xs = solve_pose(topo, b, pname, base, rig, geo,
                                             pose_targets(topo, b, pname, v0), x_init=x_ref,
                                             options=opts)
            x_init_used = x_ref is not None
            if not x_init_used:
                x_ref = xs
            clean = is_clean(info)
            if not clean and x_init_used:   # the warm start fell into a bad minimum: multi-start
                rot2, root2, info2, _ = solve_pose(topo, b, pname, base, rig, geo,
                                                   pose_targets(topo, b, pname, v0), options=opts)
                if is_clean(info2) or badness(info2) < badness(info):
                    rot, root, info = rot2, root2, info2
                clean = is_clean(info)
            variant = v0 + 1
            while not clean and pname == "arms_crossed" and variant < len(CROSSED_FRACS):
                # other contact spots on the upper arms (nearer / farther from the elbows)
                rot2, root2, info2, _ = solve_pose(topo, b, pname, base, rig, geo,
                                                   pose_targets(topo, b, pname, variant),
                                                   options=CROSSED_OPTIONS[variant])
                log(f"  {pname} {b.name} variant {variant}: badness {badness(info2):.1f} mm")
                if is_clean(info2) or badness(info2) < badness(info):
                    rot, root, info = rot2, root2, info2
                clean = is_clean(info)
                variant += 1
            info["solve_seconds"] = time.time() - t
            results[(b.name, pname)] = dict(info, clean=clean)
            status = "clean" if clean else "NOT CLEAN"
            log(f"{pname} {b.name} [{status}]: " + ", ".join(f"{k} {v:.1f}" for k, v in info.items()))
            if not clean and pname == "arms_crossed":
                if drop:
                    drop(b.name, pname)
                continue
            save_pose(topo, b, pname, rot, True, info, root=root)
    return results
