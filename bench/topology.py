# SPDX-License-Identifier: GPL-3.0-or-later
"""Cross-topology measurements (issue #13): fit, binding, transfer onto the character's mesh.

    .venv/blender-5.0.1/bin/python bench/topology.py [--remeshed fat_male_subdiv]
        [--poses hand_on_belly,hand_on_shoulder,sitting] [--output file.json]

Template: the average male's rest mesh (the source). For each remeshed body
(``tests/data/remesh_*.npz``): the fit (time, surface distance both ways,
correspondence error, fingers apart), the binding (time, far vertices, evaluation
time per frame: median of 15, CPU and wall), and for each contact pose the transfer on
the fitted template driven onto the character's own mesh, judged there (part labels
carried through the binding): depth inside non-adjacent parts, ground depth, strict kept
contacts (the source's pose-driven pairs mapped to the nearest character vertices),
surface kept contacts, part volume error vs the character's rest, flips (introduced
by the binding / carried template folds); the template's own numbers beside them.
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
from contact_shape_transfer.core import template_fit as tf  # noqa: E402
from contact_shape_transfer.core.mesh import triangulate  # noqa: E402
from contact_shape_transfer.core.parts import part_layout  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
MM = 1000.0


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


def pose_case(topo, source, ch, fit, b, layout, rest_volumes, near, evaluator, pose):
    posed = bd.skin(topo, source, bd.load_pose(source.name, pose))
    groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root)
    pose_groups = [g for g in groups if g.pose_driven and not g.is_ground]
    pairs = (np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in pose_groups])
             if pose_groups else np.zeros((0, 2), dtype=np.int64))
    r = core.transfer_pose(source.rest, posed, fit.vertices, topo.polygons, topo.parts, topo.root,
                           contacts=groups)
    wall, cpu = [], []
    for _ in range(15):
        t0, c0 = time.perf_counter(), time.process_time()
        out = bn.evaluate(b, r.vertices)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    pen = metrics.penetration(layout, out)
    vol = metrics.volume_error(layout, out, ch.vertices, rest_volumes)
    cp = near[pairs]
    own = evaluator(r.vertices, None, pairs, r.threshold)
    return {"pose": pose, "solve_s": r.seconds, "eval_ms": statistics.median(wall) * MM,
            "eval_cpu_ms": statistics.median(cpu) * MM,
            "depth_nonadjacent_mm": pen["max_depth_nonadjacent_mm"], "ground_depth_mm": pen["ground_depth_mm"],
            "kept_percent": metrics.contacts(out, cp, r.threshold)["kept_percent"] if len(cp) else None,
            "surface_kept_percent": metrics.surface_contacts(layout, out, cp, r.threshold)["kept_percent"]
            if len(cp) else None,
            "volume_max_percent": vol["max_abs_percent"], "volume_worst_part": vol["worst_part"],
            "flips": bn.flipped_faces(ch.polygons, ch.vertices, out, b, r.vertices, topo.polygons),
            "template": {"depth_nonadjacent_mm": own["max_depth_nonadjacent_mm"],
                         "ground_depth_mm": own["ground_depth_mm"], "kept_percent": own["contacts_kept_percent"],
                         "volume_max_percent": own["volume_error_max_percent"]}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--remeshed", default="fat_male_subdiv")
    ap.add_argument("--poses", default="hand_on_belly,hand_on_shoulder,sitting")
    ap.add_argument("--output", default=str(HERE / "results" / "topology.json"))
    args = ap.parse_args(argv)
    topo = bd.load_topology()
    source = bd.load_body("average_male")
    out = {"load_average": os.getloadavg(), "cases": []}
    for name in args.remeshed.split(","):
        ch, fit, row = fit_case(topo, source, name)
        t0 = time.perf_counter()
        b = bn.bind(ch.vertices, fit.vertices, topo.polygons, topo.labels())
        row.update(bind_s=time.perf_counter() - t0, far_vertices=b.far_count)
        layout = part_layout(ch.polygons, bn.parts_of(b, topo.part_names), topo.root)
        rest_volumes = core.part_volumes(layout, ch.vertices)
        near = cKDTree(ch.vertices).query(fit.vertices)[1]
        evaluator = metrics.Evaluator(fit.vertices, topo.polygons, topo.parts, topo.root)
        print(json.dumps(row), flush=True)
        row["poses"] = []
        for pose in [p for p in args.poses.split(",") if p]:
            pr = pose_case(topo, source, ch, fit, b, layout, rest_volumes, near, evaluator, pose)
            print(json.dumps(pr), flush=True)
            row["poses"].append(pr)
        out["cases"].append(row)
    out["load_average_end"] = os.getloadavg()
    path = pathlib.Path(args.output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    sys.exit(main())
