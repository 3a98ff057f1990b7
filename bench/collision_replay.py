# SPDX-License-Identifier: GPL-3.0-or-later
"""Every inside query of a mocap bake, recorded once and replayed on two checkouts.

    python bench/collision_replay.py BEFORE_DIR AFTER_DIR [--target fat_female]
                                     [--start 40] [--frames 12] [--rounds 4]

``bench/ab.py`` times whole bakes; on a shared 2-core machine their run-to-run noise
(+-20-50 %) hides a change of a tenth in the inside queries. This records every
``CollisionModel`` call of one bake by BEFORE's code (the snapshots and their reuse
included; the CMU walk as ``bench/run.py --mocap`` makes it, frames START.. of the clip
onto TARGET), then replays exactly that stream on BEFORE's and AFTER's ``CollisionModel``
alternately (before, after, after, before, ...), timing the thread's CPU (the queries are
single-threaded: BLAS threads and other processes do not count), and checks that every
answer is the same bit for bit (vertices, parts, depths, nearest points). Spread of the
after/before ratio on the shared machine: about +-5 % (the same code on both sides gave
0.95-1.05). Folders as for ``bench/ab.py``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
from importlib import import_module as imp

import bpy  # noqa: F401  (mathutils)
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from ab import clip_frames, load  # noqa: E402


def record(pkg, frames, target_name):
    """The bake's CollisionModel calls, in order: ("model", id, ignore, joint factor),
    ("snapshot", model, V, snap id), ("last", model, V, snap id or None),
    ("pen", model, V, parts, candidates, snap id or None, transforms, id of the snapshot a
    fresh call made)."""
    col = imp(pkg.__name__ + ".core.collision")
    body_data = imp(pkg.__name__ + ".core.body_data")
    cls = col.CollisionModel
    o_snap, o_last, o_pen = cls.snapshot, cls.last_snapshot, cls.penetrations
    events, models, snaps, depth = [], {}, {}, [0]

    def model(cm):
        if id(cm) not in models:
            models[id(cm)] = [len(models), cm, cm.ignore.copy()]
            events.append(("model", models[id(cm)][0], cm.ignore.copy(), cm.joint_radius_factor))
        elif not np.array_equal(models[id(cm)][2], cm.ignore):   # ignore_rest_overlaps set it
            models[id(cm)][2] = cm.ignore.copy()
            events.append(("ignore", models[id(cm)][0], cm.ignore.copy()))
        return models[id(cm)][0]

    def sid(snap):
        return snaps.setdefault(id(snap), (len(snaps), snap))[0]

    def snapshot(self, V):
        s = o_snap(self, V)
        if depth[0] == 0:
            events.append(("snapshot", model(self), np.array(V), sid(s)))
        return s

    def last_snapshot(self, V):
        s = o_last(self, V)
        events.append(("last", model(self), np.array(V), None if s is None else sid(s)))
        return s

    def penetrations(self, V, parts=None, candidates=None, snap=None, transforms=None):
        ev = None
        if depth[0] == 0:
            m = model(self)
            ev = ["pen", m, np.array(V), parts, None if candidates is None else np.array(candidates),
                  None if snap is None else sid(snap),
                  None if transforms is None else (np.array(transforms[0]), np.array(transforms[1])), None]
            events.append(ev)
        depth[0] += 1
        try:
            out = o_pen(self, V, parts, candidates, snap, transforms)
        finally:
            depth[0] -= 1
        if ev is not None and snap is None:
            ev[7] = sid(self._last)
        return out

    cls.snapshot, cls.last_snapshot, cls.penetrations = snapshot, last_snapshot, penetrations
    try:
        topo = body_data.load_topology()
        src, tgt = body_data.load_body("average_male"), body_data.load_body(target_name)
        imp(pkg.__name__ + ".core").transfer_animation(src.rest, frames, tgt.rest, topo.polygons, topo.parts,
                                                       topo.root)
    finally:
        cls.snapshot, cls.last_snapshot, cls.penetrations = o_snap, o_last, o_pen
    return events


def replay(pkg, events):
    """(thread CPU seconds, wall seconds, the answers) of the stream on pkg's CollisionModel."""
    col = imp(pkg.__name__ + ".core.collision")
    body_data = imp(pkg.__name__ + ".core.body_data")
    parts = imp(pkg.__name__ + ".core.parts")
    topo = body_data.load_topology()
    layout = parts.part_layout(topo.polygons, topo.parts, topo.root)
    models, snaps, out = {}, {}, []
    cpu, wall = time.thread_time(), time.perf_counter()
    for e in events:
        if e[0] == "model":
            models[e[1]] = col.CollisionModel(layout, e[3])
            models[e[1]].ignore = e[2].copy()
        elif e[0] == "ignore":
            models[e[1]].ignore = e[2].copy()
            models[e[1]]._last = None
        elif e[0] == "snapshot":
            snaps[e[3]] = models[e[1]].snapshot(e[2])
        elif e[0] == "last":
            s = models[e[1]].last_snapshot(e[2])
            if e[3] is not None:
                snaps[e[3]] = s
        else:
            _, m, V, prts, cand, s, tr, made = e
            out.append(models[m].penetrations(V, prts, cand, None if s is None else snaps[s], tr))
            if made is not None:
                snaps[made] = models[m]._last
    return time.thread_time() - cpu, time.perf_counter() - wall, out


def same(a, b):
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("vertex", "part", "depth", "nearest"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--target", default="fat_female")
    ap.add_argument("--start", type=int, default=40, help="first frame of the clip (30 fps)")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)
    before, after = load(args.before, "cst_before"), load(args.after, "cst_after")
    frames = clip_frames(before, "average_male")[args.start:args.start + args.frames]
    events = record(before, frames, args.target)
    queries = sum(e[0] == "pen" for e in events)
    moved = sum(e[0] == "pen" and e[6] is not None for e in events)
    times = {"before": [], "after": []}
    answers = {}
    for r in range(args.rounds):
        order = (("before", before), ("after", after)) if r % 2 == 0 else (("after", after), ("before", before))
        for label, pkg in order:
            cpu, wall, answers[label] = replay(pkg, events)
            times[label].append(cpu)
            print(f"{label}: thread CPU {cpu:.3f} s, wall {wall:.3f} s, load {os.getloadavg()[0]:.1f}",
                  file=sys.stderr, flush=True)
    differ = [i for i, (a, b) in enumerate(zip(answers["before"], answers["after"])) if not same(a, b)]
    b, a = np.median(times["before"]), np.median(times["after"])
    n = len(frames)
    print(f"{args.target}, frames {args.start}-{args.start + n - 1}: {queries} queries ({moved} on moved "
          f"surfaces); thread CPU median of {args.rounds}: before {b:.3f} s ({b / n:.4f} s/frame), after "
          f"{a:.3f} s ({a / n:.4f} s/frame), after/before {a / b:.2f}; answers differ in {len(differ)} of "
          f"{queries} queries{' (first: %d)' % differ[0] if differ else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
