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

from .inside import build_tree, inside_mask_tree
from .parts import closing_triangles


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
        # seam vertex sets between adjacent parts (both sides' loops)
        self._seams = {}
        p = layout.n_parts
        for a in range(p):
            for b in range(a + 1, p):
                if not layout.adjacent[a, b]:
                    continue
                sel = [layout.loops[k] for k in range(len(layout.loops))
                       if {int(layout.loop_part[k]), int(layout.loop_neighbor[k])} == {a, b}]
                if sel:
                    self._seams[(a, b)] = np.unique(np.concatenate(sel))
        self.ignore = np.zeros((layout.n_parts, n), dtype=bool)
        self._by_label = np.argsort(layout.label, kind="stable")
        counts = np.bincount(layout.label, minlength=layout.n_parts)
        self._label_starts = np.concatenate([[0], np.cumsum(counts)[:-1]])

    def fresh(self):
        """A copy sharing the topology's surfaces and seams, with nothing ignored."""
        import copy
        other = copy.copy(self)
        other.ignore = np.zeros_like(self.ignore)
        return other

    def ignore_rest_overlaps(self, rest_vertices):
        """Never repel a vertex from a part it is already inside in this rest shape
        (e.g. a heavy upper arm sunk into the neck where they touch): that overlap
        belongs to the shape, not to the pose."""
        pen = self.penetrations(rest_vertices)
        self.ignore[pen.part, pen.vertex] = True
        return pen

    def seam_joints(self, vertices):
        """{(a, b): (joint (3,), radius)} for adjacent parts, a < b (metres)."""
        out = {}
        for key, idx in self._seams.items():
            c = vertices[idx].mean(axis=0)
            out[key] = (c, float(np.linalg.norm(vertices[idx] - c, axis=1).max()))
        return out

    @staticmethod
    def _obb_mask(points, pv):
        """Points inside the oriented box of the principal axes of pv."""
        c = pv.mean(axis=0)
        _, _, axes = np.linalg.svd(pv - c, full_matrices=False)
        loc = (pv - c) @ axes.T
        olo, ohi = loc.min(axis=0), loc.max(axis=0)
        pl = (points - c) @ axes.T
        return ((pl[:, 0] >= olo[0]) & (pl[:, 0] <= ohi[0]) & (pl[:, 1] >= olo[1]) & (pl[:, 1] <= ohi[1])
                & (pl[:, 2] >= olo[2]) & (pl[:, 2] <= ohi[2]))

    def _candidates(self, V, q, sv, lo, hi, vlo, vhi, candidates):
        """Vertices of other parts inside q's axis-aligned and oriented boxes.

        First the paper's box-box test on whole parts (AABBs of their vertices),
        then a per-vertex test against both boxes of q.
        """
        lay = self.layout
        hit = np.all((vlo <= hi) & (vhi >= lo), axis=1)
        hit[q] = False
        out = []
        for r in np.flatnonzero(hit):
            mem = lay.members[r]
            P = V[mem]
            m = ((P[:, 0] >= lo[0]) & (P[:, 0] <= hi[0]) & (P[:, 1] >= lo[1]) & (P[:, 1] <= hi[1])
                 & (P[:, 2] >= lo[2]) & (P[:, 2] <= hi[2]))
            m &= ~self.ignore[q, mem]
            if candidates is not None:
                m &= candidates[mem]
            if np.any(m):
                out.append(mem[m])
        if not out:
            return np.zeros(0, dtype=np.int64)
        cand = np.concatenate(out)
        return cand[self._obb_mask(V[cand], sv)]

    def snapshot(self, vertices):
        """Closed part surfaces of this configuration; their trees are built on first use.

        Pass it to ``penetrations`` with per-part rigid transforms (relative to this
        configuration) to test moved parts without rebuilding their trees.
        """
        V = np.asarray(vertices, dtype=np.float64)
        aug, _, _ = closing_triangles(self.layout, V)
        return {"sv": [aug[used] for used, _ in self._surf], "trees": {}}

    def _tree(self, snap, q):
        tree = snap["trees"].get(q)
        if tree is None:
            tree = snap["trees"][q] = build_tree(snap["sv"][q], self._surf[q][1])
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
            transforms = None
        label = lay.label
        seams = self.seam_joints(V)
        out_v, out_p, out_n, out_d = [], [], [], []
        srt = V[self._by_label]
        vlo = np.minimum.reduceat(srt, self._label_starts, axis=0)
        vhi = np.maximum.reduceat(srt, self._label_starts, axis=0)
        for q in (range(lay.n_parts) if parts is None else parts):
            sv0 = snap["sv"][q]
            if transforms is None:
                R, o, sv = None, None, sv0
            else:
                R, o = transforms[0][q], transforms[1][q]
                sv = sv0 @ R.T + o
            lo, hi = sv.min(axis=0), sv.max(axis=0)
            cand = self._candidates(V, q, sv, lo, hi, vlo, vhi, candidates)
            if cand.size == 0:
                continue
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
            inside = inside_mask_tree(tree, P, extent)
            ins = cand[inside]
            if ins.size == 0:
                continue
            near = np.empty((len(ins), 3))
            dist = np.empty(len(ins))
            fn = tree.find_nearest
            for k, pt in enumerate(P[inside].tolist()):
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
