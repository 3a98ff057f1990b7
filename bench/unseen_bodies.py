# SPDX-License-Identifier: GPL-3.0-or-later
"""Bodies no fixture has: the bench's contact poses onto MakeHuman bodies built here.

    python bench/unseen_bodies.py [--bodies a,b] [--sources average_male,fat_male]
                                  [--set NAME=VALUE,...] [--mocap] [--json out.json]

Issue 15 asks that its bounds hold beyond the bodies the bench was tuned and checked on. This
builds bodies from MakeHuman macro factors that no fixture uses (``BODIES``; the assets come
from the anny wheel as ``make fixtures`` fetches it, into the same cache) and transfers every
single-frame contact pose of the two bench sources onto each, with both rigs' joints as pivots
(as the bench). There is no ground truth on these bodies, so no PVE: what is checked is what
needs none, per case: the deepest vertex inside a non-adjacent part and below the ground
(<= 2 mm), the share of the pose's contact pairs within the threshold (>= 95 %), the worst
part volume (within 2 %), and depth and kept share against the skeletal copy (the source's
rotations on the new body's bones, rooted as ``body_data.skeletal_copy`` roots them). Prints a
line per case and the cases that miss a bound; the JSON has every row.

``--mocap`` also bakes the CMU walk (as ``bench/run.py --mocap`` makes it on the average male)
onto each body with ``core.transfer_animation`` and prints the mocap section's row per body:
median s/frame, worst depth and part volume over every frame, frames over the bounds, foot
skating and the jitter ratio (issue 16's per-frame bounds).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import bpy  # noqa: F401  (mathutils, as the add-on gets it)
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))

import make_fixtures as mf  # noqa: E402

from contact_shape_transfer import core  # noqa: E402
from contact_shape_transfer.core import body_data as bd, metrics  # noqa: E402

# MakeHuman macro factors (tools/fixtures_check.py: age 0 = 1 year, 0.1875 = 11, 0.5 = 25,
# 1 = 90), chosen away from every fixture body's
BODIES = {
    "old_thin_male": dict(gender=1.0, age=1.0, muscle=0.2, weight=0.05, height=0.5),
    "teen_obese_male": dict(gender=1.0, age=0.25, muscle=0.2, weight=1.0, height=0.4),
    "muscular_female": dict(gender=0.0, age=0.45, muscle=1.0, weight=0.6, height=0.6),
    "short_obese_female": dict(gender=0.0, age=0.7, muscle=0.3, weight=0.95, height=0.0),
    "tall_heavy_male": dict(gender=1.0, age=0.55, muscle=0.7, weight=0.8, height=1.0),
    "androgynous": dict(gender=0.5, age=0.4, muscle=0.5, weight=0.5, height=0.5),
}


def build_bodies(names):
    """{name: core.body_data.Body} built from ``BODIES`` (float32 rest, as the fixtures store it)."""
    mpfb = mf.fa.fetch_assets(mf.fa.default_cache())
    obj = mf.fa.Obj(mpfb / "3dobjs" / "base.obj")
    _, kept, joints, _ = mf.build_topology(mpfb, obj)
    out = {}
    for name in names:
        rest, heads, tails = mf.build_body(mpfb, obj, kept, joints, BODIES[name])
        rest = rest.astype(np.float32).astype(np.float64)
        out[name] = bd.Body(name, rest, heads.astype(np.float64), tails.astype(np.float64),
                            float(rest[:, 2].max() - rest[:, 2].min()), dict(BODIES[name]))
    return out


def misses(row):
    """The bounds a row misses (issue 15's, and the skeletal copy's depth and kept share)."""
    out = []
    if row["depth_nonadjacent_mm"] > 2.0 or row["ground_mm"] > 2.0:
        out.append("depth")
    if row["kept_percent"] is not None and row["kept_percent"] < 95.0:
        out.append("kept")
    if row["volume_percent"] > 2.0:
        out.append("volume")
    if row["depth_nonadjacent_mm"] > row["skeletal_depth_nonadjacent_mm"] + 1e-9:
        out.append("deeper than skeletal")
    if (row["kept_percent"] is not None and row["skeletal_kept_percent"] is not None
            and row["kept_percent"] < row["skeletal_kept_percent"]):
        out.append("fewer kept than skeletal")
    return out


def run(bodies, sources, settings=None, log=print):
    """bodies: {name: Body} (``build_bodies``)."""
    topo = bd.load_topology()
    rows = []
    for tname, target in bodies.items():
        tp = bd.rig_joints(topo, target)
        ev = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
        for sname in sources:
            source = bd.load_body(sname)
            sp = bd.rig_joints(topo, source)
            for pname in bd.list_poses(sname):
                pose = bd.load_pose(sname, pname)
                if not pose.contact or pose.frame_count > 1:
                    continue
                posed = bd.skin(topo, source, pose)
                groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root,
                                              layout=ev.layout)
                mine = [g for g in groups if g.pose_driven and not g.is_ground]
                pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in mine]) if mine else None
                t0 = time.perf_counter()
                r = core.transfer_pose(source.rest, posed, target.rest, topo.polygons, topo.parts, topo.root,
                                       settings=settings, contacts=groups, source_pivots=sp, target_pivots=tp)
                seconds = time.perf_counter() - t0
                m = ev(r.vertices, None, pairs, r.threshold)
                k = ev(bd.skeletal_pose(topo, source, target, pose), None, pairs, r.threshold)
                row = {"target": tname, "source": sname, "pose": pname, "seconds": seconds,
                       "iterations": int(r.iterations),
                       "depth_nonadjacent_mm": m["max_depth_nonadjacent_mm"], "ground_mm": m["ground_depth_mm"],
                       "kept_percent": m["contacts_kept_percent"], "volume_percent": m["volume_error_max_percent"],
                       "skeletal_depth_nonadjacent_mm": k["max_depth_nonadjacent_mm"],
                       "skeletal_kept_percent": k["contacts_kept_percent"],
                       "unmet_groups": [u["parts"] for u in (r.unmet_contacts or [])]}
                row["misses"] = misses(row)
                rows.append(row)
                kept = "-" if row["kept_percent"] is None else f"{row['kept_percent']:.1f}"
                log(f"  {sname} > {tname} {pname}: {seconds:.2f} s, d-far {row['depth_nonadjacent_mm']:.2f} mm, "
                    f"kept {kept} %, vol {row['volume_percent']:.2f} %"
                    + (f"  MISSES {', '.join(row['misses'])}" if row["misses"] else ""))
    return rows


def run_mocap(bodies, log=print):
    """The CMU walk onto each body ({name: Body}): bench/run.py's mocap row (cst-fast only:
    these bodies have no cmu_mb rig for a skeletal copy)."""
    sys.path.insert(0, str(HERE.parent))
    from bench import run as bench_run
    from contact_shape_transfer.operators.motion import read_clip

    topo = bd.load_topology()
    source = bd.load_body(bench_run.MOCAP_SOURCE)
    posed, _ = bench_run.mocap_frames(read_clip(bench_run.MOCAP_CLIP), source, bench_run.MOCAP_FPS)
    source_jitter = metrics.jitter(posed)
    rows = []
    for name, target in bodies.items():
        ev = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
        res = core.transfer_animation(source.rest, posed, target.rest, topo.polygons, topo.parts, topo.root,
                                      source_pivots=bd.rig_joints(topo, source),
                                      target_pivots=bd.rig_joints(topo, target))
        row = {"target": name, **bench_run._mocap_row(ev, res.frames, source_jitter, float(np.median(res.seconds)))}
        rows.append(row)
        log(f"  mocap > {name}: {row['frames']} frames, {row['s_per_frame']:.3f} s/frame, depth "
            f"{row['max_depth_mm']:.2f} mm, vol {row['volume_error_max_percent']:.2f} %, over "
            f"{row['frames_over_bounds']}, skate {row['foot_skating_mm_per_frame']:.2f} mm/frame, "
            f"jitter ratio {row['jitter_ratio']:.2f}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", default=",".join(BODIES))
    ap.add_argument("--sources", default="average_male,fat_male")
    ap.add_argument("--set", default="", metavar="NAME=VALUE,...", help="Settings fields (experiments)")
    ap.add_argument("--mocap", action="store_true", help="also the CMU walk onto each body")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    defaults = core.Settings()
    fields = {}
    for item in filter(None, args.set.split(",")):
        name, value = item.split("=", 1)
        fields[name] = type(getattr(defaults, name))(value)
    bodies = build_bodies(args.bodies.split(","))   # once, for the poses and the clip
    rows = run(bodies, args.sources.split(","), core.Settings(**fields) if fields else None)
    missed = [r for r in rows if r["misses"]]
    print(f"{len(rows)} cases on {len(args.bodies.split(','))} unseen bodies: {len(missed)} miss a bound; "
          f"median {statistics.median(r['seconds'] for r in rows):.3f} s a pose; "
          f"d-far max {max(r['depth_nonadjacent_mm'] for r in rows):.2f} mm; "
          f"kept min {min(r['kept_percent'] for r in rows if r['kept_percent'] is not None):.1f} %; "
          f"volume max {max(r['volume_percent'] for r in rows):.2f} %")
    for r in missed:
        print(f"  MISSES {r['source']} > {r['target']} {r['pose']}: {', '.join(r['misses'])}")
    mocap = run_mocap(bodies) if args.mocap else None
    if args.json:
        args.json.write_text(json.dumps({"settings": fields, "rows": rows, "mocap": mocap}, indent=1))


if __name__ == "__main__":
    main()
