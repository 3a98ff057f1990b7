# SPDX-License-Identifier: GPL-3.0-or-later
"""Two checkouts side by side in one process: the CMU walk's bake, before and after a change.

    python bench/ab.py BEFORE_DIR AFTER_DIR [--targets fat_male,child,fat_female]
                       [--frames N] [--rounds R] [--json out.json]

BEFORE_DIR and AFTER_DIR are extension folders (e.g. ``git worktree add /tmp/before main``);
each is imported under its own package name, so both run on the same machine moment,
alternating (before, after, after, before, ...), on the same input frames: the shipped CMU
walk as ``bench/run.py --mocap`` makes it (Load Motion's retarget onto the average male),
onto each target. Reported per target and checkout: median solve seconds per frame
(``AnimationResult.seconds``), wall and CPU seconds of the whole call per frame
(``time.process_time``: comparable under load), the load average, and how far the results
differ (max vertex distance, and the bench's worst depth / part volume / skating / jitter).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pathlib
import sys
import time

import bpy  # noqa: F401  (mathutils)
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def load(folder, name):
    init = pathlib.Path(folder).resolve() / "__init__.py"
    spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[name] = pkg
    spec.loader.exec_module(pkg)
    return pkg


def clip_frames(pkg, body_name, fps=30):
    from importlib import import_module as imp

    body_data = imp(pkg.__name__ + ".core.body_data")
    mocap = imp(pkg.__name__ + ".core.mocap")
    bone_maps = imp(pkg.__name__ + ".core.bone_maps")
    clip = imp(pkg.__name__ + ".operators.motion").read_clip(HERE.parent / "data" / "mocap" / "cmu_12_01_walk.bvh")
    body = body_data.load_body(body_name)
    data = body_data.load_rig("cmu_mb")
    rig = mocap.Rig(data.bone_names, data.bone_parents, data.heads[body.name], data.tails[body.name])
    bone_map = bone_maps.map_bones(clip.joints, rig.names)
    m = mocap.retarget(clip, rig, bone_map, fps)
    # as bench/run.py's mocap_frames (Load Motion): the hands kept out of the body
    mesh = imp(pkg.__name__ + ".core.mesh")
    normals = mesh.vertex_normals(body.rest, mesh.triangulate(body_data.load_topology().polygons))
    mocap.clear_arms(rig, m, bone_map, body.rest, data.weights, normals)
    soles = np.flatnonzero(body.rest[:, 2] < body.rest[:, 2].min() + 0.02)
    mocap.ground(rig, m, body.rest[soles], data.weights[soles].toarray())
    return mocap.pose_points(rig, m, body.rest, data.weights)


def run_one(pkg, frames, target_name):
    from importlib import import_module as imp

    core = imp(pkg.__name__ + ".core")
    body_data = imp(pkg.__name__ + ".core.body_data")
    topo = body_data.load_topology()
    src, tgt = body_data.load_body("average_male"), body_data.load_body(target_name)
    load0 = os.getloadavg()[0]
    wall, cpu = time.perf_counter(), time.process_time()
    res = core.transfer_animation(src.rest, frames, tgt.rest, topo.polygons, topo.parts, topo.root)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return res, {"median_s_per_frame": float(np.median(res.seconds)), "wall_s_per_frame": wall / len(frames),
                 "cpu_s_per_frame": cpu / len(frames), "load": (load0 + os.getloadavg()[0]) / 2,
                 "iterations_mean": float(np.mean(res.iterations))}


def quality(pkg, frames, result, target_name, source_jitter):
    from importlib import import_module as imp

    metrics = imp(pkg.__name__ + ".core.metrics")
    body_data = imp(pkg.__name__ + ".core.body_data")
    topo = body_data.load_topology()
    ev = metrics.Evaluator(body_data.load_body(target_name).rest, topo.polygons, topo.parts, topo.root)
    rows = [ev(f) for f in result]
    seq = metrics.sequence_metrics(result)
    return {"depth_mm": max(r["max_depth_mm"] for r in rows),
            "depth_far_mm": max(r["max_depth_nonadjacent_mm"] for r in rows),
            "ground_mm": max(r["ground_depth_mm"] for r in rows),
            # the per-frame bounds, as bench/run.py counts them
            "frames_over": int(sum(r["volume_error_max_percent"] > 2.0 or r["max_depth_mm"] > 2.0 for r in rows)),
            "volume_percent": max(r["volume_error_max_percent"] for r in rows),
            "skating_mm": seq["foot_skating_mm_per_frame"],
            "jitter_ratio": seq["jitter_mm_per_frame2"] / source_jitter}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--targets", default="fat_male,child,fat_female")
    ap.add_argument("--frames", type=int, default=None, help="first N frames of the clip (default all)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    before, after = load(args.before, "cst_before"), load(args.after, "cst_after")
    frames = clip_frames(after, "average_male")[:args.frames]
    from importlib import import_module as imp
    source_jitter = imp("cst_after.core.metrics").jitter(frames)
    out = {"frames": len(frames), "rounds": args.rounds, "targets": {}}
    for target in args.targets.split(","):
        runs = {"before": [], "after": []}
        results = {}
        for r in range(args.rounds):
            order = (("before", before), ("after", after)) if r % 2 == 0 else (("after", after), ("before", before))
            for label, pkg in order:
                res, t = run_one(pkg, frames, target)
                runs[label].append(t)
                results[label] = np.asarray(res.frames)
                print(f"{target} {label}: {json.dumps(t)}", file=sys.stderr, flush=True)
        diff = float(np.linalg.norm(results["before"] - results["after"], axis=2).max())
        row = {label: {k: float(np.median([t[k] for t in ts])) for k in ts[0]} for label, ts in runs.items()}
        for label, pkg in (("before", before), ("after", after)):
            row[label].update(quality(pkg, frames, results[label], target, source_jitter))
        row["max_vertex_difference_mm"] = diff * 1000.0
        row["frames"] = len(frames)
        row["ratio_median"] = row["after"]["median_s_per_frame"] / row["before"]["median_s_per_frame"]
        row["ratio_cpu"] = row["after"]["cpu_s_per_frame"] / row["before"]["cpu_s_per_frame"]
        out["targets"][target] = row
        print(json.dumps({target: row}), flush=True)
    print("| target | checkout | median s/frame | wall s/frame | CPU s/frame | load | depth mm | ground mm "
          "| vol % | skate mm/f | jitter ratio | frames over |")
    print("|---" * 12 + "|")
    for target, row in out["targets"].items():
        for label in ("before", "after"):
            m = row[label]
            print(f"| {target} | {label} | {m['median_s_per_frame']:.3f} | {m['wall_s_per_frame']:.3f} | "
                  f"{m['cpu_s_per_frame']:.3f} | {m['load']:.1f} | {m['depth_mm']:.1f} | {m['ground_mm']:.1f} | "
                  f"{m['volume_percent']:.2f} | {m['skating_mm']:.2f} | {m['jitter_ratio']:.2f} | "
                  f"{m['frames_over']} of {row['frames']} |")
        print(f"| {target} | after/before | {row['ratio_median']:.2f} | | {row['ratio_cpu']:.2f} | | "
              f"max vertex difference {row['max_vertex_difference_mm']:.2f} mm | | | | | |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
