# SPDX-License-Identifier: GPL-3.0-or-later
"""A transfer onto a pre-posed fit, judged on the character's own mesh (issue #13).

    .venv/blender-5.0.1/bin/python bench/prepose_transfer.py [--characters fat_female_decimate]
        [--rigs shape,mixamo,mpfb] [--poses hand_on_belly] [--output file.json] [--fits DIR]

The add-on's path without Blender objects (``operators.fit.compute_fit``, then
``core.transfer_pose`` on the fit in the template's pose and ``core.settle.drive`` on the
character's own mesh): each remeshed body (``tests/data/remesh_*.npz``) skinned into her
T-pose by her own weights; the pre-pose from her shape ("shape": no armature, the Source's
rig onto itself), from a Mixamo-named rig at her T-pose joints ("mixamo": 24 joints) or from
all MakeHuman bones ("mpfb"); the Source the average male in the A-pose with a contact pose.
Judged on her own mesh as ``tests/test_addon_fit_prepose.py`` does: deepest vertex inside a
non-adjacent part and below the ground, the source's pose-driven pairs kept (mapped: the
points of her surface where the template's vertices sit; the template's own share beside
it), the largest part volume error (binding alone and after settle) and the folds left.
Fits are cached in ``--fits`` (default: the system's temporary folder) by character and rig.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="cst-bench-"))
os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp(prefix="cst-bench-"))

import bpy  # noqa: E402,F401  (mathutils.bvhtree; operators.fit)
import numpy as np  # noqa: E402

import contact_shape_transfer.core as core  # noqa: E402
from contact_shape_transfer.core import binding as bn  # noqa: E402
from contact_shape_transfer.core import body_data as bd  # noqa: E402
from contact_shape_transfer.core import bone_maps  # noqa: E402
from contact_shape_transfer.core import metrics  # noqa: E402
from contact_shape_transfer.core import rig_landmarks as rl  # noqa: E402
from contact_shape_transfer.core import settle as st  # noqa: E402
from contact_shape_transfer.core.parts import part_layout  # noqa: E402
from contact_shape_transfer.core.volume import part_volumes  # noqa: E402
from contact_shape_transfer.operators import fit as fit_op  # noqa: E402

MM = 1000.0
TEMPLATE = "average_male"


def t_pose_character(topo, name, pose_name="t_pose"):
    """(vertices, polygons, {bone name: head}) of a remeshed body skinned into a pose."""
    ch = bd.load_remeshed(name)
    body = bd.load_body(ch.body)
    pose = bd.load_pose(ch.body, pose_name)
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    return bd.skin_remeshed(topo, ch, pose), ch.polygons, dict(zip(topo.bone_names, heads))


def landmarks(topo, source, rig, heads):
    """The pre-pose's RigLandmarks as Fit Template builds them (``operators.fit.rig_landmarks_of``)."""
    names = list(topo.bone_names)
    weights = topo.weights.toarray()
    if rig == "shape":
        marks, why = rl.rig_landmarks(names, topo.bone_parents, source.bone_heads, names, source.bone_heads,
                                      names, weights, source.rest)
        marks.from_shape, marks.note = True, "the character has no armature"
        return marks
    if rig == "mixamo":
        mpfb, mixamo = bone_maps.PRESETS["MPFB_DEFAULT"], bone_maps.PRESETS["MIXAMO"]
        bones = {"mixamorig:" + group[0]: np.mean([heads[n] for n in mpfb[joint] if n in heads], axis=0)
                 for joint, group in mixamo.items() if any(n in heads for n in mpfb.get(joint, ()))}
    else:
        bones = heads
    marks, why = rl.rig_landmarks(names, topo.bone_parents, source.bone_heads, list(bones),
                                  np.array(list(bones.values())), names, weights, source.rest)
    assert marks is not None, why
    return marks


def fitted(topo, source, name, rig, folder, character=None):
    """(character rest, polygons, template in her pose, the fit in the template's pose, summary).
    ``character``: (vertices, polygons, heads) instead of the remeshed fixture ``name``
    skinned into her T-pose."""
    vertices, polygons, heads = character if character is not None else t_pose_character(topo, name)
    path = pathlib.Path(folder) / f"cst-prepose-fit-{name}-{rig}.npz"
    if path.exists():
        z = np.load(path, allow_pickle=False)
        return vertices, polygons, z["template"], z["pose"], json.loads(str(z["summary"]))
    marks = landmarks(topo, source, rig, heads)
    template, _bound, summary, _err, pose = fit_op.compute_fit(
        source.rest, topo.polygons, topo.labels(), list(topo.part_names), vertices, polygons, np.eye(4),
        landmarks=marks, root=topo.root)
    summary = {k: summary[k] for k in ("surface_mm", "prepose_bones", "prepose_from", "cpu_seconds")
               if k in summary} | {"prepose": summary.get("prepose", "")}
    np.savez(path, template=template, pose=pose, summary=json.dumps(summary))
    return vertices, polygons, template, pose, summary


def run_case(topo, source, name, rig, pose_name, folder, keep_volumes=True, character=None):
    rest, polygons, template, pose_fit, summary = fitted(topo, source, name, rig, folder, character)
    b = bn.bind(rest, template, topo.polygons, topo.labels(), character_polygons=polygons)
    layout = part_layout(polygons, bn.parts_of(b, list(topo.part_names)), topo.root)
    settler = st.Settler(layout, rest, polygons, ground=0.0)
    posed = bd.skin(topo, source, bd.load_pose(TEMPLATE, pose_name))
    settings = core.Settings()
    groups = core.detect_contacts(source.rest, posed, topo.polygons, topo.parts, topo.root, settings)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups
                            if g.pose_driven and not g.is_ground])
    c0 = time.process_time()
    result = core.transfer_pose(source.rest, posed, pose_fit, topo.polygons, topo.parts, topo.root, settings,
                                contacts=groups, target_axes=np.eye(3))
    solve = time.process_time() - c0
    raw = bn.evaluate(b, result.vertices)
    c0 = time.process_time()
    out, rep = st.drive(b, result.vertices, settler, rest, polygons, topo.polygons, keep_volumes=keep_volumes)
    settle_ms = (time.process_time() - c0) * MM
    threshold = settings.threshold(np.ptp(pose_fit[:, 2]))
    points = bn.surface_points(template, rest, polygons)
    rest_vol = part_volumes(layout, rest)

    def volumes(V):
        err = (part_volumes(layout, V) - rest_vol) / np.abs(rest_vol) * 100.0
        k = int(np.argmax(np.abs(err)))
        return float(abs(err[k])), layout.names[k]

    kept_template = metrics.contacts(result.vertices, pairs, threshold)["kept_percent"]
    d_raw = np.linalg.norm(np.diff(points.evaluate(raw)[pairs], axis=1)[:, 0], axis=1)
    d_out = np.linalg.norm(np.diff(points.evaluate(out)[pairs], axis=1)[:, 0], axis=1)
    d_tpl = np.linalg.norm(np.diff(result.vertices[pairs], axis=1)[:, 0], axis=1)
    pen = metrics.penetration(layout, out)
    pen_raw = metrics.penetration(layout, raw)
    tpl_layout = part_layout(topo.polygons, topo.parts, topo.root)
    tpl_vol = (part_volumes(tpl_layout, result.vertices) - part_volumes(tpl_layout, pose_fit)) \
        / np.abs(part_volumes(tpl_layout, pose_fit)) * 100.0
    row = {"character": name, "rig": rig, "pose": pose_name, "fit": summary, "keep_volumes": keep_volumes,
           "depth_mm": pen["max_depth_nonadjacent_mm"], "ground_mm": pen["ground_depth_mm"],
           "depth_binding_mm": pen_raw["max_depth_nonadjacent_mm"],
           "pairs": int(len(pairs)), "threshold_mm": threshold * MM,
           "kept_template": kept_template,
           "kept_mapped_binding": float(np.mean(d_raw <= threshold) * 100.0),
           "kept_mapped": float(np.mean(d_out <= threshold) * 100.0),
           "volume_binding": volumes(raw), "volume": volumes(out),
           "volume_template_max": float(np.abs(tpl_vol).max()),
           "folds": rep.folds, "folds_left": rep.folds_left, "pushed": rep.pushed, "moved": rep.moved,
           "solve_cpu_s": solve, "settle_cpu_ms": settle_ms}
    lost = np.flatnonzero(d_out > threshold)
    row["lost"] = [{"parts": "/".join(topo.part_names[topo.labels()[v]] for v in pairs[k]),
                    "template_mm": float(d_tpl[k] * MM), "binding_mm": float(d_raw[k] * MM),
                    "settled_mm": float(d_out[k] * MM),
                    "surface_gap_mm": [float(points.distance[v] * MM) for v in pairs[k]]} for k in lost]
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--characters", default="fat_female_decimate")
    p.add_argument("--rigs", default="shape,mixamo,mpfb")
    p.add_argument("--poses", default="hand_on_belly")
    p.add_argument("--fits", default=tempfile.gettempdir())
    p.add_argument("--output", default=None)
    p.add_argument("--details", action="store_true", help="print the lost pairs")
    p.add_argument("--no-keep-volumes", action="store_true",
                   help="settle without keeping part volumes (the step before session 8)")
    a = p.parse_args(argv)
    topo = bd.load_topology()
    source = bd.load_body(TEMPLATE)
    rows = []
    for name in a.characters.split(","):
        for rig in a.rigs.split(","):
            for pose in a.poses.split(","):
                row = run_case(topo, source, name, rig, pose, a.fits, keep_volumes=not a.no_keep_volumes)
                rows.append(row)
                print(f"{name} {rig} {pose}: depth {row['depth_mm']:.2f} mm (binding {row['depth_binding_mm']:.2f}), "
                      f"ground {row['ground_mm']:.2f}, kept mapped {row['kept_mapped']:.1f} % "
                      f"(binding {row['kept_mapped_binding']:.1f}, template {row['kept_template']:.1f}) of "
                      f"{row['pairs']} pairs, volume {row['volume'][0]:.2f} % {row['volume'][1]} "
                      f"(binding {row['volume_binding'][0]:.2f} % {row['volume_binding'][1]}; template "
                      f"{row['volume_template_max']:.2f} %), folds {row['folds']} -> {row['folds_left']}, "
                      f"pushed {row['pushed']}, solve {row['solve_cpu_s']:.1f} s, settle "
                      f"{row['settle_cpu_ms']:.0f} ms CPU; fit {row['fit']}", flush=True)
                if a.details:
                    for lost in row["lost"]:
                        print("   lost", lost)
    if a.output:
        pathlib.Path(a.output).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
