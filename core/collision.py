# SPDX-License-Identifier: GPL-3.0-or-later
"""Repulsion queries (paper Eq. 6): vertices inside other parts, and below the ground.

For each part, its closed surface (fans over the seams) goes into a BVHTree.
Candidate vertices are culled by the part's axis-aligned and oriented
bounding boxes (a point must lie in both, which is at least as tight as the
tighter of the two), then tested by ray parity; penetrating vertices get the
nearest point on that surface and its depth. Seam neighbours (parent and
child) always overlap near their joint after skinning, so between them only
vertices farther than ``joint_radius_factor`` seam radii from the joint count
(the same rule as the metrics).
"""

from dataclasses import dataclass

import numpy as np

from .inside import bvh_class, inside_vote_tree
from .parts import closing_triangles, seam_joints, seam_vertices


# first search radius for the nearest surface point of a penetrating vertex (m)
NEAR_SEARCH = 0.02


@dataclass
class Penetrations:
    """Vertices inside parts other than their own.

    vertex (k,): penetrating vertex; part (k,): the part it is inside; nearest (k, 3):
    nearest point on that part's closed surface; depth (k,) metres. A vertex inside
    several parts appears once per part.
    """

    vertex: np.ndarray
    part: np.ndarray
    nearest: np.ndarray
    depth: np.ndarray

    @property
    def energy(self):
        return float(np.sum(self.depth ** 2))


class CollisionModel:
    """Per-part closed surfaces of a topology, rebuilt for each vertex configuration."""

    def __init__(self, layout, joint_radius_factor=1.5):
        self.layout = layout
        self.joint_radius_factor = float(joint_radius_factor)
        n = layout.n_vertices
        aug, tris, part = closing_triangles(layout, np.zeros((n, 3)))
        self._surf = []
        for q in range(layout.n_parts):
            t = tris[part == q]
            used = np.unique(t)
            remap = np.full(len(aug), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            self._surf.append((used, remap[t].tolist()))
        self._seams = seam_vertices(layout)
        self.ignore = np.zeros((layout.n_parts, n), dtype=bool)
        self._by_label = np.argsort(layout.label, kind="stable")
        counts = np.bincount(layout.label, minlength=layout.n_parts)
        self._label_starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._last = None   # the last fresh snapshot: its trees serve parts that did not move

    def fresh(self):
        """A copy sharing the topology's surfaces and seams, with nothing ignored."""
        import copy
        other = copy.copy(self)
        other.ignore = np.zeros_like(self.ignore)
        other._last = None
        return other

    def ignore_rest_overlaps(self, rest_vertices):
        """Never repel a vertex from a part it is already inside in this rest shape
        (e.g. a heavy upper arm sunk into the neck where they touch): that overlap
        belongs to the shape, not to the pose."""
        pen = self.penetrations(rest_vertices)
        self.ignore[pen.part, pen.vertex] = True
        return pen

    def seam_joints(self, vertices):
        """{(a, b): (joint (3,), radius)} for adjacent parts, either order (metres)."""
        return seam_joints(vertices, self._seams)

    @staticmethod
    def _obb(pv):
        """Oriented box of pv from its principal axes: (centre, axes rows, lo, hi, corners (8, 3))."""
        c = pv.mean(axis=0)
        _, _, axes = np.linalg.svd(pv - c, full_matrices=False)
        loc = (pv - c) @ axes.T
        lo, hi = loc.min(axis=0), loc.max(axis=0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return c, axes, lo, hi, corners @ axes + c

    def snapshot(self, vertices):
        """Closed part surfaces of this configuration; their trees are built on first use.

        Pass it to ``penetrations`` with per-part rigid transforms (relative to this
        configuration) to test moved parts without rebuilding their trees.
        """
        V = np.asarray(vertices, dtype=np.float64)
        aug, _, _ = closing_triangles(self.layout, V)
        sv = [aug[used] for used, _ in self._surf]
        return {"V": V.copy(), "sv": sv, "trees": {}, "obb": [self._obb(x) for x in sv],
                "aabb": np.array([[x.min(axis=0), x.max(axis=0)] for x in sv])}

    def last_snapshot(self, vertices):
        """The snapshot of the last fresh ``penetrations`` call if it was of these
        vertices (its trees are reused), else None."""
        last = self._last
        if last is not None and np.array_equal(last["V"], vertices):
            return last
        return None

    def _tree(self, snap, q):
        tree = snap["trees"].get(q)
        if tree is None:
            last = snap.get("last")
            if last is not None and q in last["trees"] and np.array_equal(last["sv"][q], snap["sv"][q]):
                tree = last["trees"][q]   # local steps move a few parts: the others keep their trees
            else:
                # the triangle lists are kept as lists (faster to pass than arrays)
                tree = bvh_class().FromPolygons(snap["sv"][q].tolist(), self._surf[q][1], all_triangles=True)
            snap["trees"][q] = tree
        return tree

    def penetrations(self, vertices, parts=None, candidates=None, snap=None, transforms=None):
        """Penetrations of ``vertices`` (n, 3). parts: restrict to these surfaces;
        candidates: (n,) bool, restrict to these vertices. snap, transforms: test
        against the surfaces of a snapshot moved by transforms = (R (p, 3, 3), o (p, 3))
        (x -> R x + o), as parts move in the rigid contact step; default: fresh."""
        lay = self.layout
        V = np.asarray(vertices, dtype=np.float64)
        if snap is None:
            snap = self.snapshot(V)
            prev = self._last
            if prev is not None:
                prev.pop("last", None)   # keep one snapshot back, not a chain
            snap["last"], self._last = prev, snap
            transforms = None
        label = lay.label
        seams = self.seam_joints(V)
        out_v, out_p, out_n, out_d = [], [], [], []
        p = lay.n_parts
        # the moved parts' boxes: axis-aligned box of the moved oriented box (the
        # surface's own box when nothing moved), and the moved oriented box
        obbs = []
        box = snap["aabb"].copy()
        for q in range(p):
            c, axes, olo, ohi, corners = snap["obb"][q]
            if transforms is not None:
                R, o = transforms[0][q], transforms[1][q]
                c, axes, corners = R @ c + o, axes @ R.T, corners @ R.T + o
                box[q] = corners.min(axis=0), corners.max(axis=0)
            obbs.append((c, axes, olo, ohi))
        # the paper's box-box test on whole parts (vertex boxes against surface boxes),
        # then the vertices of overlapping parts against the boxes they overlap
        srt = V[self._by_label]
        vlo = np.minimum.reduceat(srt, self._label_starts, axis=0)
        vhi = np.maximum.reduceat(srt, self._label_starts, axis=0)
        over = np.all((vlo[:, None, :] <= box[None, :, 1, :]) & (vhi[:, None, :] >= box[None, :, 0, :]), axis=2)
        np.fill_diagonal(over, False)
        lists = [[] for _ in range(p)]
        cmask = None if candidates is None else np.asarray(candidates, dtype=bool)
        for r in np.flatnonzero(over.any(axis=1)):
            qs = np.flatnonzero(over[r])
            mem = lay.members[r]
            P = V[mem][:, None, :]
            ib = np.all((P >= box[qs, 0][None]) & (P <= box[qs, 1][None]), axis=2)
            for j, q in enumerate(qs):
                sel = mem[ib[:, j]]
                if sel.size:
                    lists[q].append(sel)
        for q in (range(p) if parts is None else parts):
            if not lists[q]:
                continue
            cand = np.concatenate(lists[q])
            cand = cand[~self.ignore[q, cand]]
            if cmask is not None:
                cand = cand[cmask[cand]]
            if cand.size == 0:
                continue
            c, axes, olo, ohi = obbs[q]
            loc = (V[cand] - c) @ axes.T
            cand = cand[np.all((loc >= olo) & (loc <= ohi), axis=1)]
            if cand.size == 0:
                continue
            if transforms is None:
                R, o = None, None
            else:
                R, o = transforms[0][q], transforms[1][q]
            lo, hi = box[q]
            # seam neighbours: only away from their joint
            keep = np.ones(len(cand), dtype=bool)
            for r in np.flatnonzero(lay.adjacent[q]):
                key = (min(q, r), max(q, r))
                if key not in seams:
                    continue
                c, rad = seams[key]
                sel = label[cand] == r
                if np.any(sel):
                    near = np.linalg.norm(V[cand[sel]] - c, axis=1) <= self.joint_radius_factor * rad
                    keep[np.flatnonzero(sel)[near]] = False
            cand = cand[keep]
            if cand.size == 0:
                continue
            tree = self._tree(snap, q)
            extent = float(np.linalg.norm(hi - lo))
            P = V[cand] if R is None else (V[cand] - o) @ R  # into the snapshot's frame
            inside = inside_vote_tree(tree, P, extent)
            ins = cand[inside]
            if ins.size == 0:
                continue
            near = np.empty((len(ins), 3))
            dist = np.empty(len(ins))
            fn = tree.find_nearest
            for k, pt in enumerate(P[inside].tolist()):
                # a bounded search prunes the tree (penetrations are mostly shallow)
                loc, _, _, d = fn(pt, NEAR_SEARCH)
                if loc is None:
                    loc, _, _, d = fn(pt)
                near[k] = loc
                dist[k] = d
            if R is not None:
                near = near @ R.T + o
            out_v.append(ins)
            out_p.append(np.full(len(ins), q))
            out_n.append(near)
            out_d.append(dist)
        if not out_v:
            return Penetrations(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))
        return Penetrations(np.concatenate(out_v), np.concatenate(out_p), np.concatenate(out_n),
                            np.concatenate(out_d))
