# SPDX-License-Identifier: GPL-3.0-or-later
"""What a warm mocap frame's solve does: outer iterations, rigid steps and their trials,
inside queries, local contact rounds, resolve-loop passes, and which of them changed it.

    python bench/frame_work.py CHECKOUT [--targets fat_male,child,fat_female] [--frames N]
                               [--json out.json]

CHECKOUT is an extension folder (this worktree, or ``git worktree add /tmp/x main``),
imported under its own name (as ``bench/ab.py``). The input is the CMU walk as
``bench/run.py --mocap`` makes it; the bake is ``transfer_animation`` with its defaults.
The solver's functions are wrapped (counted and timed, results unchanged), per frame:

- ``minimize`` calls (the first warm call plus the resolve loop's passes) and their
  iterations; the resolve passes' depth before and after;
- ``contact_solve`` calls by caller (loop, separation push-out, volume push-out,
  untangling), their Gauss-Newton steps, trials (one inside query on moved surfaces
  each) and accepted steps; calls that moved nothing;
- ``local_contact_solve`` calls, rounds run, and calls whose state came back unchanged;
- inside queries (``CollisionModel.penetrations``): fresh (new surfaces, cached answers
  not counted) and on moved snapshots (the trials).
Frame 0 (the cold start) is left out of the per-frame statistics.
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import ab  # noqa: E402  (load, clip_frames)


class Counter:
    def __init__(self):
        self.reset()

    def reset(self):
        self.frames = []
        self.cur = collections.Counter()
        self.stack = []
        self.trace = []
        self.in_cs = False

    def add(self, key, k=1):
        self.cur[key] += k

    def close_frame(self, t):
        self.cur["frame"] = t
        self.cur["trace"] = self.trace
        self.frames.append(dict(self.cur))
        self.cur = collections.Counter()
        self.trace = []


def instrument(pkg, C):
    from importlib import import_module as imp

    mf = imp(pkg.__name__ + ".core.minimize_fast")
    coll = imp(pkg.__name__ + ".core.collision")
    anim = imp(pkg.__name__ + ".core.animation")

    orig_pen = coll.CollisionModel.penetrations

    def penetrations(self, vertices, parts=None, candidates=None, snap=None, transforms=None):
        if snap is not None:
            C.add("q_trial")
        elif parts is None and candidates is None:
            last = self._last
            V = np.asarray(vertices, dtype=np.float64)
            if not (last is not None and "pen" in last and np.array_equal(last["V"], V)):
                C.add("q_fresh")
                C.add("q_fresh@" + (C.stack[-1] if C.stack else "other"))
            else:
                C.add("q_cached")
        t0 = time.perf_counter()
        out = orig_pen(self, vertices, parts, candidates, snap, transforms)
        C.add("t_queries", time.perf_counter() - t0)
        return out

    coll.CollisionModel.penetrations = penetrations

    orig_cs = mf.contact_solve

    def contact_solve(model, V, s, steps, exact=True, attract=True, ground_boost=None, pen=None,
                      creases=False, **kw):
        where = C.stack[-1] if C.stack else "other"
        tag = "cs@" + where
        C.add(tag)
        q0 = C.cur["q_trial"]
        t0 = time.perf_counter()
        C.stack.append("contact")
        rec = {"phase": where, "steps": []}
        if pen is not None:
            rec["depth0_mm"] = mf._worst_depth(model, V, pen, s) * 1000.0
        C.trace.append(rec)
        C.in_cs = True
        try:
            V2, pen2 = orig_cs(model, V, s, steps, exact, attract, ground_boost, pen, creases, **kw)
        finally:
            C.stack.pop()
            C.in_cs = False
        rec["depth1_mm"] = mf._worst_depth(model, V2, pen2, s) * 1000.0
        rec["moved_mm"] = float(np.abs(V2 - V).max()) * 1000.0
        C.add("t_contact", time.perf_counter() - t0)
        C.add(tag + "_trials", C.cur["q_trial"] - q0)
        moved = float(np.abs(V2 - V).max()) if V2 is not V else 0.0
        if moved == 0.0:
            C.add(tag + "_idle")
        return V2, pen2

    mf.contact_solve = contact_solve

    orig_value = mf._contact_value

    def _contact_value(model, V, pen, s, no_attract=None, ground_boost=None):
        f1 = orig_value(model, V, pen, s, no_attract, ground_boost)
        if C.trace is not None and C.trace[-1]["steps"]:
            C.trace[-1]["steps"][-1]["f1"].append(f1)
        return f1

    mf._contact_value = _contact_value

    cls = anim.PinnedEnergyModel
    orig_res = cls.contact_residuals

    def contact_residuals(self, V, pen, *a, **kw):
        r, J, c = orig_res(self, V, pen, *a, **kw)
        if kw.get("jacobian", True) and C.trace is not None and C.in_cs:
            C.trace[-1]["steps"].append({"f0": float(r @ r), "f1": []})
        return r, J, c

    cls.contact_residuals = contact_residuals

    orig_local = mf.local_contact_solve

    def local_contact_solve(model, V, s, pen=None, **kw):
        C.add("local")
        C.stack.append("local")
        t0 = time.perf_counter()
        q0 = C.cur["q_fresh"]
        try:
            V2, pen2 = orig_local(model, V, s, pen, **kw)
        finally:
            C.stack.pop()
        C.add("t_local", time.perf_counter() - t0)
        C.add("local_rounds", C.cur["q_fresh"] - q0)   # one fresh query per round run
        d = float(np.abs(V2 - V).max()) if V2 is not V else 0.0
        C.add("local_moved_mm", d * 1000.0)
        if len(model.pairs):
            dist = model.pair_distances(V2)
            C.add("local_pairs", len(dist))
            C.add("local_pairs_unkept", int(np.sum(dist > model.threshold)))
            C.add("local_pairs_beyond_reach", int(np.sum(dist > model.threshold + s.local_reach)))
            C.add("local_end_depth_mm", mf._worst_depth(model, V2, pen2, s) * 1000.0)
        if d == 0.0:
            C.add("local_idle")
        return V2, pen2

    mf.local_contact_solve = local_contact_solve

    def timed(mod, name):
        orig = getattr(mod, name)

        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return orig(*a, **kw)
            finally:
                C.add("t_" + name, time.perf_counter() - t0)
                C.add("n_" + name)

        setattr(mod, name, wrapper)

    for name in ("_shape_step", "_set_volumes", "heal_seams"):
        timed(mf, name)
    for name in ("_cold_start", "_planted_start"):
        timed(anim, name)
    wcls = imp(pkg.__name__ + ".core.warm_start").WarmStart
    orig_call = wcls.__call__

    def warm_call(self, *a, **kw):
        t0 = time.perf_counter()
        try:
            return orig_call(self, *a, **kw)
        finally:
            C.add("t_warm_start", time.perf_counter() - t0)

    wcls.__call__ = warm_call
    ecls = imp(pkg.__name__ + ".core.energy").EnergyModel
    orig_en = ecls.energies

    def energies(self, V, penetrations=None):
        t0 = time.perf_counter()
        try:
            return orig_en(self, V, penetrations)
        finally:
            C.add("t_energies", time.perf_counter() - t0)
            C.add("n_energies")

    ecls.energies = energies

    orig_min = mf.minimize

    def minimize(model, V0, settings, on_iteration=None, progress=None):
        C.add("minimize")
        t0 = time.perf_counter()
        if C.cur["minimize"] == 1 and hasattr(model, "pin_distances"):
            # the warm start as it enters the solve (the query is the one minimize asks first)
            model.collision.set_ray_frame(V0)
            C.stack.append("probe")
            q = C.cur["q_fresh"]
            pen0 = model.collision.penetrations(V0)
            C.cur["q_fresh"] = q   # the probe is not the solve's (minimize asks it again)
            C.stack.pop()
            C.cur["start_depth_mm"] = mf._worst_depth(model, np.asarray(V0, float), pen0, settings) * 1000.0
            pd = model.pin_distances(np.asarray(V0, float))
            C.cur["start_pin_max_mm"] = float(pd.max()) * 1000.0 if len(pd) else 0.0
            C.cur["start_kept"] = float(np.mean(model.pair_distances(V0) <= model.threshold)) if len(
                model.pairs) else 1.0
        C.stack.append("min")
        try:
            V, hist, it = orig_min(model, V0, settings, on_iteration, progress)
        finally:
            C.stack.pop()
        C.add("t_minimize", time.perf_counter() - t0)
        C.add("iterations", it)
        C.add("min_moved_mm", float(np.abs(V - V0).max()) * 1000.0)
        h = [e["total"] for e in hist]
        C.cur.setdefault("energies", [])
        C.cur["energies"] = C.cur["energies"] + [[{k: float(v) for k, v in e.items()} for e in hist]]
        C.cur.setdefault("totals", [])
        C.cur["totals"] = C.cur["totals"] + [h]
        return V, hist, it

    mf.minimize = minimize

    # which phase of minimize a contact_solve belongs to: the loop's calls pass
    # steps=contact_steps and exact=(last); the push-outs pass steps=1, attract flag, creases=True;
    # untangling passes steps=1, exact=True, pen, creases False
    orig_cs2 = mf.contact_solve

    def contact_solve_tagged(model, V, s, steps, exact=True, attract=True, ground_boost=None, pen=None,
                             creases=False, **kw):
        phase = "loop" if steps == s.contact_steps and steps != 1 else (
            "push" if creases else "untangle")
        C.stack.append(phase)
        try:
            return orig_cs2(model, V, s, steps, exact, attract, ground_boost, pen, creases, **kw)
        finally:
            C.stack.pop()

    mf.contact_solve = contact_solve_tagged

    orig_deep = anim._deepest

    def _deepest(model, V, energies, depth):
        d = orig_deep(model, V, energies, depth)
        C.cur.setdefault("deep_mm", [])
        C.cur["deep_mm"] = C.cur["deep_mm"] + [d * 1000.0]
        return d

    anim._deepest = _deepest


def run(folder, targets, frames_n, name="cst_probe"):
    pkg = ab.load(folder, name)
    frames = ab.clip_frames(pkg, "average_male")[:frames_n]
    from importlib import import_module as imp
    core = imp(name + ".core")
    body_data = imp(name + ".core.body_data")
    metrics = imp(name + ".core.metrics")
    topo = body_data.load_topology()
    src = body_data.load_body("average_male")
    source_jitter = metrics.jitter(frames)
    out = {}
    C = Counter()
    instrument(pkg, C)
    for target in targets:
        C.reset()
        tgt = body_data.load_body(target)

        def progress(t, f):
            C.close_frame(t)
            return False

        t0 = time.perf_counter()
        res = core.transfer_animation(src.rest, frames, tgt.rest, topo.polygons, topo.parts, topo.root,
                                      progress=progress)
        wall = time.perf_counter() - t0
        ev = metrics.Evaluator(tgt.rest, topo.polygons, topo.parts, topo.root)
        rows = [ev(f) for f in res.frames]
        seq = metrics.sequence_metrics(res.frames)
        out[target] = {"frames": C.frames[1:], "seconds": res.seconds.tolist(), "wall": wall,
                       "quality": {"depth_mm": max(r["max_depth_mm"] for r in rows),
                                   "volume_percent": max(r["volume_error_max_percent"] for r in rows),
                                   "over": int(sum(r["max_depth_mm"] > 2 or r["volume_error_max_percent"] > 2
                                                   for r in rows)),
                                   "skating_mm": seq["foot_skating_mm_per_frame"],
                                   "jitter_ratio": seq["jitter_mm_per_frame2"] / source_jitter}}
        print(summary(target, out[target]), flush=True)
    return out


def summary(target, r):
    F = r["frames"]
    keys = sorted({k for f in F for k, v in f.items() if isinstance(v, (int, float))} - {"frame"})
    lines = [f"{target}: {len(F)} warm frames, median {np.median(r['seconds'][1:]):.3f} s/frame, "
             f"quality {json.dumps(r['quality'])}"]
    for k in keys:
        v = np.array([f.get(k, 0) for f in F], dtype=float)
        lines.append(f"  {k:28s} mean {v.mean():9.3f}  median {np.median(v):8.3f}  max {v.max():9.3f}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkout")
    ap.add_argument("--targets", default="fat_male,child,fat_female")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import bpy  # noqa: F401  (mathutils)
    out = run(args.checkout, args.targets.split(","), args.frames)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
