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

from .inside import bvh_class, gc_paused, inside_vote_tree
from .mesh import closest_points_on_triangles
from .parts import closing_triangles, seam_vertices


# first search radius for the nearest surface point of a penetrating vertex (m)
NEAR_SEARCH = 0.02


def _slab_directions(k=32):
    """(k, 3) unit directions spread over a half sphere (a Fibonacci spiral): with both
    sides of each, 2k planes bounding a part's surface vertices (``CollisionModel.slabs``)."""
    i = np.arange(k) + 0.5
    polar, turn = np.arccos(1.0 - i / k), np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(turn) * np.sin(polar), np.sin(turn) * np.sin(polar), np.cos(polar)], axis=1)


SLAB_DIRECTIONS = _slab_directions()
# how far outside a part's slabs a point must be to be dropped, relative to the coordinates'
# size (+1 m): far above float64's rounding of the projections (1e-16) and the float32
# rounding of the tree's vertices and rays (6e-8), so a dropped point is truly outside
SLAB_MARGIN = 1e-6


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

    @classmethod
    def none(cls):
        """No vertex inside another part."""
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))


def body_yaw(vertices):
    """(3, 3) rotation about Z by the direction of sum_i w_i (v_i - mean)_xy, with w_i a
    fixed pseudo-random number in [-1, 1] per vertex index: a horizontal direction that turns
    and moves with the vertices (translation-invariant, equivariant under turns about Z)."""
    V = np.asarray(vertices, dtype=np.float64)
    i = np.arange(len(V), dtype=np.float64)
    w = 2.0 * ((np.sin(i * 12.9898 + 78.233) * 43758.5453) % 1.0) - 1.0
    a = w @ (V - V.mean(axis=0))
    if not np.isfinite(a[:2]).all() or np.hypot(a[0], a[1]) == 0.0:
        return None
    c, s = a[:2] / np.hypot(a[0], a[1])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _face_rings(tris):
    """For each triangle, itself and every triangle sharing a vertex with it, as CSR
    arrays (indptr (f + 1,), indices): rings differ in size (a seam fan's centroid is
    shared by dozens of triangles), so they are not padded."""
    f = len(tris)
    if f == 0:
        return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    import scipy.sparse as sp
    nv = int(tris.max()) + 1
    inc = sp.csr_matrix((np.ones(3 * f), (np.repeat(np.arange(f), 3), tris.reshape(-1))), shape=(f, nv))
    adj = (inc @ inc.T).tocsr()
    adj.sort_indices()
    return adj.indptr.astype(np.int64), adj.indices.astype(np.int64)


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
        self._surf_tris = [np.asarray(t, dtype=np.int64).reshape(-1, 3) for _, t in self._surf]
        self._surf_ring = [_face_rings(t) for t in self._surf_tris]
        # the same triangles and rings over all parts at once (triangles index the
        # snapshot's concatenated surface vertices ``SV``, rings the concatenated triangles):
        # one nearest-point pass per query instead of one per part (``_nearest64``)
        tri_counts = np.array([len(t) for t in self._surf_tris], dtype=np.int64)
        self._tri_starts = np.concatenate([[0], np.cumsum(tri_counts)[:-1]]).astype(np.int64)
        # all parts' surface vertices in one array (indices into the augmented vertices),
        # so a snapshot's boxes are a few reductions rather than a loop over parts
        self._surf_index = np.concatenate([used for used, _ in self._surf])
        sizes = np.array([len(used) for used, _ in self._surf], dtype=np.int64)
        self._surf_sizes = sizes
        self._surf_starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._surf_part = np.repeat(np.arange(layout.n_parts), sizes)
        self._all_tris = np.concatenate([t + self._surf_starts[q] for q, t in enumerate(self._surf_tris)])
        ptrs, idxs, off = [np.zeros(1, dtype=np.int64)], [], 0
        for q, (indptr, indices) in enumerate(self._surf_ring):
            ptrs.append(indptr[1:] + off)
            idxs.append(indices + self._tri_starts[q])
            off += len(indices)
        self._all_ring = (np.concatenate(ptrs), np.concatenate(idxs) if idxs else np.zeros(0, np.int64))
        # the seams as flat arrays: joints and radii of all of them in two reductions
        seams = seam_vertices(layout)
        self._seam_of = np.full((layout.n_parts, layout.n_parts), -1, dtype=np.int64)
        for k, (a, b) in enumerate(seams):
            self._seam_of[a, b] = self._seam_of[b, a] = k
        idx = list(seams.values())
        self._seam_idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        sizes = np.array([len(i) for i in idx], dtype=np.int64)
        self._seam_starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._seam_sizes = sizes
        self.ignore = np.zeros((layout.n_parts, n), dtype=bool)
        self._last = None   # the last fresh snapshot: its trees serve parts that did not move
        self._built = {}    # part -> (surface vertices, tree): the last tree built of each part
        self._slabs_of = {}  # part -> (surface vertices, slabs): the last slabs computed of each
        self.ray_rotation = None   # the ray directions' turn (``set_ray_frame``)
        #: drop the candidates outside a part's 64 slabs before its tree is built and cast
        #: (False: the boxes alone, as before; kept for the tests' comparisons)
        self.slabs = True

    def fresh(self):
        """A copy sharing the topology's surfaces and seams, with nothing ignored."""
        import copy
        other = copy.copy(self)
        other.ignore = np.zeros_like(self.ignore)
        other._last = None
        other._built = {}
        other._slabs_of = {}
        return other

    def set_ray_frame(self, vertices):
        """Turn the inside test's ray directions with the body (about Z) from now on.

        Ray parity is exact only away from grazing hits, and which triangles a ray grazes
        depends on its direction relative to the mesh: with directions fixed in world axes
        the same scene turned about Z called other vertices inside (a hand vertex 16 mm
        inside the belly in one and not in the other, measured), so the solve was not
        equivariant. The turn is that of a horizontal vector fixed to the body: the sum of
        the centred vertices weighted by a fixed pseudo-random number per vertex index, which
        turns with the vertices exactly and moves continuously with them (issue 12)."""
        V = np.asarray(vertices, dtype=np.float64)
        self.ray_rotation = body_yaw(V)
        self._last = None

    def ignore_rest_overlaps(self, rest_vertices):
        """Never repel a vertex from a part it is already inside in this rest shape
        (e.g. a heavy upper arm sunk into the neck where they touch): that overlap
        belongs to the shape, not to the pose."""
        self.set_ray_frame(rest_vertices)
        pen = self.penetrations(rest_vertices)
        self.ignore[pen.part, pen.vertex] = True
        self._last = None   # its answer no longer holds with these ignored
        return pen

    def _joint_arrays(self, V):
        """Joints (s, 3) and radii (s,) of the seams (indexed by ``_seam_of``), metres: as
        ``parts.seam_joints``, in two reductions."""
        if not len(self._seam_sizes):
            return np.zeros((0, 3)), np.zeros(0)
        P = V[self._seam_idx]
        C = np.add.reduceat(P, self._seam_starts, axis=0) / self._seam_sizes[:, None]
        d = P - np.repeat(C, self._seam_sizes, axis=0)
        rad = np.sqrt(np.maximum.reduceat(np.einsum("ij,ij->i", d, d), self._seam_starts))
        return C, rad

    def snapshot(self, vertices, previous=None):
        """Closed part surfaces of this configuration; their trees are built on first use.

        Holds each part's surface vertices, its axis-aligned box and its oriented box
        (principal axes of its surface vertices). Pass it to ``penetrations`` with
        per-part rigid transforms (relative to this configuration) to test moved parts
        without rebuilding their trees. ``previous``: a snapshot whose boxes serve the parts
        that have not moved since (the moved ones' are computed alone, which may round
        differently by ~1e-16 m: only for the boxes, a conservative filter before the exact
        inside test).
        """
        V = np.asarray(vertices, dtype=np.float64)
        aug, _, _ = closing_triangles(self.layout, V)
        SV = np.take(aug, self._surf_index, axis=0)
        sv = np.split(SV, self._surf_starts[1:])
        if previous is not None:
            # only the parts whose surface moved get new boxes (the others' are the same)
            moved = np.logical_or.reduceat(np.any(SV != previous["SV"], axis=1), self._surf_starts)
            if not moved.all():
                c, axes, lo, hi, corners = (x.copy() for x in previous["obb"])
                aabb = previous["aabb"].copy()
                q = np.flatnonzero(moved)
                if len(q):
                    sizes = self._surf_sizes[q]
                    idx = np.concatenate([np.arange(self._surf_starts[k], self._surf_starts[k] + self._surf_sizes[k])
                                          for k in q])
                    box = self._boxes(SV[idx], np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes)
                    for arr, new in zip((c, axes, lo, hi, corners, aabb), box):
                        arr[q] = new
                return {"V": V.copy(), "SV": SV, "sv": sv, "trees": {}, "obb": (c, axes, lo, hi, corners),
                        "aabb": aabb}
        c, axes, lo, hi, corners, aabb = self._boxes(SV, self._surf_starts, self._surf_sizes)
        return {"V": V.copy(), "SV": SV, "sv": sv, "trees": {}, "obb": (c, axes, lo, hi, corners), "aabb": aabb}

    def _boxes(self, SV, starts, sizes):
        """Each part's centroid, principal axes (rows), oriented box (lo, hi, its 8 corners)
        and axis-aligned box, from its surface vertices (concatenated: ``starts``, ``sizes``)."""
        part = np.repeat(np.arange(len(sizes)), sizes)
        c = np.add.reduceat(SV, starts, axis=0) / sizes[:, None]
        d = SV - np.take(c, part, axis=0)
        D = np.ascontiguousarray(d.T)
        # each part's 3x3 scatter: its six distinct sums of products, each one contiguous
        # column's reduceat (the same pairwise sums along each part's run as a reduceat of
        # the (t, 3, 3) outer products, bit for bit, at a tenth of the cost; x_i x_j = x_j x_i)
        scatter = np.empty((len(sizes), 3, 3))
        for i in range(3):
            for j in range(i, 3):
                scatter[:, i, j] = scatter[:, j, i] = np.add.reduceat(D[i] * D[j], starts)
        # principal axes (rows): eigenvectors of each part's 3x3 scatter
        axes = np.linalg.eigh(scatter)[1].transpose(0, 2, 1)
        # the coordinates along them: (a_i0 x + a_i1 y) + a_i2 z with each vertex's part's
        # axis entries, the order of the batched einsum over the gathered (t, 3, 3) axes this
        # replaces (the same bits, measured on every part of the bench's cases)
        lo = np.empty((len(sizes), 3))
        hi = np.empty((len(sizes), 3))
        for i in range(3):
            a0, a1, a2 = (np.take(np.ascontiguousarray(axes[:, i, j]), part) for j in range(3))
            loc = (a0 * D[0] + a1 * D[1]) + a2 * D[2]
            lo[:, i] = np.minimum.reduceat(loc, starts)
            hi[:, i] = np.maximum.reduceat(loc, starts)
        pick = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=bool)
        corners_loc = np.where(pick[None], hi[:, None, :], lo[:, None, :])       # (p, 8, 3)
        corners = np.einsum("pkj,pji->pki", corners_loc, axes) + c[:, None, :]
        aabb = np.stack([np.minimum.reduceat(SV, starts, axis=0), np.maximum.reduceat(SV, starts, axis=0)], axis=1)
        return c, axes, lo, hi, corners, aabb

    def last_snapshot(self, vertices):
        """The snapshot of the last fresh ``penetrations`` call, or of the one before it,
        if it was of these vertices (its trees are reused), else None. (Two are kept: a
        warm frame's start wins over its iteration on a third of the frames, and its
        push-out steps then start from the start's surfaces.)"""
        last = self._last
        for snap in (last, None if last is None else last.get("last")):
            if snap is not None and np.array_equal(snap["V"], vertices):
                return snap
        return None

    def _tree(self, snap, q):
        tree = snap["trees"].get(q)
        if tree is None:
            sv = snap["sv"][q]
            last = snap.get("last")
            built = self._built.get(q)
            if last is not None and q in last["trees"] and np.array_equal(last["sv"][q], sv):
                tree = last["trees"][q]   # local steps move a few parts: the others keep their trees
            elif built is not None and np.array_equal(built[0], sv):
                # the part's surface is exactly the one its last tree was built from (settle's
                # rounds of one frame move a few parts; a part not queried by the round between
                # has no tree in that snapshot): the same input, the same tree
                tree = built[1]
            else:
                # the triangle lists are kept as lists (faster to pass than arrays)
                tree = bvh_class().FromPolygons(sv.tolist(), self._surf[q][1], all_triangles=True)
                self._built[q] = (sv, tree)
            snap["trees"][q] = tree
        return tree

    def _in_slabs(self, snap, q, P):
        """(k,) bool: the points P (k, 3, the snapshot's frame) within part q's slabs: for
        each of ``SLAB_DIRECTIONS`` the range of its surface vertices' projections (the
        centroids of its seam fans included: every closing triangle's corners), widened by
        ``SLAB_MARGIN`` times (1 m + the largest coordinate). Computed once per snapshot and part."""
        slabs = snap.setdefault("slabs", {})
        got = slabs.get(q)
        if got is None:
            sv = snap["sv"][q]
            kept = self._slabs_of.get(q)
            if kept is not None and np.array_equal(kept[0], sv):
                got = kept[1]                       # the same surface as the last ones computed
            else:
                proj = sv @ SLAB_DIRECTIONS.T
                margin = SLAB_MARGIN * (1.0 + float(np.abs(sv).max()))
                got = (proj.min(axis=0) - margin, proj.max(axis=0) + margin)
                self._slabs_of[q] = (sv, got)
            slabs[q] = got
        lo, hi = got
        proj = P @ SLAB_DIRECTIONS.T
        return ((proj >= lo) & (proj <= hi)).all(axis=1)

    def _nearest64(self, SV, points, face):
        """Nearest points (k, 3) and distances (k,) on the parts' surfaces (``SV``: a
        snapshot's concatenated surface vertices) in float64, around the faces a float32
        ``find_nearest`` returned (indices into the concatenated triangles ``_all_tris``;
        each point's part is that of its face). Row by row the same operations as one part
        at a time: all of a query's penetrating points in one pass.

        The tree is float32 (~1e-7 m on a body 1-2 m from the origin), so the face it
        returns is one of those within ~1e-7 m of the nearest, a different one for every
        tiny change of the input, and its location is rounded: near an edge the two faces'
        nearest points differ by up to 0.05 mm (measured). Every face sharing a vertex with
        the returned one is measured again exactly and the nearest kept, so depths and push
        directions follow the vertices continuously (issue 12)."""
        tris, (indptr, indices) = self._all_tris, self._all_ring
        k = len(face)
        counts = indptr[face + 1] - indptr[face]
        row = np.repeat(np.arange(k), counts)
        first = np.cumsum(counts) - counts
        cand = indices[np.repeat(indptr[face], counts) + np.arange(int(counts.sum())) - np.repeat(first, counts)]
        pts = np.take(points, row, axis=0)
        t = np.take(tris, cand, axis=0)
        near = closest_points_on_triangles(pts, *(np.take(SV, t[:, j], axis=0) for j in range(3)))
        d = np.linalg.norm(pts - near, axis=1)
        # the nearest candidate of each point (rows are grouped by point)
        order = np.lexsort((d, row))
        best = order[first]
        return near[best], d[best]

    def penetrations(self, vertices, parts=None, candidates=None, snap=None, transforms=None):
        """Penetrations of ``vertices`` (n, 3). parts: restrict to these surfaces;
        candidates: (n,) bool, restrict to these vertices. snap, transforms: test
        against the surfaces of a snapshot moved by transforms = (R (p, 3, 3), o (p, 3))
        (x -> R x + o), as parts move in the rigid contact step; default: fresh."""
        lay = self.layout
        V = np.asarray(vertices, dtype=np.float64)
        full = parts is None and candidates is None
        if snap is None and full:
            kept = self.last_snapshot(V)
            if kept is not None and "pen" in kept:
                return kept["pen"]   # the same configuration as one of the last two fresh calls
        if snap is None:
            prev = self._last
            # a query of a few candidates (settle's later rounds): the parts that did not move
            # since the last snapshot keep their boxes
            snap = self.snapshot(V, previous=None if candidates is None else prev)
            if prev is not None:
                prev.pop("last", None)   # keep one snapshot back, not a chain
            snap["last"], self._last = prev, snap
            transforms = None
        label = lay.label
        p = lay.n_parts
        # the moved parts' boxes: the moved oriented box, and its axis-aligned box
        # (the surface's own box when nothing moved)
        c, axes, olo, ohi, corners = snap["obb"]
        box = snap["aabb"]
        if transforms is not None:
            R, o = transforms
            c = np.einsum("pij,pj->pi", R, c) + o
            axes = np.einsum("pkj,pij->pki", axes, R)          # rows R @ axis
            corners = np.einsum("pkj,pij->pki", corners, R) + o[:, None, :]
            box = np.stack([corners.min(axis=1), corners.max(axis=1)], axis=1)
        # every vertex against every other part's axis-aligned box, at once (p, n)
        # (comparisons written out per axis, into one buffer, over contiguous coordinate
        # rows: np.all over a length-3 axis is slow)
        # (with candidates, only their columns: a few of the vertices, in the same order)
        sub = None if candidates is None else np.flatnonzero(np.asarray(candidates, dtype=bool))
        mask = ~self.ignore if sub is None else ~self.ignore[:, sub]
        tmp = np.empty_like(mask)
        cols = np.ascontiguousarray(V.T if sub is None else V[sub].T)
        for k in range(3):
            x = cols[k][None, :]
            mask &= np.greater_equal(x, box[:, 0, k, None], out=tmp)
            mask &= np.less_equal(x, box[:, 1, k, None], out=tmp)
        if sub is None:
            mask[label, np.arange(len(V))] = False
        else:
            mask[label[sub], np.arange(len(sub))] = False
        if parts is not None:
            only = np.zeros(p, dtype=bool)
            only[list(parts)] = True
            mask &= only[:, None]
        # sorted by part: np.nonzero's pairs, from the flat indices (2-3x faster on a (p, n) mask)
        flat = np.flatnonzero(mask)
        qi = flat // mask.shape[1]
        vi = flat - qi * mask.shape[1]
        if sub is not None:
            vi = sub[vi]
        # then against the oriented boxes
        # (np.take for the points: the same values as fancy indexing, about twice as fast;
        # the axes indexed as before, see ``snapshot``)
        loc = np.einsum("kij,kj->ki", axes[qi], np.take(V, vi, axis=0) - np.take(c, qi, axis=0))
        inb = (loc >= np.take(olo, qi, axis=0)) & (loc <= np.take(ohi, qi, axis=0))
        ok = inb[:, 0] & inb[:, 1] & inb[:, 2]   # (np.all over a length-3 axis is slow)
        # seam neighbours overlap near their joint after skinning: only away from it
        sk = self._seam_of[qi, label[vi]]
        at = np.flatnonzero(ok & (sk >= 0))
        if at.size:
            joint, joint_rad = self._joint_arrays(V)
            d = V[vi[at]] - joint[sk[at]]
            ok[at[np.einsum("ij,ij->i", d, d) <= (self.joint_radius_factor * joint_rad[sk[at]]) ** 2]] = False
        qi, vi = qi[ok], vi[ok]
        bounds = np.searchsorted(qi, np.arange(p + 1))
        out_v, out_p, out_pts, out_face = [], [], [], []
        # (the tree builds' vertex lists and the casts' returned tuples are many small objects:
        # no garbage collection in between, ``inside.gc_paused``)
        with gc_paused():
            for q in np.flatnonzero(np.diff(bounds)):
                cand = vi[bounds[q]:bounds[q + 1]]
                if transforms is None:
                    R, o = None, None
                else:
                    R, o = transforms[0][q], transforms[1][q]
                lo, hi = box[q]
                extent = float(np.linalg.norm(hi - lo))
                P = V[cand] if R is None else (V[cand] - o) @ R  # into the snapshot's frame
                if self.slabs:
                    # a point outside a plane that has every vertex of the part's closed surface
                    # on its other side is outside the convex hull of that surface, so not inside
                    # it: provably conservative, like the boxes, but 2-4x tighter (at 53k vertices
                    # 23-75 % of the boxes' candidates are dropped, most of the ray casts)
                    keep = self._in_slabs(snap, q, P)
                    if not keep.all():
                        cand, P = cand[keep], P[keep]
                    if not len(cand):
                        continue                     # no tree built for this part
                tree = self._tree(snap, q)
                inside = inside_vote_tree(tree, P, extent, self.ray_rotation if R is None
                                          else (None if self.ray_rotation is None else R.T @ self.ray_rotation),
                                          symmetric=self.ray_rotation is not None)
                ins = cand[inside]
                if ins.size == 0:
                    continue
                face = np.empty(len(ins), dtype=np.int64)
                fn = tree.find_nearest
                for k, pt in enumerate(P[inside].tolist()):
                    # a bounded search prunes the tree (penetrations are mostly shallow)
                    loc, _, f, _ = fn(pt, NEAR_SEARCH)
                    if loc is None:
                        loc, _, f, _ = fn(pt)
                    face[k] = f
                out_v.append(ins)
                out_p.append(q)
                out_pts.append(P[inside])
                out_face.append(face + self._tri_starts[q])
        if not out_v:
            result = Penetrations.none()
        else:
            # the exact nearest points of every part's penetrating points at once (in the
            # snapshot's frame), then moved back with their parts
            near, dist = self._nearest64(snap["SV"], np.concatenate(out_pts), np.concatenate(out_face))
            sizes = [len(x) for x in out_v]
            part = np.repeat(np.array(out_p, dtype=np.int64), sizes)
            if transforms is not None:
                at = np.concatenate([[0], np.cumsum(sizes)])
                for j, q in enumerate(out_p):
                    near[at[j]:at[j + 1]] = near[at[j]:at[j + 1]] @ transforms[0][q].T + transforms[1][q]
            result = Penetrations(np.concatenate(out_v), part, near, dist)
        if transforms is None and full and snap is self._last:
            snap["pen"] = result   # a fresh snapshot's full answer (asked again for the same V)
        return result
