# SPDX-License-Identifier: GPL-3.0-or-later
"""Why contact-free PVE exceeds 10 mm on some bodies: the limb pivots of the target's rig (diagnostic).

A contact-free pose's ground truth is the target skinned by *its own rig* with the source's
joint angles (``body_data.ground_truth``); the solver has no rig, so PVE measures how far the
morph departs from where that rig puts the target's joints. Per case this prints:

- ``start``: the fast minimizer's start (``core.initial.posed_by_parts``) against the ground
  truth, for four ways of placing the limbs: ``current`` (as shipped: each part turned about
  its seam with the parent, offset as the source's parent and child fits disagree there,
  scaled by the ratio of heights), ``nogap`` (chained exactly at the seam centroids),
  ``srcpivot`` (the offsets the source's own bone heads would give, scaled by height) and
  ``oracle`` (the target's own bone heads as the limbs' pivots: rig data the solver does not
  have);
- with ``--solve``: the solved result (``core.transfer_pose``, default settings, frame 0)
  against the ground truth and against a **skin-carried rig**: the target skinned with the
  same joint angles about the source's bone heads carried onto the target by the affine map
  that best takes the 200 source rest vertices nearest each head onto the target's (a rig
  whose joints follow the skin, as a rig-transfer tool would place them); the PVE between the
  two ground truths (how much the fixture rig's joint placement alone moves the pose); the
  ground truth's worst part volume change against the target's rest and the PVE of the ground
  truth against itself with every part's volume set back (``core.volume``: what the volume
  term alone costs against a skinned ground truth); and the five parts contributing most to
  the PVE (``part mean/after-rigid-fit (share of the PVE)`` mm);
- ``--rig``: per body, the bone heads of the knee, hip, shoulder and ankle relative to the
  centroid of their seam, in thousandths of the body's height (no solve).

Usage:

    .venv/blender-5.0.1/bin/python bench/pivot_check.py [--solve] "average_male>short_stocky_male:knee_raise,..."
    .venv/blender-5.0.1/bin/python bench/pivot_check.py --rig
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(tempfile.gettempdir(), "cst-bench-blender"))

import bpy  # noqa: E402,F401  (mathutils for core)
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import contact_shape_transfer.core as core  # noqa: E402
from contact_shape_transfer.core import body_data as bd, metrics  # noqa: E402
from contact_shape_transfer.core.parts import joints, seam_vertices  # noqa: E402
from contact_shape_transfer.core.volume import part_volumes, volume_correction  # noqa: E402
from contact_shape_transfer.core.warm_start import blend_weights, blended_motion, part_alignments  # noqa: E402

#: the bone whose head is each part's pivot on the MakeHuman/MPFB2 rig of the fixtures
BONE = {"thigh": "upperleg01", "shin": "lowerleg01", "foot": "foot", "upperarm": "upperarm01",
        "forearm": "lowerarm01", "hand": "wrist", "neck": "neck01", "head": "head"}
MODES = ("current", "nogap", "srcpivot", "oracle")
#: source rest vertices nearest a bone head whose affine map onto the target carries it
CARRY_VERTICES = 200


def start(lay, weights, bone_names, src, tgt, posed, mode):
    """The start of ``posed_by_parts`` (target as placed in the fixtures) with the limbs'
    offsets by ``mode`` (module docstring); (n, 3) metres."""
    sr, sp, tr = src.rest, posed, tgt.rest
    R, b = part_alignments(lay, sr, sp)
    Js, Jt = joints(lay, sr), joints(lay, tr)
    scale = np.ptp(tr[:, 2]) / np.ptp(sr[:, 2])
    A = np.zeros((lay.n_parts, 3, 3))
    o = np.zeros((lay.n_parts, 3))
    for q in lay.order:
        A[q] = R[q]
        if q == lay.root:
            o[q] = sp[lay.members[q]].mean(axis=0) - R[q] @ Jt[q]
            continue
        par = lay.parent[q]
        gap = scale * ((R[par] @ Js[q] + b[par]) - (R[q] @ Js[q] + b[q]))
        base, _, side = lay.names[q].partition(".")
        bone = BONE.get(base, "") + ("." + side if side else "")
        if mode == "nogap":
            gap = 0.0 * gap
        elif mode in ("oracle", "srcpivot") and base in BONE:
            if mode == "oracle":
                gap = (R[par] - R[q]) @ (Jt[q] - tgt.bone_heads[bone_names.index(bone)])
            else:
                gap = scale * (R[par] - R[q]) @ (Js[q] - src.bone_heads[bone_names.index(bone)])
        o[q] = A[par] @ Jt[q] + o[par] - R[q] @ Jt[q] - gap
    X = blended_motion(weights, A, o, tr)
    X[:, 2] += sp[:, 2].min() - X[:, 2].min()
    return X


def carried_heads(src, tgt, k=CARRY_VERTICES):
    """(b, 3) the source's bone heads carried onto the target: per head, the affine map that
    best takes the k source rest vertices nearest it onto the same target vertices."""
    tree = cKDTree(src.rest)
    out = np.zeros_like(src.bone_heads)
    for j, h in enumerate(src.bone_heads):
        _, idx = tree.query(h, k)
        M = np.linalg.lstsq(np.c_[src.rest[idx], np.ones(len(idx))], tgt.rest[idx], rcond=None)[0]
        out[j] = np.r_[h, 1.0] @ M
    return out


def volumes_set(lay, weights, X, target_volumes, steps=3):
    """X with every part's volume set to ``target_volumes`` (Newton steps along normals,
    blended across seams, as the solver's volume term)."""
    X = np.array(X, dtype=np.float64)
    for _ in range(steps):
        X = X + volume_correction(lay, X, target_volumes, lay.triangles, weights=weights)
    return X


def part_errors(lay, X, G, top=5):
    """The ``top`` parts contributing most to PVE(X, G): (name, mean error, error after the
    part's own rigid fit, share of the PVE) in mm."""
    e = X - G
    e = np.linalg.norm(e - e.mean(axis=0), axis=1)
    R, b = part_alignments(lay, X, G)
    rows = []
    for q in range(lay.n_parts):
        idx = lay.members[q]
        shape = np.linalg.norm(X[idx] @ R[q].T + b[q] - G[idx], axis=1).mean()
        rows.append((e[idx].sum() / len(X) * 1e3, lay.names[q], e[idx].mean() * 1e3, shape * 1e3))
    rows.sort(reverse=True)
    return [(name, mean, shape, share) for share, name, mean, shape in rows[:top]]


def _first(a):
    a = np.asarray(a)
    return a[0] if a.ndim == 3 else a


def rig_table(topo, lay):
    """Per body: bone head minus seam centroid, thousandths of the height (x, y, z)."""
    names = list(topo.bone_names)
    seams = seam_vertices(lay)
    rows = (("shin.L", "thigh.L", "lowerleg01.L"), ("thigh.L", "hips", "upperleg01.L"),
            ("upperarm.L", "chest", "upperarm01.L"), ("foot.L", "shin.L", "foot.L"))
    for name in bd.list_bodies():
        body = bd.load_body(name)
        h = np.ptp(body.rest[:, 2])
        cells = []
        for child, parent, bone in rows:
            a, b = lay.index(child), lay.index(parent)
            c = body.rest[seams[(min(a, b), max(a, b))]].mean(axis=0)
            d = (body.bone_heads[names.index(bone)] - c) / h * 1000
            cells.append(f"{bone} {np.round(d).astype(int).tolist()}")
        print(f"{name:18s} {h:.3f} m  " + "  ".join(cells), flush=True)


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    solve = "--solve" in args
    args = [a for a in args if a != "--solve"]
    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    if args and args[0] == "--rig":
        rig_table(topo, lay)
        return 0
    weights = blend_weights(lay, topo.polygons)
    names = list(topo.bone_names)
    for spec in args[0].split(","):
        pair, pose_name = spec.split(":")
        sname, tname = pair.split(">")
        src, tgt = bd.load_body(sname), bd.load_body(tname)
        pose = bd.load_pose(sname, pose_name)
        frames = [0] if pose.frame_count > 1 else None
        posed = _first(bd.skin(topo, src, pose, frames=frames))
        gt = _first(bd.ground_truth(topo, sname, tname, pose_name))
        pve = {m: metrics.pve(start(lay, weights, names, src, tgt, posed, m), gt) for m in MODES}
        Js, Jt = joints(lay, src.rest), joints(lay, tgt.rest)
        scale = np.ptp(tgt.rest[:, 2]) / np.ptp(src.rest[:, 2])
        piv = []
        for part in ("thigh.L", "shin.L"):
            q, bone = lay.index(part), BONE[part.split(".")[0]] + ".L"
            dt = (Jt[q] - tgt.bone_heads[names.index(bone)]) * 1000
            ds = scale * (Js[q] - src.bone_heads[names.index(bone)]) * 1000
            piv.append(f"{part} seam - pivot: target {np.round(dt).astype(int).tolist()}, "
                       f"source x scale {np.round(ds).astype(int).tolist()}")
        print(f"{spec}: start PVE mm " + ", ".join(f"{m} {v:.1f}" for m, v in pve.items())
              + "; " + "; ".join(piv), flush=True)
        if not solve:
            continue
        carried = dataclasses.replace(tgt, bone_heads=carried_heads(src, tgt))
        gt2 = _first(bd.skin(topo, carried, pose, frames=frames))
        V = core.transfer_pose(src.rest, posed, tgt.rest, topo.polygons, topo.parts, topo.root).vertices
        vt = part_volumes(lay, tgt.rest)
        gvol = float(np.abs(part_volumes(lay, gt) / vt - 1.0).max() * 100)
        floor = metrics.pve(volumes_set(lay, weights, gt, vt), gt)
        print(f"    solved PVE mm: vs the rig {metrics.pve(V, gt):.1f}, vs the skin-carried rig "
              f"{metrics.pve(V, gt2):.1f} (the two rigs' poses apart: {metrics.pve(gt, gt2):.1f}); "
              f"ground truth's worst part volume {gvol:.1f} %, its PVE with volumes set {floor:.1f}", flush=True)
        for label, G in (("rig", gt), ("skin-carried rig", gt2)):
            print(f"    parts vs the {label}: " + "  ".join(
                f"{n} {m:.0f}/{s:.1f} ({c:.1f})" for n, m, s, c in part_errors(lay, V, G)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
