# SPDX-License-Identifier: GPL-3.0-or-later
"""Independent per-part volume measures (tests and the benchmark, never the solver).

``core.volume.part_volumes`` sums signed tetrahedra over each part's closed surface
(its own triangles plus the seam caps of ``core.parts``). Two measures that do not use
the divergence theorem:

- ``winding_volumes``: the generalized winding number (sum of signed solid angles
  / 4 pi) of each part's closed surface, integrated on a regular grid (midpoint rule).
  It equals the divergence volume whenever the surface is closed and consistently
  oriented; a missing, doubled or flipped cap shows up as a difference.
- ``region_volumes``: a cap-free split of the whole (closed) body: grid points inside
  the body (ray parity) are given to the part of the nearest skin vertex. Its absolute
  values differ from the capped volumes (a different boundary between parts), but its
  *changes* under posing say how much volume really moved between neighbours, without
  depending on how seams are capped.

Metres in, m^3 out. Needs bpy imported first (BVHTree) for ``region_volumes``.
"""

from __future__ import annotations

import numpy as np


def winding_numbers(verts, tris, points, chunk=4_000_000):
    """(m,) generalized winding number of the triangle surface (verts, tris) at each point
    (Van Oosterom & Strackee solid angles)."""
    V = np.asarray(verts, dtype=np.float64)
    T = np.asarray(tris, dtype=np.int64)
    P = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(P))
    step = max(1, chunk // max(len(T), 1))
    A0, B0, C0 = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    for s in range(0, len(P), step):
        p = P[s:s + step, None, :]
        a, b, c = A0[None] - p, B0[None] - p, C0[None] - p
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("mti,mti->mt", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("mti,mti->mt", a, b) * lc
               + np.einsum("mti,mti->mt", b, c) * la + np.einsum("mti,mti->mt", c, a) * lb)
        out[s:s + step] = 2.0 * np.arctan2(num, den).sum(axis=1) / (4.0 * np.pi)
    return out


def _grid(lo, hi, h):
    axes = [np.arange(lo[k] + 0.5 * h, hi[k], h) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def winding_volume(verts, tris, points_target=30_000):
    """Volume (m^3) of a closed surface: its winding number integrated on a grid of about
    ``points_target`` cells over its bounding box padded by one cell."""
    V = np.asarray(verts, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    h = float(np.prod(hi - lo) / points_target) ** (1.0 / 3.0)
    lo, hi = lo - h, hi + h
    pts = _grid(lo, hi, h)
    return float(winding_numbers(V, tris, pts).sum() * h ** 3)


def winding_volumes(layout, vertices, points_target=30_000):
    """(p,) winding-number volume of each part's closed surface (``core.parts.closed_surface``)."""
    from contact_shape_transfer.core.parts import closed_surface
    return np.array([winding_volume(*closed_surface(layout, vertices, q), points_target)
                     for q in range(layout.n_parts)])


def region_volumes(layout, vertices, spacing=0.006):
    """(p,) cap-free volume of each part (module docstring), grid ``spacing`` metres."""
    from scipy.spatial import cKDTree

    from contact_shape_transfer.core.inside import build_tree, inside_mask_tree

    V = np.asarray(vertices, dtype=np.float64)
    lo, hi = V.min(axis=0), V.max(axis=0)
    pts = _grid(lo, hi, spacing)
    tree = build_tree(V, layout.triangles)
    inside = inside_mask_tree(tree, pts, float(np.linalg.norm(hi - lo)))
    _, nearest = cKDTree(V).query(pts[inside])
    return np.bincount(layout.label[nearest], minlength=layout.n_parts) * spacing ** 3


def _layouts(topo):
    """The current closure and, for comparison, the per-run closure of session 3."""
    from contact_shape_transfer.core import parts

    new = parts.part_layout(topo.polygons, topo.parts, topo.root)
    keep = parts._loop_closure
    parts._loop_closure = lambda *a: None
    try:
        old = parts.part_layout(topo.polygons, topo.parts, topo.root)
    finally:
        parts._loop_closure = keep
    return {new.extra["closure"]: new, old.extra["closure"]: old}


def main(argv=None):
    """Per-part volume changes from rest under posing, by closure, with the cap-free measure;
    ``--winding``: also the winding-number check of every closed part surface."""
    import argparse
    import json
    import os
    import tempfile

    home = os.path.join(tempfile.gettempdir(), "cst-bench-blender")
    os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(home, "resources"))
    import bpy  # noqa: F401  (BVHTree)

    from contact_shape_transfer.core import body_data
    from contact_shape_transfer.core.volume import part_volumes

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--bodies", default="average_male,fat_male,thin_tall_male,child")
    ap.add_argument("--poses", default="arms_forward,arms_up,t_pose,hand_on_shoulder,hand_on_head,"
                                       "sitting,knee_raise")
    ap.add_argument("--winding", default="", help="body:pose,... to check by winding numbers "
                    "('a_pose' = rest)")
    ap.add_argument("--output")
    args = ap.parse_args(argv)
    topo = body_data.load_topology()
    layouts = _layouts(topo)
    out = {"changes": {}, "winding": {}}
    for bname in args.bodies.split(","):
        body = body_data.load_body(bname)
        rest = {k: part_volumes(L, body.rest) for k, L in layouts.items()}
        L0 = next(iter(layouts.values()))
        rest_region = region_volumes(L0, body.rest)
        for pname in args.poses.split(","):
            if pname not in body_data.list_poses(bname):
                continue
            pose = body_data.load_pose(bname, pname)
            V = body_data.skin(topo, body, pose, frames=[0] if pose.frame_count > 1 else None)
            row = {k: ((part_volumes(L, V) - rest[k]) / rest[k] * 100).tolist() for k, L in layouts.items()}
            row["region"] = ((region_volumes(L0, V) - rest_region) / rest_region * 100).tolist()
            out["changes"][f"{bname}:{pname}"] = row
            worst = {k: (L0.names[int(np.argmax(np.abs(v)))], round(float(np.max(np.abs(v))), 2))
                     for k, v in row.items()}
            neck = L0.names.index("neck")
            print(f"{bname:15s} {pname:22s} worst {worst}  neck " +
                  " ".join(f"{k} {v[neck]:+.2f}" for k, v in row.items()), flush=True)
    for spec in filter(None, args.winding.split(",")):
        bname, pname = spec.split(":")
        body = body_data.load_body(bname)
        if pname == "a_pose":
            V = body.rest
        else:
            pose = body_data.load_pose(bname, pname)
            V = body_data.skin(topo, body, pose, frames=[0] if pose.frame_count > 1 else None)
        for k, L in layouts.items():
            div = part_volumes(L, V)
            wn = winding_volumes(L, V)
            rel = (wn - div) / div * 100
            out["winding"][f"{spec}:{k}"] = {"divergence_l": (div * 1000).tolist(), "winding_l": (wn * 1000).tolist()}
            print(f"winding {spec} {k}: max |winding - divergence| {np.abs(rel).max():.2f} % "
                  f"({L.names[int(np.argmax(np.abs(rel)))]}), per part " +
                  " ".join(f"{n} {r:+.2f}" for n, r in zip(L.names, rel)), flush=True)
    if args.output:
        with open(args.output, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
