# SPDX-License-Identifier: GPL-3.0-or-later
"""The checking half of the bench (issue 15): bodies and poses no setting was chosen on.

    .venv/blender-5.0.1/bin/python tools/fixtures_check.py --static
        # new bodies (rest, a_pose/arms_down/walk/run with the tuning set's shared angles)
        # and the new contact-free poses on every body
    .venv/blender-5.0.1/bin/python tools/fixtures_check.py --contact --poses hand_on_hip,... \
        --bodies average_male,fat_male,...
        # new contact poses (and the tuning set's contact poses on the new bodies) by the arm IK

Nothing of the tuning half (``make_fixtures.BODIES``, its poses) is rewritten. Every case
is checked with the tuning half's acceptance, unchanged: contact-free poses keep the moved
limbs >= 8 mm clear of the rest of the body (the arms_down rule), contact poses must pass
``fixtures_ik.is_clean``. A case that fails is not written and is logged (``dropped`` in
``tests/data/measurements.json``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import make_fixtures as mf  # noqa: E402  (loads core/body_data.py by path)
import fixtures_poses as fp  # noqa: E402

bd = mf.bd

# MakeHuman macro factors. Age: 0 = 1 year, 0.1875 = 11, 0.5 = 25, 1 = 90 (linear between).
CHECK_BODIES = {
    "teen_female": dict(gender=0.0, age=0.21, muscle=0.5, weight=0.4),              # ~12 years
    "teen_male": dict(gender=1.0, age=0.277, muscle=0.4, weight=0.3, height=0.6),   # ~15 years
    "old_heavy_male": dict(gender=1.0, age=1.0, muscle=0.3, weight=0.85),           # 90 years
    "old_thin_female": dict(gender=0.0, age=0.85, muscle=0.2, weight=0.1, height=0.4),  # ~70
    "short_stocky_male": dict(gender=1.0, age=0.5, muscle=0.85, weight=0.8, height=0.0),
    "tall_thin_female": dict(gender=0.0, age=0.5, muscle=0.3, weight=0.0, height=1.0),
    "obese_female": dict(gender=0.0, age=0.6, muscle=0.0, weight=1.0, height=0.5),  # ~38
}
TUNING_BODIES = tuple(mf.BODIES)
TUNING_POSES = ("a_pose", "arms_down", "walk", "run", "hand_on_belly", "hand_on_shoulder",
                "arms_crossed", "sitting")
FREE_POSES = ("arms_forward", "arms_up", "t_pose", "knee_raise", "squat")
CONTACT_POSES = ("hand_on_hip", "hand_on_chest", "hand_on_head", "hand_on_cheek",
                 "hand_on_opposite_thigh", "seated_hands_on_knees", "seated_hand_on_opposite_knee",
                 # issue 15, second batch: hand to hand, the lower back, the own thigh
                 "hands_clasped", "clapping", "hand_on_lower_back", "hand_on_thigh", "legs_crossed")
# ArmIK attributes per pose (fixtures_ik.solve_pose ``options``): the lower back is reached
# from upper arms extended backward and rotated inward, not from the forward grid.
# Hand to hand stops after the first round if it is clean (``stop_clean``: the right palm,
# solved last, lies on the left one already); legs_crossed has one round (the leg is solved
# first and nothing solved after it moves what it touches: each palm goes onto its thigh).
POSE_OPTIONS = {"hand_on_lower_back": {"start_grid": "behind", "multistart": "best"},
                "hand_on_thigh": {"start_grid": "low", "multistart": "best"},
                "legs_crossed": {"multistart": "best", "rounds": 1},
                **{p: {"multistart": "best", "stop_clean": True, "normal_weight": 0.2}
                   for p in ("hands_clasped", "clapping")},
                **{p: {"multistart": "best"} for p in ("seated_hand_on_opposite_knee",
                                                      "hand_on_opposite_thigh")}}
TUNING_CONTACT = ("hand_on_belly", "hand_on_shoulder", "arms_crossed", "sitting")
# the two bench sources first: their solutions warm-start the others
ALL_BODIES = ("average_male", "fat_male") + tuple(b for b in TUNING_BODIES if b not in (
    "average_male", "fat_male")) + tuple(CHECK_BODIES)
CLEARANCE = 0.008   # metres: the arms_down acceptance of make_fixtures


def deg(a):
    return np.radians(a)


# --- contact-free poses: the same rotations on every body --------------------------------

def free_pose(rig, name, down):
    rot = fp.arms_down(rig, down)
    if name == "arms_forward":        # upper arms horizontal forward (issue 15: 7-17 % volume off)
        for s in "LR":
            i = rig.index[f"upperarm01.{s}"]
            rot[0, i] = fp.compose(deg(90.0) * np.array([-1.0, 0.0, 0.0]), rot[0, i])
    elif name in ("arms_up", "t_pose"):  # raised sideways from the A-pose angle
        a0 = fp.a_pose_angle(rig)
        up = deg(150.0) if name == "arms_up" else deg(90.0)
        for s in "LR":
            rot[0, rig.index[f"upperarm01.{s}"]] = fp.arm_down_rotvec(rig, s, a0 - up)
    elif name == "knee_raise":        # standing on the right foot, left knee raised
        rot[0, rig.index["upperleg01.L"]] = deg(60.0) * rig.flex_axis("upperleg01.L")
        rot[0, rig.index["lowerleg01.L"]] = deg(85.0) * rig.flex_axis("lowerleg01.L", -fp.FRONT)
    elif name == "squat":             # half squat, arms forward for balance
        for s in "LR":
            rot[0, rig.index[f"upperleg01.{s}"]] = deg(70.0) * rig.flex_axis(f"upperleg01.{s}")
            rot[0, rig.index[f"lowerleg01.{s}"]] = deg(95.0) * rig.flex_axis(f"lowerleg01.{s}", -fp.FRONT)
            rot[0, rig.index[f"foot.{s}"]] = deg(25.0) * rig.flex_axis(f"foot.{s}", fp.UP)
            i = rig.index[f"upperarm01.{s}"]
            rot[0, i] = fp.compose(deg(70.0) * np.array([-1.0, 0.0, 0.0]), rot[0, i])
        rot[0, rig.index["spine04"]] = deg(20.0) * np.array([-1.0, 0.0, 0.0])
    else:
        raise KeyError(name)
    return rot


def limb_clearance(topo, body, rotations, geo, limbs):
    """Min signed distance (m) of the moved limbs' distal vertices to the rest of the posed
    skin (limbs: 'arms' or 'leg.L')."""
    pose = bd.Pose("tmp", body.name, rotations, bd.ground_root_translation(topo, body, rotations), False)
    V = bd.skin(topo, body, pose)
    P = topo.parts
    labels = topo.labels()
    if limbs == "arms":
        moved = [f"{p}.{s}" for s in "LR" for p in ("upperarm", "forearm", "hand")]
        ix = {n: i for i, n in enumerate(topo.bone_names)}
        idx = []
        for s in "LR":
            sh = body.bone_heads[ix[f"upperarm01.{s}"]]
            ulen = np.linalg.norm(body.bone_tails[ix[f"upperarm02.{s}"]] - sh)
            up = P[f"upperarm.{s}"]
            idx += [up[np.linalg.norm(body.rest[up] - sh, axis=1) > 0.45 * ulen], P[f"forearm.{s}"], P[f"hand.{s}"]]
    else:
        s = limbs[-1]
        moved = [f"{p}.{s}" for p in ("thigh", "shin", "foot")]
        th = P[f"thigh.{s}"]
        z = body.rest[th, 2]
        idx = [th[z < np.percentile(z, 50)], P[f"shin.{s}"], P[f"foot.{s}"]]
    # open at the limb's seam; the rim faces give no opinion (signs flip at an open border)
    surf = geo.open_surface(V, topo.polygons, labels, [topo.part_names.index(m) for m in moved])
    pts = V[np.concatenate(idx)]
    d, _, _ = surf.signed_distance(pts, max_dist=0.3)
    neg = np.flatnonzero(d < 0)
    if len(neg):
        # The sign of the nearest face's normal is wrong where the nearest point is on an
        # edge or a vertex between faces facing apart (measured: -234 mm on the very tall
        # thin body's squat, more than the limbs' length allows). A point is inside only
        # if ray parity says so on the closed body whose moved limbs are replaced by their
        # rest limbs moved 2 m away (the seams become thin tubes away from everything).
        rot0 = np.array(rotations, dtype=np.float64, copy=True)
        mparts = set(moved)
        rot0[:, [j for j, bp in enumerate(topo.bone_parts) if bp in mparts]] = 0.0
        V0 = bd.skin(topo, body, bd.Pose("r", body.name, rot0, pose.root_translation, False))
        Vt = V.copy()
        for m in moved:
            side = m.rsplit(".", 1)[1]
            away = ([2.0 if side == "L" else -2.0, 0.0, 0.0] if m.split(".")[0] in ("upperarm", "forearm", "hand")
                    else [0.0, 0.0, -2.0])
            Vt[P[m]] = V0[P[m]] + np.array(away)
        closed = geo.Surface(Vt, geo.tris_of(topo.polygons))
        outside = ~closed.inside(pts[neg])
        d[neg[outside]] = -d[neg[outside]]
    return float(d.min())


# --- contact poses: (base rotations, [(side, pick)]) ---------------------------------------

def contact_pose(rig, name, down, topo, body):
    P = topo.parts
    s = body.height / 1.73
    X, Y, Z = np.eye(3)
    base = fp.arms_down(rig, down)
    iR_up, iR_el = rig.index["upperarm01.R"], rig.index["lowerarm01.R"]

    def raise_r(forward=0.0, sideways=0.0, elbow=0.0):
        r = fp.compose(deg(forward) * -X, base[0, iR_up])
        r = fp.compose(deg(sideways) * Y, r)          # +Y raises the right (-X) arm sideways
        base[0, iR_up] = r
        base[0, iR_el] = fp.compose(deg(elbow) * rig.elbow_axis("R"), base[0, iR_el])

    def band(idx, V, lo, hi):
        z = V[idx, 2]
        t = (z - z.min()) / (z.max() - z.min())
        return idx[(t >= lo) & (t <= hi)]

    def knee(side, lean):
        return lambda V: _along(V, P[f"thigh.{side}"], P[f"shin.{side}"], 0.88, Z + lean * X)

    if name == "hand_on_hip":         # right palm on the side of the right hip, elbow out
        raise_r(sideways=20.0, elbow=60.0)
        return base, [("R", lambda V: (lambda b: b[np.argmin(V[b, 0])])(band(P["hips"], V, 0.6, 1.0)))]
    if name == "hand_on_chest":       # right palm on the left side of the chest
        def chest(V):
            idx = band(P["chest"], V, 0.3, 0.6)
            idx = idx[(V[idx, 0] > 0.04 * s) & (V[idx, 0] < 0.10 * s)]
            return idx[np.argmin(V[idx, 1])]
        return base, [("R", chest)]
    if name == "hand_on_head":        # right palm on top of the head
        raise_r(forward=60.0, sideways=30.0, elbow=60.0)
        return base, [("R", lambda V: P["head"][np.argmax(V[P["head"]] @ (Z - 0.3 * X))])]
    if name == "hand_on_cheek":       # right palm on the right cheek
        raise_r(forward=30.0, elbow=70.0)
        return base, [("R", lambda V: (lambda b: b[np.argmax(V[b] @ (-X - 0.7 * Y))])(band(P["head"], V, 0.3, 0.5)))]
    if name == "hand_on_opposite_thigh":  # standing, right palm on the front of the left thigh
        # issue 15: upright, the mid-thigh (0.55) is out of the right arm's reach except
        # through the belly (forearm 6.5-26 mm inside on all 5 bodies tried): the trunk
        # leans 20 deg forward and turns 15 deg to the left, the palm goes higher (0.3).
        # Forward is +X on spine04 (a bone above its head: -X, as first written, leaned it
        # 20 deg BACK, the head 0.21 m backward, the right shoulder 0.67 m from the target
        # at 0.4 for an arm of 0.61 m; forward and at 0.3 it is 0.57 m away: measured on
        # the average male; solved so: palm gap 6.0 mm, forearm 3.9 mm inside). Now 30 deg
        # forward and 20 deg left (0.53 m away): the arm hangs more in front of the belly.
        base[0, rig.index["spine04"]] = fp.compose(deg(30.0) * X, deg(20.0) * Z)
        return base, [("R", lambda V: _along(V, P["thigh.L"], P["shin.L"], 0.3, -Y - 0.4 * X))]
    if name == "hand_on_thigh":       # standing, right palm on the outer front of the right thigh
        return base, [("R", lambda V: _along(V, P["thigh.R"], P["shin.R"], 0.35, -X - 0.8 * Y))]
    if name == "hand_on_lower_back":  # right palm on the right side of the lower back
        def lower_back(V):
            idx = band(P["belly"], V, 0.0, 0.5)
            idx = idx[(V[idx, 0] < -0.02 * s) & (V[idx, 0] > -0.08 * s)]
            return idx[np.argmax(V[idx, 1])]       # the back faces +Y
        return base, [("R", lower_back)]
    if name in ("hands_clasped", "clapping"):
        # hand to hand: the left palm centre goes to a point on the midline (x = 0) facing
        # -X, then the right palm onto the left palm (two rounds). Clasped: in front of the
        # lower belly; clapping: in front of the chest, arms further out.
        part, t, ahead = (("belly", 0.3, 0.10) if name == "hands_clasped" else ("chest", 0.5, 0.22))
        palm_l = _palm_vertices(topo, body, "L")
        # The rest hands' thumbs are opposed: their tips stand 47.8 mm out of the palm
        # (beyond its centroid, along its normal; the fingers 7.4 mm, the heel 18.5 mm; the
        # average male): two palms cannot meet past them (the first runs: hands 7-19 mm
        # inside each other). The thumbs are turned into the palm plane, as when clapping.
        for side in "LR":
            j, r = _thumb_in(topo, body, side)
            base[0, j] = r

        def meet(V):
            idx = P[part]
            z = V[idx, 2]
            point = np.array([0.0015, V[idx, 1].min() - ahead * s, z.min() + t * (z.max() - z.min())])
            return point, X

        def onto_left(V):
            # the right palm centred on the left one along it, its nearest vertex touching
            # the left hand ("touch"), facing it firmly. A point target for the centre pulls
            # the palms' bulges (thenar, heel: 17 mm beyond the centroid) into each other;
            # a surface target picked as a left-palm vertex let the palm touch the back of
            # the hand (26.7 mm palm gap, the first definition)
            Q = V[palm_l]
            n = np.linalg.svd(Q - Q.mean(0), full_matrices=False)[2][2]
            return Q.mean(0), (n if n[0] < 0 else -n), "touch"
        return base, [("L", meet), ("R", onto_left)]
    if name == "legs_crossed":        # seated, the left ankle on the right thigh near its
        base = fp.sitting_legs(rig, base)   # knee ("figure four"), the palms on the thighs

        def top(side, frac, lean=0.0):
            return lambda V: _along(V, P[f"thigh.{side}"], P[f"shin.{side}"], frac, Z + lean * X)
        # (the first definition, the hollow of the left knee on the right thigh, cannot be
        # clean: fixtures_ik.AnkleIK). The right palm on the outer top of its thigh, away
        # from the left shin.
        return base, [("ankle.L", top("R", 0.8)), ("L", top("L", 0.45)), ("R", top("R", 0.3, -0.5))]
    if name in ("seated_hands_on_knees", "seated_hand_on_opposite_knee"):
        base = fp.sitting_legs(rig, base)
        if name == "seated_hands_on_knees":
            return base, [("L", knee("L", 0.0)), ("R", knee("R", 0.0))]
        # the trunk turns 20 deg toward the left knee and leans 10 deg forward (upright the
        # right shoulder is 0.57 m from it, the arm 0.61 m long; solved so on the average
        # male: palm gap 8.3 mm): 0.48 m. The palm on the top of the knee, as on the own
        # knees (on its inner top side, -0.3 X, the fingers met the knee first: palm gap
        # 6.5 mm with the turn, 8.3 mm without)
        base[0, rig.index["spine04"]] = fp.compose(deg(10.0) * X, deg(20.0) * Z)
        return base, [("R", knee("L", 0.0))]
    raise KeyError(name)


def _thumb_in(topo, body, side):
    """(bone index, rotation vector) turning the thumb (finger1-1, with its children) about
    its rest head so that its direction (head of finger1-1 to tail of finger1-3) lies in
    the plane of the palm (normal: ``ArmIK.palm_normal``)."""
    import fixtures_ik
    ix = {n: i for i, n in enumerate(topo.bone_names)}
    j = ix[f"finger1-1.{side}"]
    d = body.bone_tails[ix[f"finger1-3.{side}"]] - body.bone_heads[j]
    d = d / np.linalg.norm(d)
    n = fixtures_ik.ArmIK(topo, body, side, None).palm_normal
    d2 = d - (d @ n) * n
    d2 = d2 / np.linalg.norm(d2)
    axis = np.cross(d, d2)
    return j, np.arcsin(min(1.0, np.linalg.norm(axis))) * axis / max(np.linalg.norm(axis), 1e-12)


def _palm_vertices(topo, body, side):
    import fixtures_ik
    return fixtures_ik.ArmIK(topo, body, side, None).palm


def _along(V, idx, toward, frac, dirn):
    import fixtures_ik
    return fixtures_ik._along(V, idx, toward, frac, dirn)




# --- generation ----------------------------------------------------------------------------

def load_all():
    topo, _, rig = mf.load_written()
    names = [n for n in TUNING_BODIES + tuple(CHECK_BODIES) if (mf.out_dir(n) / f"body_{n}.npz").exists()]
    return topo, {n: bd.load_body(n) for n in names}, rig


def build_static(args, geo, log):
    if args.free:   # only these contact-free poses, on the bodies already written
        return build_free(args.free.split(","), geo, log)
    mpfb = fa_fetch(args)
    obj = mf.fa.Obj(mpfb / "3dobjs" / "base.obj")
    _, kept, joints, _ = mf.build_topology(mpfb, obj)
    for name, factors in CHECK_BODIES.items():
        rest, heads, tails = mf.build_body(mpfb, obj, kept, joints, factors)
        height = rest[:, 2].max() - rest[:, 2].min()
        mf.write(mf.out_dir(name) / f"body_{name}.npz", rest=rest.astype(np.float32),
                 bone_heads=heads.astype(np.float32), bone_tails=tails.astype(np.float32),
                 height=np.array(height), **{f"param_{k}": np.array(v) for k, v in factors.items()})
        log(f"body {name}: height {height:.3f} m")
    build_free(FREE_POSES, geo, log, with_static=True)


def build_free(free, geo, log, with_static=False):
    """Contact-free poses (and with ``with_static`` the new bodies' tuning-half static poses)."""
    topo, bodies, rig = load_all()
    down = float(np.load(bd._find(f"pose_{mf.REFERENCE}_arms_down.npz"))["arm_down_angle"])
    results = {}
    static = {"a_pose": rig.zeros(), "arms_down": fp.arms_down(rig, down),
              "walk": fp.gait(rig, "walk", down), "run": fp.gait(rig, "run", down)}
    for b in bodies.values():
        todo = dict(static) if with_static and b.name in CHECK_BODIES else {}
        todo.update({p: free_pose(rig, p, down) for p in free})
        for pname, rot in todo.items():
            info = {"arm_down_angle": down}
            if pname not in ("a_pose", "walk", "run"):
                limbs = {"knee_raise": ("leg.L",), "squat": ("leg.L", "leg.R", "arms")}.get(pname, ("arms",))
                c = (mf.arm_clearance(topo, b, rot, geo) if pname == "arms_down"
                     else min(limb_clearance(topo, b, rot, geo, lb) for lb in limbs))
                info["clearance_mm"] = 1000 * c
                ok = c >= CLEARANCE
                results[(b.name, pname)] = {"clearance_mm": 1000 * c, "clean": ok}
                log(f"{pname} {b.name}: clearance {1000 * c:.1f} mm {'clean' if ok else 'NOT CLEAN: dropped'}")
                if not ok:
                    continue
            mf.save_pose(topo, b, pname, rot, False, info)
    mf.record(results)


def fa_fetch(args):
    return mf.fa.fetch_assets(args.cache, args.wheel)


def solve_contact(args, geo, log):
    import fixtures_ik as ik
    topo, bodies, rig = load_all()
    down = float(np.load(bd._find(f"pose_{mf.REFERENCE}_arms_down.npz"))["arm_down_angle"])
    names = [n for n in args.bodies.split(",") if n in bodies]
    cache = _WarmCache(args.warm_cache)
    for pname in args.poses.split(","):
        x_ref = cache.get(pname)
        if x_ref is None and args.warm_from in bodies:
            x_ref = warm_from_solution(ik, topo, bodies[args.warm_from], rig, down, pname,
                                       args.crossed_first)
        for name in names:
            if name in TUNING_BODIES and pname in TUNING_POSES:
                continue   # the tuning half: make_fixtures.py solves it, never rewritten here
            try:
                x_ref = _solve_one(ik, topo, bodies[name], rig, geo, down, pname, x_ref, log,
                                   args.crossed_first)
                cache.put(pname, x_ref)
            except Exception as exc:   # log and go on: one bad case must not stop the batch
                log(f"{pname} {name} FAILED: {type(exc).__name__}: {exc}")


class _WarmCache:
    """Warm starts (the first clean solution's IK parameters per pose) kept in a JSON file
    between runs, so that a batch split over several processes or runs starts every body
    but the first from a solution, as one run in a row does (``--warm-cache``)."""

    def __init__(self, path):
        import json
        self.path = pathlib.Path(path) if path else None
        self.data = json.loads(self.path.read_text()) if self.path and self.path.exists() else {}

    def get(self, pose):
        x = self.data.get(pose)
        return None if x is None else {k: np.array(v) for k, v in x.items()}

    def put(self, pose, x_ref):
        import json
        if self.path is None or x_ref is None or pose in self.data:
            return
        if self.path.exists():   # another run may have added poses meanwhile
            self.data = dict(json.loads(self.path.read_text()), **self.data)
        self.data[pose] = {k: np.asarray(v).tolist() for k, v in x_ref.items() if v is not None}
        self.path.write_text(json.dumps(self.data))


_FREE_ARM = {}


def free_arm_angle(topo, body, rig, down):
    """The arms_down angle of a contact pose's arms before the IK (the arm not solved keeps
    it): the shared one, or on a body whose arms it puts into the trunk the largest angle
    that keeps them 8 mm clear (the arms_down rule). Only the obese female needs it (its
    arms_down is dropped: -11.6 mm): before, its one-arm contact poses had the free arm
    11 mm inside the hips, which the acceptance (solved arms only) did not see."""
    if body.name not in _FREE_ARM:
        import fixtures_geometry as geo
        angle = down
        if mf.arm_clearance(topo, body, fp.arms_down(rig, down), geo) < CLEARANCE:
            lo, hi = 0.0, down
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                ok = mf.arm_clearance(topo, body, fp.arms_down(rig, mid), geo) >= CLEARANCE
                lo, hi = (mid, hi) if ok else (lo, mid)
            angle = lo
        _FREE_ARM[body.name] = angle
    return _FREE_ARM[body.name]


def _definition(ik, topo, b, rig, down, pname, crossed_first):
    """(base rotations, targets, IK options, arms_crossed variants) of one contact case."""
    down = free_arm_angle(topo, b, rig, down)
    variants = [0]
    if pname in CONTACT_POSES:
        base, targets = contact_pose(rig, pname, down, topo, b)
        options = POSE_OPTIONS.get(pname)
    else:   # a tuning-half contact pose on a new body: the tuning half's definition
        base = fp.arms_down(rig, down)
        if pname == "sitting":
            base = fp.sitting_legs(rig, base)
        if pname == "arms_crossed":   # its target variants in turn, as in make_fixtures
            variants = list(range(crossed_first, len(ik.CROSSED_FRACS)))
        targets = ik.pose_targets(topo, b, pname, variants[0])
        options = ik.CROSSED_OPTIONS[variants[0]] if pname == "arms_crossed" else None
    return base, targets, options, variants


def warm_from_solution(ik, topo, b, rig, down, pname, crossed_first):
    """IK parameters that reproduce body ``b``'s stored solution of ``pname`` (a warm
    start for the other bodies, instead of a multi-start); None if it has none."""
    from scipy.spatial.transform import Rotation as R
    if pname not in bd.list_poses(b.name):
        return None
    rot = bd.load_pose(b.name, pname).rotations
    base, targets, _, _ = _definition(ik, topo, b, rig, down, pname, crossed_first)
    out = {}
    for side, _ in targets:
        k = ik.make_ik(topo, b, side, rig)

        def rel(j):
            return (R.from_rotvec(rot[0, j]) * R.from_rotvec(base[0, j]).inv()).as_rotvec()
        wrist = rel(k.b_wr) if isinstance(k, ik.LegIK) else rot[0, k.b_wr]
        out[side] = np.concatenate([rel(k.b_up), [rel(k.b_el) @ k.el_axis, rot[0, k.b_tw] @ k.tw_axis],
                                    wrist])
    return out


def _solve_one(ik, topo, b, rig, geo, down, pname, x_ref, log, crossed_first=0):
    """Solve, check and save one contact case; returns the warm start for the next body."""
    name = b.name
    t = time.time()
    base, targets, options, variants = _definition(ik, topo, b, rig, down, pname, crossed_first)

    def solve_pose(topo, b, pname, base, rig, geo, targets, x_init=None, options=None):
        out = ik.solve_pose(topo, b, pname, base, rig, geo, targets, x_init=x_init, options=options)
        if {side for side, _ in targets} == {"R"}:   # the free left hand touches nothing
            m = ik.measure(topo, b, "L", out[0], out[1], geo)
            out[2].update(free_hand_inside_L=m["hand_inside"], free_hand_depth_mm_L=m["hand_depth_mm"])
        return out
    rot, root, info, xs = solve_pose(topo, b, pname, base, rig, geo, targets, x_init=x_ref,
                                     options=options)
    clean = ik.is_clean(info)
    if not clean and x_ref is not None:   # the warm start fell into a bad minimum
        rot2, root2, info2, xs2 = solve_pose(topo, b, pname, base, rig, geo, targets,
                                             options=options)
        if ik.is_clean(info2) or ik.badness(info2) < ik.badness(info):
            rot, root, info, xs = rot2, root2, info2, xs2
        clean = ik.is_clean(info)
    if not clean and (options or {}).get("multistart") == "best":
        # the best start guess alone left it unclean: every guess (``multistart="full"``;
        # measured: it made legs_crossed clean on the child; hand_on_thigh on fat_male /
        # muscular_male stayed unclean, forearm 12.3 / 6.5 mm into the hip)
        rot2, root2, info2, xs2 = solve_pose(topo, b, pname, base, rig, geo, targets,
                                             options=dict(options, multistart="full"))
        log(f"  {pname} {name} every start guess: badness {ik.badness(info2):.1f} mm")
        if ik.is_clean(info2) or ik.badness(info2) < ik.badness(info):
            rot, root, info, xs = rot2, root2, info2, xs2
        clean = ik.is_clean(info)
    for v in variants[1:]:
        if clean:
            break
        targets = ik.pose_targets(topo, b, pname, v)
        rot2, root2, info2, xs2 = solve_pose(topo, b, pname, base, rig, geo, targets,
                                             options=ik.CROSSED_OPTIONS[v])
        log(f"  {pname} {name} variant {v}: badness {ik.badness(info2):.1f} mm")
        if ik.is_clean(info2) or ik.badness(info2) < ik.badness(info):
            rot, root, info, xs = rot2, root2, info2, xs2
        clean = ik.is_clean(info)
    if clean and x_ref is None:
        x_ref = xs
    angle = free_arm_angle(topo, b, rig, down)
    if angle != down:
        info["free_arm_down_deg"] = float(np.degrees(angle))
    info["solve_seconds"] = time.time() - t
    mf.record({(name, pname): dict(info, clean=clean)})
    log(f"{pname} {name} [{'clean' if clean else 'NOT CLEAN: dropped'}]: "
        + ", ".join(f"{k} {v:.1f}" for k, v in info.items()))
    if clean:
        mf.save_pose(topo, b, pname, rot, True, info, root=root)
    else:
        (mf.out_dir(name, pname) / f"pose_{name}_{pname}.npz").unlink(missing_ok=True)
    return x_ref


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--wheel", type=pathlib.Path, default=None)
    ap.add_argument("--cache", type=pathlib.Path, default=mf.fa.default_cache())
    ap.add_argument("--static", action="store_true")
    ap.add_argument("--contact", action="store_true")
    ap.add_argument("--free", help="with --static: only these contact-free poses (bodies kept)")
    ap.add_argument("--poses", default=",".join(TUNING_CONTACT + CONTACT_POSES),
                    help="contact poses (default: the tuning half's on the new bodies and the "
                         "new ones on every body)")
    ap.add_argument("--bodies", default=",".join(ALL_BODIES),
                    help="bodies, in the order solved (the first clean one warm-starts the rest)")
    ap.add_argument("--crossed-first", type=int, default=3,
                    help="first arms_crossed variant tried on the new bodies (fixtures_ik."
                         "CROSSED_FRACS; default: the issue-15 variant only)")
    ap.add_argument("--warm-cache", help="JSON file of warm starts shared between runs")
    ap.add_argument("--warm-from", default="average_male",
                    help="warm-start every body from this body's stored solution (if any)")
    args = ap.parse_args(argv)
    import fixtures_geometry as geo

    def log(msg):
        print(msg, flush=True)

    t0 = time.time()
    if args.static:
        build_static(args, geo, log)
    if args.contact:
        solve_contact(args, geo, log)
    log(f"done in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
