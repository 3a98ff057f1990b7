# SPDX-License-Identifier: GPL-3.0-or-later
"""Cross-topology measurements (issue #13): fit, binding, transfer onto the character's mesh.

    .venv/blender-5.0.1/bin/python bench/topology.py [--remeshed fat_male_subdiv,child_subdiv_decimate]
        [--poses hand_on_belly,hand_on_shoulder,sitting] [--sources fat_female_decimate]
        [--output file.json]

Also a section of ``bench/run.py`` (``--topology with|only|none``): ``run_section`` and
``format_section``.

Targets of another topology. Template: the average male's rest mesh (the source). For
each remeshed body (``tests/data/remesh_*.npz``): the fit (time, surface distance both
ways, correspondence error, fingers apart), the binding (time, far vertices, evaluation
time per frame: median of 15, CPU and wall), and for each contact pose the transfer on
the fitted template driven onto the character's own mesh, judged there (part labels
carried through the binding), before and after ``core.settle`` (the character's
surface pushed out of the parts it entered, folds untangled): depth inside non-adjacent
parts, ground depth, kept contacts three ways (strict: the source's pose-driven pairs
mapped to the nearest character vertex of each template vertex; mapped: to the point of
the character's surface where each template vertex sits, ``binding.surface_points``;
surface: the metrics' surface variant), part volume error vs the character's rest,
flips (introduced by the binding / carried template folds); the template's own numbers
beside them.

Sources of another topology: a remeshed body posed by its own skin weights
(``body_data.skin_remeshed``) as the source; the template fitted onto it and driven by
it (``core.source_fit``), the transfer onto an hm08 target compared with the transfer
from the same body in hm08 (PVE against the target's ground truth, depth, kept).
Prints one line per case and writes JSON (default ``bench/results/topology.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="cst-bench-"))
os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp(prefix="cst-bench-"))

import bpy  # noqa: E402,F401  (mathutils.bvhtree)
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import contact_shape_transfer.core as core  # noqa: E402
from contact_shape_transfer.core import binding as bn  # noqa: E402
from contact_shape_transfer.core import body_data as bd  # noqa: E402
from contact_shape_transfer.core import metrics  # noqa: E402
from contact_shape_transfer.core import settle as st  # noqa: E402
from contact_shape_transfer.core import source_fit as sf  # noqa: E402
from contact_shape_transfer.core import template_fit as tf  # noqa: E402
from contact_shape_transfer.core.mesh import triangulate  # noqa: E402
from contact_shape_transfer.core.parts import part_layout  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
MM = 1000.0
TEMPLATE = "average_male"
REMESHED = ("fat_male_subdiv", "child_subdiv_decimate", "fat_female_voxel")
POSES = ("hand_on_belly", "hand_on_shoulder", "sitting")
SOURCES = ("fat_female_decimate",)
SOURCE_TARGET = "muscular_male"


def _timed(fn, repeat=15):
    """(result, median wall ms, median CPU ms) of ``repeat`` calls."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return out, statistics.median(wall) * MM, statistics.median(cpu) * MM


def fit_case(topo, source, name):
    ch = bd.load_remeshed(name)
    original = bd.load_body(ch.body).rest
    fit = tf.fit_template(source.rest, topo.polygons, topo.labels(), ch.vertices, ch.polygons)
    dist = tf.fit_distance(fit.vertices, triangulate(topo.polygons), ch.vertices, triangulate(ch.polygons))
    err = tf.correspondence_error(fit.vertices, topo.polygons, original, ch.vertices)
    finger = np.array(["finger" in b for b in topo.bone_names])[np.asarray(topo.weights.argmax(axis=1)).ravel()]
    ch_finger = finger[cKDTree(original).query(ch.vertices)[1]]
    row = {"remeshed": name, "vertices": len(ch.vertices), "fit_s": fit.seconds, "fit_cpu_s": fit.cpu_seconds,
           **dist, "correspondence_body_mm": float(err[~ch_finger].mean() * MM),
           "correspondence_body_p95_mm": float(np.percentile(err[~ch_finger], 95) * MM),
           "correspondence_fingers_mm": float(err[ch_finger].mean() * MM)}
    return ch, fit, row


def judge(ch, layout, rest_volumes, b, out, template_posed, topo, pairs, near, points, threshold):
    """The on-character metrics of one driven frame ``out``."""
    pen = metrics.penetration(layout, out)
    vol = metrics.volume_error(layout, out, ch.vertices, rest_volumes)
    have = len(pairs) > 0
    return {"depth_nonadjacent_mm": pen["max_depth_nonadjacent_mm"], "depth_mm": pen["max_depth_mm"],
            "worst_pair": pen["worst_pair"], "ground_depth_mm": pen["ground_depth_mm"],
            "kept_percent": metrics.contacts(out, near[pairs], threshold)["kept_percent"] if have else None,
            "mapped_kept_percent": metrics.contacts(points.evaluate(out), pairs, threshold)["kept_percent"]
            if have else None,
            "surface_kept_percent": metrics.surface_contacts(layout, out, near[pairs], threshold)["kept_percent"]
            if have else None,
            "volume_max_percent": vol["max_abs_percent"], "volume_worst_part": vol["worst_part"],
            "flips": bn.flipped_faces(ch.polygons, ch.vertices, out, b, template_posed, topo.polygons)}


def pose_case(topo, source, ch, fit, b, layout, rest_volumes, near, points, evaluator, settler, pose):
    posed = bd.skin(topo, source, bd.load_pose(source.name, pose))
    groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root)
    pose_groups = [g for g in groups if g.pose_driven and not g.is_ground]
    pairs = (np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in pose_groups])
             if pose_groups else np.zeros((0, 2), dtype=np.int64))
    c0 = time.process_time()
    r = core.transfer_pose(source.rest, posed, fit.vertices, topo.polygons, topo.parts, topo.root,
                           contacts=groups)
    solve_cpu = time.process_time() - c0
    out, eval_ms, eval_cpu_ms = _timed(lambda: bn.evaluate(b, r.vertices))
    raw = judge(ch, layout, rest_volumes, b, out, r.vertices, topo, pairs, near, points, r.threshold)
    t0, c0 = time.perf_counter(), time.process_time()
    settled, rep = st.drive(b, r.vertices, settler, ch.vertices, ch.polygons, topo.polygons)
    settle_ms, settle_cpu_ms = (time.perf_counter() - t0) * MM, (time.process_time() - c0) * MM
    fixed = judge(ch, layout, rest_volumes, b, settled, r.vertices, topo, pairs, near, points, r.threshold)
    own = evaluator(r.vertices, None, pairs, r.threshold)
    return {"pose": pose, "solve_s": r.seconds, "solve_cpu_s": solve_cpu, "eval_ms": eval_ms,
            "eval_cpu_ms": eval_cpu_ms, "settle_ms": settle_ms, "settle_cpu_ms": settle_cpu_ms,
            "settle": {"pushed": rep.pushed, "moved": rep.moved, "unfolded": rep.unfolded, "rounds": rep.rounds,
                       "folds": rep.folds, "folds_left": rep.folds_left, "detail": rep.rounds_detail},
            "binding": raw, "settled": fixed,
            "template": {"depth_nonadjacent_mm": own["max_depth_nonadjacent_mm"],
                         "ground_depth_mm": own["ground_depth_mm"], "kept_percent": own["contacts_kept_percent"],
                         "surface_kept_percent": own["contacts_surface_kept_percent"],
                         "volume_max_percent": own["volume_error_max_percent"]}}


def target_case(topo, source, name, poses, log=print):
    ch, fit, row = fit_case(topo, source, name)
    t0 = time.perf_counter()
    b = bn.bind(ch.vertices, fit.vertices, topo.polygons, topo.labels(), character_polygons=ch.polygons)
    row.update(bind_s=time.perf_counter() - t0, far_vertices=b.far_count)
    layout = part_layout(ch.polygons, bn.parts_of(b, topo.part_names), topo.root)
    rest_volumes = core.part_volumes(layout, ch.vertices)
    near = cKDTree(ch.vertices).query(fit.vertices)[1]
    points = bn.surface_points(fit.vertices, ch.vertices, ch.polygons)
    evaluator = metrics.Evaluator(fit.vertices, topo.polygons, topo.parts, topo.root)
    t0 = time.perf_counter()
    settler = st.Settler(layout, ch.vertices, ch.polygons)
    row["settler_setup_s"] = time.perf_counter() - t0
    log(json.dumps(row))
    row["poses"] = []
    for pose in poses:
        pr = pose_case(topo, source, ch, fit, b, layout, rest_volumes, near, points, evaluator, settler, pose)
        log(json.dumps(pr))
        row["poses"].append(pr)
    return row


def source_case(topo, template, name, target_name, poses, log=print):
    """A remeshed body as the source: fitted template driven by it, solved onto an hm08
    target; compared with the same body's hm08 mesh as the source."""
    src = bd.load_remeshed(name)
    body = bd.load_body(src.body)
    target = bd.load_body(target_name)
    weights = bd.remeshed_weights(topo, src)
    fitted = sf.fit_source(template.rest, topo.polygons, topo.labels(), src.vertices, src.polygons)
    err = tf.correspondence_error(fitted.template_rest, topo.polygons, body.rest, src.vertices)
    row = {"source": name, "vertices": len(src.vertices), "target": target_name,
           "fit_s": fitted.fit.seconds, "fit_cpu_s": fitted.fit.cpu_seconds,
           "correspondence_mm": float(err.mean() * MM), "far_vertices": fitted.binding.far_count, "poses": []}
    log(json.dumps(row))
    ev = metrics.Evaluator(target.rest, topo.polygons, topo.parts, topo.root)
    for pose in poses:
        p = bd.load_pose(src.body, pose)
        posed_src = bd.skin_remeshed(topo, src, p, weights)
        tposed, drive_ms, drive_cpu_ms = _timed(lambda: sf.drive(fitted, posed_src))
        truth = bd.skin(topo, body, p)
        gt = bd.ground_truth(topo, src.body, target_name, pose)
        res = {}
        for how, (rest, posed) in {"cross": (fitted.template_rest, tposed), "same": (body.rest, truth)}.items():
            groups = core.detect_contacts(rest, posed, topo.polygons, topo.parts, topo.root)
            pg = [g for g in groups if g.pose_driven and not g.is_ground]
            pairs = (np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in pg])
                     if pg else np.zeros((0, 2), dtype=np.int64))
            c0 = time.process_time()
            r = core.transfer_pose(rest, posed, target.rest, topo.polygons, topo.parts, topo.root, contacts=groups)
            e = ev(r.vertices, gt, pairs, r.threshold)
            res[how] = {"solve_cpu_s": time.process_time() - c0, "pve_mm": e["pve_mm"],
                        "depth_nonadjacent_mm": e["max_depth_nonadjacent_mm"], "ground_depth_mm": e["ground_depth_mm"],
                        "kept_percent": e["contacts_kept_percent"], "pairs": int(len(pairs)),
                        "volume_max_percent": e["volume_error_max_percent"], "vertices": r.vertices}
        pr = {"pose": pose, "drive_ms": drive_ms, "drive_cpu_ms": drive_cpu_ms,
              # the driven template against the body's own hm08 mesh in the pose (includes the
              # fit's correspondence error)
              "posed_template_error_mm": float(np.linalg.norm(tposed - truth, axis=1).mean() * MM),
              # the two results against each other (PVE: mean translations removed)
              "cross_vs_same_mm": metrics.pve(res["cross"]["vertices"], res["same"]["vertices"]),
              **{k: {kk: vv for kk, vv in v.items() if kk != "vertices"} for k, v in res.items()}}
        log(json.dumps(pr))
        row["poses"].append(pr)
    return row


def run_section(remeshed=REMESHED, poses=POSES, sources=SOURCES, source_target=SOURCE_TARGET, log=print):
    """The cross-topology section: targets and sources of another topology (dict for JSON)."""
    topo = bd.load_topology()
    template = bd.load_body(TEMPLATE)
    c0, t0 = time.process_time(), time.perf_counter()
    out = {"template": TEMPLATE, "load_average": list(os.getloadavg()), "targets": [], "sources": []}
    for name in remeshed:
        out["targets"].append(target_case(topo, template, name, poses, log))
    for name in sources:
        out["sources"].append(source_case(topo, template, name, source_target, poses, log))
    out.update(load_average_end=list(os.getloadavg()), cpu_s=time.process_time() - c0,
               wall_s=time.perf_counter() - t0)
    return out


def _f(v, fmt=".1f"):
    return "-" if v is None else format(v, fmt)


def format_section(section) -> str:
    lines = [f"cross-topology: template {section['template']} fitted onto remeshed bodies; measured on the "
             f"character's own mesh, binding only -> after settle (template in parentheses)",
             "| character (vertices) | fit s CPU (wall) | surface mm | corr. mm | pose | bind ms/frame CPU | "
             "settle ms | d-far mm | ground mm | kept % strict | kept % mapped | skept % | vol % | "
             "flips introduced |", "|---" * 14 + "|"]
    for t in section["targets"]:
        for k, p in enumerate(t["poses"]):
            a, s, tp = p["binding"], p["settled"], p["template"]
            head = (f"| {t['remeshed']} ({t['vertices']}) | {t['fit_cpu_s']:.1f} ({t['fit_s']:.0f}) | "
                    f"{t['mean_mm']:.2f} | {t['correspondence_body_mm']:.1f} |" if k == 0 else "| | | | |")
            lines.append(
                f"{head} {p['pose']} | {p['eval_cpu_ms']:.1f} | {p['settle_cpu_ms']:.0f} | "
                f"{a['depth_nonadjacent_mm']:.2f} -> {s['depth_nonadjacent_mm']:.2f} "
                f"({tp['depth_nonadjacent_mm']:.2f}) | {a['ground_depth_mm']:.2f} -> {s['ground_depth_mm']:.2f} | "
                f"{_f(a['kept_percent'])} -> {_f(s['kept_percent'])} ({_f(tp['kept_percent'])}) | "
                f"{_f(a['mapped_kept_percent'])} -> {_f(s['mapped_kept_percent'])} | "
                f"{_f(a['surface_kept_percent'])} -> {_f(s['surface_kept_percent'])} | "
                f"{a['volume_max_percent']:.2f} -> {s['volume_max_percent']:.2f} | "
                f"{a['flips']['introduced']} -> {s['flips']['introduced']} |")
    if section["sources"]:
        lines += ["", "cross-topology sources: a remeshed body (its own skin weights) drives the fitted template; "
                  "transfer onto an hm08 target vs the same body's hm08 mesh as the source",
                  "| source (vertices) -> target | fit s CPU | corr. mm | pose | drive ms CPU | posed template mm | "
                  "PVE mm cross (same) | cross vs same mm | d-far mm cross (same) | kept % cross (same) |",
                  "|---" * 10 + "|"]
        for s in section["sources"]:
            for k, p in enumerate(s["poses"]):
                head = (f"| {s['source']} ({s['vertices']}) -> {s['target']} | {s['fit_cpu_s']:.1f} | "
                        f"{s['correspondence_mm']:.1f} |" if k == 0 else "| | | |")
                c, m = p["cross"], p["same"]
                lines.append(f"{head} {p['pose']} | {p['drive_cpu_ms']:.1f} | {p['posed_template_error_mm']:.1f} | "
                             f"{_f(c['pve_mm'])} ({_f(m['pve_mm'])}) | {p['cross_vs_same_mm']:.1f} | "
                             f"{c['depth_nonadjacent_mm']:.2f} ({m['depth_nonadjacent_mm']:.2f}) | "
                             f"{_f(c['kept_percent'])} ({_f(m['kept_percent'])}) |")
    la, lb = section["load_average"], section["load_average_end"]
    lines.append(f"cross-topology section: {section['cpu_s']:.0f} s CPU, {section['wall_s']:.0f} s wall, "
                 f"load average {la[0]:.1f} at start, {lb[0]:.1f} at end")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--remeshed", default=",".join(REMESHED), help="remeshed targets ('' for none)")
    ap.add_argument("--poses", default=",".join(POSES))
    ap.add_argument("--sources", default=",".join(SOURCES), help="remeshed sources ('' for none)")
    ap.add_argument("--output", default=str(HERE / "results" / "topology.json"))
    args = ap.parse_args(argv)
    split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
    section = run_section(split(args.remeshed), split(args.poses), split(args.sources),
                          log=lambda s: print(s, flush=True))
    print(format_section(section))
    path = pathlib.Path(args.output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(section, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    sys.exit(main())
