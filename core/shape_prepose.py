# SPDX-License-Identifier: GPL-3.0-or-later
"""A pre-pose from the character's geometry, for a character without a usable armature
(no bpy; docs/topology.md, "A pre-pose from the character's shape").

The template fit's pre-pose (``template_fit.fit_template(..., prepose=...)``) needs the
character's joints. Without a rig they are estimated from its mesh: the template (with its
bones: heads, parents and skin weights, e.g. the Source's rig onto itself through
``rig_landmarks``) is put on the character by a similarity (``align``: height, facing, feet),
then each limb of the template is turned about its root joint until it lies on the
character's limb:

- the upper arms about the shoulder joints (the whole arm), then the forearms about the
  elbows, then the hands twisted about the forearm's axis, then the thighs about the hip
  joints (the whole leg);
- each turn is two angles (``_swing``), about the body's forward axis made perpendicular
  to the limb (raising it sideways: a T-pose's arms, a leg's spread) and about the axis
  perpendicular to both (forward or back; for a raised arm, in the horizontal plane), and
  the hand's one angle of twist about the forearm (the flat hand and the thumb), found by a
  coarse-to-fine search of a robust two-way distance: the limb's template vertices to the
  character's vertices, and the character's vertices of the limb's region (beyond the
  shoulder sideways and above the hips for an arm; on the leg's side and below the hands'
  reach for a leg) to the template's whole limb, each distance capped at ``CAP`` of the
  height (a vertex of another limb in the region costs the same wherever the limb is);
- an arm the search raised clear of the torso (``RAISED_DEGREES``: a T-pose) is also put on
  its centreline (``_centreline_turns``: the centres of shells about the shoulder at the
  elbow's and the wrist's distance, the template's onto the character's), then searched near
  there; kept when it scores better with the template's arm scaled to the character's reach,
  and then its joints are at her reach (the search alone settles on the upper arm raised too
  far and the forearm lowered onto the hand: the straight elbow of a T-pose against the
  A-pose's bent one);
- the character's joints are the template's joints carried by those turns (the template's
  proportions but for that reach: the heads only set the pre-pose's rotations, not landmark
  positions).

The result is the character's joints in world space, for ``fit_template``'s
``character_landmarks`` with ``prepose``; ``turned_degrees`` says how far each limb was
turned (a character standing in the template's pose turns by a few degrees: then no
pre-pose is needed, ``STILL_DEGREES``). Units: metres, degrees in reports, Z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .template_fit import _rot_z, _rotation_between, _yaw

#: Distances in the limb search are capped at this fraction of the height (5 cm at 1.7 m).
CAP = 0.03
#: A limb turned less than this (degrees) is a character in the template's pose (the A-pose
#: fat female and child: 4-6 degrees; a T-pose: 44-61).
STILL_DEGREES = 10.0
#: The limbs turned (canonical joint names, ``core.bone_maps``) and the root they hang from.
LIMBS = ("Hips", "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand", "LeftUpLeg",
         "LeftLeg", "RightUpLeg", "RightLeg")
#: Points per side of the search's distance terms (regular subsamples beyond it).
SAMPLE = 1500
#: An upper arm the search turned at least this far (degrees) is raised clear of the torso (a
#: T-pose: 50-69; an A-pose: 2-6): its centreline is then also tried (``_centreline_turns``).
RAISED_DEGREES = 20.0
#: Half the thickness (fraction of the height) of the shells whose centres trace a limb's
#: centreline (1.5 cm at 1.75 m).
SHELL = 0.0086


@dataclass
class ShapePrePose:
    """character_heads (b, 3): the template's joints carried onto the character (world
    metres); turned_degrees: limb name -> angle (degrees) of its turn (the two angles'
    combined rotation); angles: limb name -> (raised, turned forward) degrees of its direction
    (``_rise``; a hand: (twist, 0)); alignment:
    (scale, R (3, 3), t (3,)) of the template onto the character (x -> scale R x + t);
    seconds: the search's CPU time."""

    character_heads: np.ndarray
    turned_degrees: dict = field(default_factory=dict)
    angles: dict = field(default_factory=dict)
    alignment: tuple = ()
    seconds: float = 0.0

    @property
    def still(self):
        """Every limb within STILL_DEGREES: the character stands in the template's pose."""
        return all(a < STILL_DEGREES for a in self.turned_degrees.values())

    def text(self):
        """'arms 44° / 45°, forearms 3° / 2°, legs 4° / 5°' (left / right)."""
        def pair(kind):
            vals = [self.turned_degrees[k] for k in (f"Left{kind}", f"Right{kind}") if k in self.turned_degrees]
            return " / ".join(f"{v:.0f}°" for v in vals)
        return ", ".join(f"{label} {pair(kind)}" for label, kind in
                         (("arms", "Arm"), ("forearms", "ForeArm"), ("hands twisted", "Hand"), ("legs", "UpLeg"))
                         if pair(kind))


def _sample(idx, k=SAMPLE):
    idx = np.asarray(idx)
    return idx if len(idx) <= k else idx[np.linspace(0, len(idx) - 1, k).astype(np.int64)]


def _swing(direction, sideways, forward):
    """Rotation (3, 3) of a limb pointing along ``direction`` (the template's frame): about
    the forward axis made perpendicular to it by ``sideways``, then about their cross product
    by ``forward`` (degrees). For a hanging limb: sideways in the frontal plane, forward in
    the sagittal one; for a horizontal arm: up/down and forward/back in the horizontal
    plane (a T-pose's straightened elbow)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / max(np.linalg.norm(d), 1e-12)
    u = np.array([0.0, 1.0, 0.0]) - d[1] * d
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0]) - d[0] * d
    u /= np.linalg.norm(u)
    return _about(np.cross(d, u), forward) @ _about(u, sideways)


def _rise(before, after, side):
    """(raised, forward) degrees between two directions of a limb on side ``side``: the
    change of its elevation above the horizontal, and of its heading in the horizontal
    plane away from the body's side (positive toward +Y)."""
    def elevation(d):
        return np.degrees(np.arcsin(np.clip(d[2] / max(np.linalg.norm(d), 1e-12), -1.0, 1.0)))

    def heading(d):
        return np.degrees(np.arctan2(d[1], side * d[0]))

    return float(elevation(after) - elevation(before)), float(heading(after) - heading(before))


def _about(axis, degrees):
    """Rotation (3, 3) by ``degrees`` about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / max(np.linalg.norm(axis), 1e-12)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * K @ K


def _subtree(parents, j):
    """Bones in the subtree of bone j (itself included; parents precede children)."""
    inside = np.zeros(len(parents), dtype=bool)
    inside[j] = True
    for k in range(j + 1, len(parents)):
        if parents[k] >= 0 and inside[parents[k]]:
            inside[k] = True
    return inside


def _angle(Q):
    """Degrees a rotation (3, 3) turns by."""
    return float(np.degrees(np.arccos(np.clip((np.trace(Q) - 1) / 2, -1, 1))))


def _shell_centre(points, pivot, distance, half):
    """Centroid of the ``points`` between ``distance`` - ``half`` and + ``half`` from
    ``pivot`` (a shell across a limb hanging from it: its centre lies on the limb's
    centreline), or None with fewer than 10 points there."""
    r = np.linalg.norm(points - pivot, axis=1)
    inside = np.abs(r - distance) < half
    return points[inside].mean(0) if inside.sum() >= 10 else None


def _centreline_turns(arm_points, on_forearm, region, shoulder, elbow, wrist, half):
    """(upper arm turn, forearm turn) (3, 3) each that put the template's arm on the
    character's by their centrelines, and the character's reach over the template's; or
    None. The template's arm (``arm_points``, hanging from ``shoulder``, its ``elbow`` and
    ``wrist`` joints; ``on_forearm``: the points from the elbow on) and the character's
    (``region``) are cut by shells about the shoulder at the elbow's and the wrist's distance
    (the character's scaled by the ratio of the two arms' reach): the upper arm turns the
    template's elbow centre onto the character's, then the forearm turns about the elbow so
    the wrist centre follows. Twice: the reach of the template's arm is measured again once it
    is turned (straightening an A-pose's bent elbow lengthens it by about 7 %). A straight
    T-pose elbow and an A-pose template's bent one: the search's two angles per bone settle on
    the upper arm raised too far and the forearm lowered onto the hand (elbows 60-125 mm off);
    the centres put them within 10-30 mm (docs/topology.md)."""
    d_e, d_w = np.linalg.norm(elbow - shoulder), np.linalg.norm(wrist - shoulder)
    t_e, t_w = (_shell_centre(arm_points, shoulder, d, half) for d in (d_e, d_w))
    reach_c = np.linalg.norm(region - shoulder, axis=1).max()
    turned = arm_points
    out = None
    for _ in range(2):
        k = reach_c / max(np.linalg.norm(turned - shoulder, axis=1).max(), 1e-9)
        c_e, c_w = (_shell_centre(region, shoulder, k * d, k * half) for d in (d_e, d_w))
        if any(c is None for c in (t_e, t_w, c_e, c_w)):
            return out
        upper = _rotation_between((t_e - shoulder)[None], (c_e - shoulder)[None])
        turned_elbow = (elbow - shoulder) @ upper.T + shoulder
        turned_wrist = (t_w - shoulder) @ upper.T + shoulder
        lower = _rotation_between((turned_wrist - turned_elbow)[None], (c_w - turned_elbow)[None])
        turned = (arm_points - shoulder) @ upper.T + shoulder
        turned[on_forearm] = (turned[on_forearm] - turned_elbow) @ lower.T + turned_elbow
        # an arm 20 % longer or shorter than the template's scaled to her height is no arm's
        # proportion: something else reaches out there (a prop), and the reach is not scaled
        k = reach_c / max(np.linalg.norm(turned - shoulder, axis=1).max(), 1e-9)
        out = upper, lower, (k if 0.8 <= k <= 1.25 else 1.0)
    return out


def align_by_legs(template, character):
    """Similarity (scale, R, t) of the template onto the character as ``template_fit.align``
    (height, principal horizontal axis, lowest points) but by the legs alone (the vertices
    below 30 % of the height): their horizontal centroids matched, and the facing of the two
    opposite candidates the one with the smaller mean nearest distance of the legs both ways.
    The arms of a T-pose character against an A-pose template mislead a whole-body distance
    and move a bounding box's centre (the average male's arms held forward: 14 cm); the
    feet point forward in any pose. (``align`` turned the T-pose fat female 180 degrees.)"""
    T = np.asarray(template, dtype=np.float64)
    C = np.asarray(character, dtype=np.float64)
    h_t, h_c = np.ptp(T[:, 2]), np.ptp(C[:, 2])
    s = h_c / h_t
    base = _yaw(C) - _yaw(T)
    low_c = C[C[:, 2] < C[:, 2].min() + 0.3 * h_c]
    low_c = low_c[_sample(np.arange(len(low_c)), 4000)]
    kc = cKDTree(low_c)
    best = None
    for theta in (base, base + np.pi):
        R = _rot_z(theta)
        X = s * T @ R.T
        low_t = X[X[:, 2] < X[:, 2].min() + 0.3 * h_c]
        low_t = low_t[_sample(np.arange(len(low_t)), 4000)]
        # the legs' centroids matched (a bounding box's centre moves with arms held forward)
        t = np.zeros(3)
        t[:2] = low_c[:, :2].mean(0) - low_t[:, :2].mean(0)
        t[2] = C[:, 2].min() - X[:, 2].min()
        low_t = low_t + t
        d = kc.query(low_t)[0].mean() + cKDTree(low_t).query(low_c)[0].mean()
        if best is None or d < best[0]:
            best = (d, s, R, t)
    return best[1], best[2], best[3]


def estimate(template_rest, template_heads, bone_parents, weights, limbs, character_rest) -> ShapePrePose:
    """The character's joints from its geometry (see the module docstring).

    template_rest (n, 3) and template_heads (b, 3), world metres, Z up; bone_parents (b,)
    (parents first, -1 = root); weights (n, b) the template's skin weights over those bones;
    limbs: {"LeftArm", "LeftForeArm", "LeftUpLeg", and the Right ones, "Hips"} -> bone index
    (the limbs missing are not turned; the arm's and leg's bones must be there for their
    forearm); character_rest (m, 3) world metres. Returns a ShapePrePose."""
    import time

    c0 = time.process_time()
    T0 = np.asarray(template_rest, dtype=np.float64)
    H0 = np.asarray(template_heads, dtype=np.float64)
    C = np.asarray(character_rest, dtype=np.float64)
    parents = np.asarray(bone_parents, dtype=np.int64)
    W = np.asarray(weights, dtype=np.float64)
    scale, R, t = align_by_legs(T0, C)
    # the template's own frame: X its lateral axis (right shoulder or thigh to left), Y
    # forward or back, Z up; the character put into it (scaled to the template's height)
    pair = [(limbs[f"Left{k}"], limbs[f"Right{k}"]) for k in ("Arm", "UpLeg")
            if f"Left{k}" in limbs and f"Right{k}" in limbs]
    lateral = np.array([1.0, 0.0, 0.0])
    if pair:
        d = H0[pair[0][0]] - H0[pair[0][1]]
        if np.linalg.norm(d[:2]) > 1e-6:
            lateral = np.array([d[0], d[1], 0.0]) / np.linalg.norm(d[:2])
    B = np.column_stack([lateral, np.cross([0.0, 0.0, 1.0], lateral), [0.0, 0.0, 1.0]])
    Cf = (((C - t) @ R) / scale) @ B
    V = T0 @ B
    H = H0 @ B
    height = np.ptp(T0[:, 2])
    cap = CAP * height
    tree_c = cKDTree(Cf[_sample(np.arange(len(Cf)), 20000)])
    hips = H[limbs["Hips"]] if "Hips" in limbs else H.mean(0)
    turned, angles = {}, {}

    def score(moving, fixed, pivot, Q, region):
        P = (moving - pivot) @ Q.T + pivot
        fwd = np.minimum(tree_c.query(P)[0], cap).mean()
        whole = P if fixed is None else np.vstack([P, fixed])
        back = np.minimum(cKDTree(whole).query(region)[0], cap).mean() if len(region) else 0.0
        return fwd + back

    def search(moving, fixed, pivot, region, side, ranges, direction):
        def turn(a, b):
            return _swing(direction, -side * a, b)

        best = (np.inf, 0.0, 0.0)
        (s_lo, s_hi), (f_lo, f_hi) = ranges
        for a in np.arange(s_lo, s_hi + 1e-9, 5.0):                   # sideways, coarse
            v = score(moving, fixed, pivot, turn(a, 0.0), region)
            if v < best[0]:
                best = (v, a, 0.0)
        for b in np.arange(f_lo, f_hi + 1e-9, 5.0):                   # forward, coarse
            v = score(moving, fixed, pivot, turn(best[1], b), region)
            if v < best[0]:
                best = (v, best[1], b)
        for step in (2.0, 1.0):                                       # both, finer
            a0, b0 = best[1], best[2]
            for a in a0 + step * np.arange(-2, 3):
                for b in b0 + step * np.arange(-2, 3):
                    v = score(moving, fixed, pivot, turn(a, b), region)
                    if v < best[0]:
                        best = (v, a, b)
        return best[1], best[2], turn(best[1], best[2])

    def limb_vertices(j):
        return np.flatnonzero(W[:, _subtree(parents, j)].sum(1) > 0.5)

    def apply(j, pivot, Q):
        inside = _subtree(parents, j)
        sel = W[:, inside].sum(1) > 0.5
        V[sel] = (V[sel] - pivot) @ Q.T + pivot
        H[inside] = (H[inside] - pivot) @ Q.T + pivot

    for side_name in ("Left", "Right"):
        arm, fore = limbs.get(f"{side_name}Arm"), limbs.get(f"{side_name}ForeArm")
        if arm is None:
            continue
        side = 1.0 if H[arm, 0] >= hips[0] else -1.0
        shoulder = H[arm].copy()
        out = side * (Cf[:, 0] - hips[0])
        region = Cf[(out > side * (shoulder[0] - hips[0]) + 0.02 * height) & (Cf[:, 2] > hips[2])]
        region = region[_sample(np.arange(len(region)))]
        ids = limb_vertices(arm)
        f_ids = limb_vertices(fore) if fore is not None else np.zeros(0, dtype=np.int64)
        rest_ids = np.setdiff1d(ids, f_ids)
        hand = limbs.get(f"{side_name}Hand")
        total = {f"{side_name}Arm": np.eye(3), f"{side_name}ForeArm": np.eye(3)}
        before = {f"{side_name}Arm": (H[fore] if fore is not None else V[ids].mean(0)) - H[arm]}
        if fore is not None:
            before[f"{side_name}ForeArm"] = (H[hand] if hand is not None else V[f_ids].mean(0)) - H[fore]
        arm_key, fore_key = f"{side_name}Arm", f"{side_name}ForeArm"

        def turn_rounds(reaches):
            for upper_reach, fore_reach in reaches:
                direction = (H[fore] if fore is not None else V[ids].mean(0)) - H[arm]
                _a, _b, Q = search(V[_sample(ids)], None, H[arm].copy(), region, side, upper_reach, direction)
                apply(arm, H[arm].copy(), Q)                          # sideways: lowered .. raised
                total[arm_key] = Q @ total[arm_key]
                if fore is None:
                    break
                elbow = H[fore].copy()
                direction = (H[hand] if hand is not None else V[f_ids].mean(0)) - elbow
                _a, _b, Q = search(V[_sample(f_ids)], V[_sample(rest_ids)], elbow, region, side, fore_reach,
                                   direction)
                apply(fore, elbow, Q)
                total[fore_key] = Q @ total[fore_key]

        near = ((-20.0, 20.0), (-20.0, 20.0))
        start = V[ids].copy(), H.copy()
        # twice: the first upper-arm turn also lines up the template's bent forearm, which the
        # forearm's turn then straightens; the second corrects the upper arm for it (the
        # elbows of the T-pose average male: 68 mm off after one pass)
        turn_rounds([(((-60.0, 90.0), (-45.0, 45.0)), ((-45.0, 45.0), (-60.0, 60.0))), (near, near)])
        raised = _angle(total[arm_key]) >= RAISED_DEGREES
        turns = None
        if raised and fore is not None and hand is not None and len(region) >= 50:
            turns = _centreline_turns(start[0], np.isin(ids, f_ids), region, start[1][arm], start[1][fore],
                                      start[1][hand], SHELL * height)
        if turns is not None:
            # the arm put on its centreline, then one near round of the search: kept when it
            # scores better, both scored with the template's arm scaled to the character's
            # reach (a shorter arm than the template's scaled one is otherwise matched by
            # bending the elbow until the hand meets hers: the old thin man's elbows 71 mm off)
            upper, lower, k = turns

            def reach_score():
                shoulder = H[arm].copy()
                scaled = shoulder + k * (V[_sample(ids)] - shoulder)
                return score(scaled, None, shoulder, np.eye(3), region)

            searched = V[ids].copy(), H.copy(), dict(total), reach_score()
            V[ids], H[:] = start
            apply(arm, H[arm].copy(), upper)
            apply(fore, H[fore].copy(), lower)
            total[arm_key], total[fore_key] = upper, lower
            turn_rounds([(near, near)])
            if reach_score() >= searched[3]:
                V[ids], H[:] = searched[0], searched[1]
                total.update(searched[2])
            else:
                # the arm's joints at her reach: the pre-pose puts each bone's head on the
                # character's joint, so the skinned template's hand lands on hers (and her hand
                # is registered from there)
                shoulder = H[arm].copy()
                below = _subtree(parents, fore)
                H[below] = shoulder + k * (H[below] - shoulder)
                V[ids] = shoulder + k * (V[ids] - shoulder)
        for key, Q in total.items():
            if key.endswith("ForeArm") and fore is None:
                continue
            turned[key] = _angle(Q)
            angles[key] = _rise(before[key], Q @ before[key], side)
        if fore is None:
            continue
        elbow = H[fore].copy()
        if hand is None:
            continue
        # the hand's twist about the forearm (a T-pose's palms face down, an A-pose's in):
        # the flat hand and the thumb set it, the round forearm barely
        wrist = H[hand].copy()
        axis = wrist - elbow
        h_ids = limb_vertices(hand)
        moving, fixed = V[_sample(h_ids)], V[_sample(np.setdiff1d(ids, h_ids))]
        best = (np.inf, 0.0)
        for step, centre, reach in ((15.0, 0.0, 180.0), (5.0, None, 10.0), (1.0, None, 4.0)):
            c = best[1] if centre is None else centre
            for tw in c + np.arange(-reach, reach + 1e-9, step):
                v = score(moving, fixed, wrist, _about(axis, tw), region)
                if v < best[0]:
                    best = (v, tw)
        apply(hand, wrist, _about(axis, best[1]))
        angles[f"{side_name}Hand"] = (best[1], 0.0)
        turned[f"{side_name}Hand"] = abs(((best[1] + 180.0) % 360.0) - 180.0)
    for side_name in ("Left", "Right"):
        leg = limbs.get(f"{side_name}UpLeg")
        if leg is None:
            continue
        side = 1.0 if H[leg, 0] >= hips[0] else -1.0
        hip = H[leg].copy()
        region = Cf[(side * (Cf[:, 0] - hips[0]) > 0) & (Cf[:, 2] < hip[2] - 0.15 * height)]
        region = region[_sample(np.arange(len(region)))]
        knee = limbs.get(f"{side_name}Leg")
        leg_ids = limb_vertices(leg)
        direction = (H[knee] if knee is not None else V[leg_ids].mean(0)) - hip
        a, b, Q = search(V[_sample(leg_ids)], None, hip, region, side, ((-15.0, 45.0), (-45.0, 45.0)),
                         direction)                                   # sideways: in .. spread
        apply(leg, hip, Q)
        angles[f"{side_name}UpLeg"] = _rise(direction, Q @ direction, side)
        turned[f"{side_name}UpLeg"] = _angle(Q)
    heads = scale * (H @ B.T) @ R.T + t
    return ShapePrePose(character_heads=heads, turned_degrees=turned, angles=angles, alignment=(scale, R, t),
                        seconds=time.process_time() - c0)
