# SPDX-License-Identifier: GPL-3.0-or-later
"""Why contact-free PVE exceeds 10 mm on some bodies: the start's limb pivots (diagnostic).

The fast minimizer's start (``core.initial.posed_by_parts``) turns each part of the target
about its seam with the parent, offset as the source's parent and child fits disagree there
(scaled by the ratio of heights). A contact-free pose's ground truth is the target skinned by
its own rig, whose pivots are its bone heads. This prints the start's PVE against the ground
truth for four ways of placing the limbs:

- ``current``: the start as shipped;
- ``nogap``: the parts chained exactly at the seam centroids (no source offsets);
- ``srcpivot``: the offsets the source's own bone heads would give, scaled by height;
- ``oracle``: the target's own bone heads as the pivots of the limbs (rig data the solver
  does not have: an upper bound of what a better rigging-free joint estimate could reach);

and, per knee and hip, the offset of the bone head from the seam centroid (mm) on the target
and on the source scaled by height. Usage:

    .venv/blender-5.0.1/bin/python bench/pivot_check.py "average_male>short_stocky_male:knee_raise,..."
"""

from __future__ import annotations

import os
import sys
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(tempfile.gettempdir(), "cst-bench-blender"))

import bpy  # noqa: E402,F401  (mathutils for core)
import numpy as np  # noqa: E402

import contact_shape_transfer.core as core  # noqa: E402
from contact_shape_transfer.core import body_data as bd, metrics  # noqa: E402
from contact_shape_transfer.core.parts import joints  # noqa: E402
from contact_shape_transfer.core.warm_start import blend_weights, blended_motion, part_alignments  # noqa: E402

#: the bone whose head is each part's pivot on the MakeHuman/MPFB2 rig of the fixtures
BONE = {"thigh": "upperleg01", "shin": "lowerleg01", "foot": "foot", "upperarm": "upperarm01",
        "forearm": "lowerarm01", "hand": "wrist", "neck": "neck01", "head": "head"}
MODES = ("current", "nogap", "srcpivot", "oracle")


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


def main(argv=None) -> int:
    specs = (sys.argv[1:] if argv is None else argv)[0].split(",")
    topo = bd.load_topology()
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    weights = blend_weights(lay, topo.polygons)
    names = list(topo.bone_names)
    for spec in specs:
        pair, pose_name = spec.split(":")
        sname, tname = pair.split(">")
        src, tgt = bd.load_body(sname), bd.load_body(tname)
        pose = bd.load_pose(sname, pose_name)
        posed = bd.skin(topo, src, pose, frames=[0] if pose.frame_count > 1 else None)
        gt = np.asarray(bd.ground_truth(topo, sname, tname, pose_name))
        gt = gt[0] if gt.ndim == 3 else gt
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
