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
                 "hand_on_opposite_thigh", "seated_hands_on_knees", "seated_hand_on_opposite_knee")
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
    d, _, _ = surf.signed_distance(V[np.concatenate(idx)], max_dist=0.3)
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
        return base, [("R", lambda V: _along(V, P["thigh.L"], P["shin.L"], 0.55, -Y - 0.4 * X))]
    if name in ("seated_hands_on_knees", "seated_hand_on_opposite_knee"):
        base = fp.sitting_legs(rig, base)
        if name == "seated_hands_on_knees":
            return base, [("L", knee("L", 0.0)), ("R", knee("R", 0.0))]
        return base, [("R", knee("L", -0.3))]
    raise KeyError(name)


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
    for pname in args.poses.split(","):
        x_ref = None
        for name in names:
            try:
                x_ref = _solve_one(ik, topo, bodies[name], rig, geo, down, pname, x_ref, log)
            except Exception as exc:   # log and go on: one bad case must not stop the batch
                log(f"{pname} {name} FAILED: {type(exc).__name__}: {exc}")


def _solve_one(ik, topo, b, rig, geo, down, pname, x_ref, log):
    """Solve, check and save one contact case; returns the warm start for the next body."""
    name = b.name
    t = time.time()
    if pname in CONTACT_POSES:
        base, targets = contact_pose(rig, pname, down, topo, b)
    else:   # a tuning-half contact pose on a new body: the tuning half's definition
        base = fp.arms_down(rig, down)
        if pname == "sitting":
            base = fp.sitting_legs(rig, base)
        targets = ik.pose_targets(topo, b, pname)
    rot, root, info, xs = ik.solve_pose(topo, b, pname, base, rig, geo, targets, x_init=x_ref)
    clean = ik.is_clean(info)
    if not clean and x_ref is not None:   # the warm start fell into a bad minimum
        rot2, root2, info2, xs2 = ik.solve_pose(topo, b, pname, base, rig, geo, targets)
        if ik.is_clean(info2) or ik.badness(info2) < ik.badness(info):
            rot, root, info, xs = rot2, root2, info2, xs2
        clean = ik.is_clean(info)
    if clean and x_ref is None:
        x_ref = xs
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
    ap.add_argument("--poses", default=",".join(CONTACT_POSES))
    ap.add_argument("--bodies", default=",".join(("average_male", "fat_male") + tuple(CHECK_BODIES)))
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
