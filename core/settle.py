# SPDX-License-Identifier: GPL-3.0-or-later
"""Settle a character mesh driven through a binding, on the character's own surface.

The solver keeps the fitted template's vertices out of other parts and above the
ground; the character's vertices lie between the template's (a denser or differently
laid surface), so in a deep crease (the belly on the thigh when sitting) the
character's surface can enter a non-adjacent part where no template vertex does:
2.5-5 mm measured before this step (docs/topology.md). And where the solver crushes
a crease (armpit, groin, palm) the character's faces that bridge it (corners bound on
both sides, the template's normals under them turned by 100-170 degrees) turn over: a
few faces per pose (the bound offsets are not the cause: without them more flip). ``Settler`` repairs both on the character's mesh,
after ``binding.evaluate``:

1. **Folds**: the faces the binding flipped (``binding.FlipCheck``: the face turned
   against its bound template normals; only those not carried from a fold of the template
   itself) are untangled (``Settler.untangle``, through ``fold_repair``): their corners
   (and up to two rings more) move to minimise a penalty on each nearby face's orientation
   against its bound template normals plus a membrane term on the edges, the ring around
   them fixed -- the faces bridging a crease the solver crushed (groin, armpit, palm, back
   of the knee) end on the template's side of it. (``Settler.unfold``, the earlier harmonic
   fill, is kept as ``method="relax"``: it left 1-9 faces folded per pose.)
   **Contacts** (``drive(..., keep_contacts=True)``, before the pushes): where the solved
   template's surface is within ``contact_reach`` of a part it is not adjacent to (a hand on
   the belly, palm on palm), each template vertex there should have the point of the
   character's surface where it sat at rest (``binding.surface_points``) follow it. The
   binding alone need not: a character whose fingers are fused (a voxel remesh, a mitten
   hand) binds its palm between two fingers to one of them, and when the solve moves the
   fingers apart that point stays with the other finger (clapping onto a 7 mm voxel remesh:
   the character's palm points 7 mm off the template's, 218 of 1560 pairs lost while the
   template kept all). Such points (``snap``: more than ``contact_tolerance`` off) are moved
   onto the template's vertex (plus the rest offset), the displacement carried to the
   corners of their triangles and spread over ``rings`` rings like a push.
2. **Penetrations**: the character's vertices inside another part's closed surface
   (``core.collision`` on the character's own ``PartLayout``, the part labels carried
   through the binding; overlaps already present in the character's rest shape are
   ignored, as the solver does; seam neighbours only away from their joint, the
   metrics' rule), deeper than ``tolerance``, and the vertices below the ground, each
   get a push to the nearest point of that surface (the ground) plus ``margin``. The
   pushes spread over ``rings`` rings of neighbours as a harmonic displacement field
   (zero beyond them), so a pushed vertex takes its neighbourhood along instead of
   making a spike (which would fold faces). Repeated for at most ``rounds`` rounds
   (later rounds test only the moved vertices).

3. **Part volumes** (``drive(..., keep_volumes=True)``): each part of the character should
   change its volume as the template's same part did in the solve (``volume_targets``); a
   part further than ``volume_tolerance`` from it after the pushes is brought back by a
   smooth offset along its normals (``Settler.keep_volumes``, the pushed vertices held),
   and what moved is tested once more. Where the binding's sampling of the template is
   wrong (fingers bound across two template fingers) the solve's motion changed the
   character's hand by up to 10.8 % while the template kept its own within 0.4 %.

Without a part off its volume nothing else moves: the vertices outside these small regions
keep exactly the binding's positions. Units: metres.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .collision import CollisionModel
from .mesh import cross, unique_edges


#: Metres a vertex may stay inside a part where pushing it all the way out folds a face (the
#: last repair of ``drive``; a quarter of issue #13's 2 mm).
FOLD_DEPTH = 5e-4
#: Rounds of that last repair.
FINAL_ROUNDS = 3


@dataclass
class SettleReport:
    """What a ``Settler`` call did: pushed (vertices pushed out of a part or above the
    ground, counted once), deepest_mm (the deepest penetration found, first round),
    moved (vertices that moved at all), unfolded (vertices moved to repair folds),
    rounds (penetration rounds run), seconds (wall time); with ``drive``: folds (faces the
    binding flipped, before repair), folds_left (after)."""

    pushed: int = 0
    deepest_mm: float = 0.0
    moved: int = 0
    unfolded: int = 0
    rounds: int = 0
    seconds: float = 0.0
    folds: int = 0
    folds_left: int = 0
    rounds_detail: list = field(default_factory=list)
    volume_parts: list = field(default_factory=list)
    snapped: int = 0             # template contact points the character's surface was moved onto


def _adjacency(n, polygons):
    e = unique_edges(polygons)
    A = sp.csr_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]),
                                            np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n))
    A.data[:] = 1.0
    return A


def _grow(A, mask, rings):
    """The vertex mask grown by ``rings`` rings of neighbours."""
    m = mask.copy()
    for _ in range(rings):
        m = m | (A @ m.astype(np.float64) > 0)
    return m


def _near_moved(settler, before, after, moved):
    """(m,) bool: the vertices that can be inside a part after ``moved`` vertices went from
    ``before`` to ``after`` (both (m, 3)): those moved and their ring, and every vertex within
    the spheres around the faces at the moved vertices, at both positions (moving a vertex
    moves its faces: on a coarse mesh they sweep over vertices several rings away, which end
    inside the part although none of them moved -- a thigh vertex 8 mm inside the other on a
    4,015-vertex mesh, unseen by a test of the moved vertices' ring)."""
    from scipy.spatial import cKDTree

    near = _grow(settler.A, moved, 1)
    if not moved.any():
        return near
    faces = np.unique(settler._poly[moved[settler._corners]])
    corner = np.isin(settler._poly, faces)
    ids, fid = settler._corners[corner], settler._poly[corner]
    order = np.searchsorted(faces, fid)
    count = np.bincount(order, minlength=len(faces))[:, None]
    centres, radii = [], []
    for X in (before, after):
        P = X[ids]
        centre = np.stack([np.bincount(order, weights=P[:, c], minlength=len(faces)) for c in range(3)], 1) / count
        radius = np.zeros(len(faces))
        np.maximum.at(radius, order, np.linalg.norm(P - centre[order], axis=1))
        centres.append(centre)
        radii.append(radius + settler.margin)
    centre, radius = np.vstack(centres), np.concatenate(radii)
    # the vertices in the spheres' box first (one pass over the mesh), a tree of those only
    lo, hi = (centre - radius[:, None]).min(0), (centre + radius[:, None]).max(0)
    box = np.flatnonzero(np.all((after >= lo) & (after <= hi), axis=1))
    if len(box):
        for hits in cKDTree(after[box]).query_ball_point(centre, radius):
            near[box[hits]] = True
    return near


def _vertex_normals_at(V, triangles, at):
    """``mesh.vertex_normals(V, triangles, return_area=True)`` at the vertices ``at`` only
    ((k,) ascending ids): each from the face normals of its own triangles, summed in the
    same order (the same values bit for bit)."""
    from .mesh import _face_normals, _incidence
    n = len(V)
    inc = _incidence(np.asarray(triangles, dtype=np.int64), n)
    rows = inc.blocks[np.concatenate([at, at + n, at + 2 * n])]
    faces = np.unique(rows.indices)
    fn = np.zeros((inc.blocks.shape[1], 3))
    fn[faces] = _face_normals(V, inc.corners[:, faces])
    w = np.zeros(len(fn))
    w[faces] = 0.5 * np.sqrt(np.einsum("ij,ij->i", fn[faces], fn[faces]))
    k = len(at)
    acc, a = rows @ fn, rows @ w
    acc = (acc[:k] + acc[k:2 * k]) + acc[2 * k:]
    x, y, z = acc[:, 0], acc[:, 1], acc[:, 2]
    ln = np.sqrt((x * x + y * y) + z * z)[:, None]
    return acc / np.where(ln > 0, ln, 1.0), ((a[:k] + a[k:2 * k]) + a[2 * k:]) / 3.0


def _some_part_volumes(layout, V, parts):
    """(p,) ``volume.part_volumes`` of the ``parts`` (ids) alone (the others zero): only
    their triangles are summed, in the same order (the same values bit for bit)."""
    from .volume import _terms
    _, aug, tris, part = _terms(layout, V)
    keep = np.zeros(layout.n_parts, dtype=bool)
    keep[parts] = True
    sel = keep[part]
    T = np.take(aug, tris[sel], axis=0)
    vol = np.einsum("ij,ij->i", T[:, 0], cross(T[:, 1], T[:, 2])) / 6.0
    return np.bincount(part[sel], weights=vol, minlength=layout.n_parts)


def _harmonic(A, fixed_values, fixed, free):
    """Values (k, 3) on the ``free`` vertices (indices) minimising the sum over edges of
    squared differences, the ``fixed`` vertices (indices) holding ``fixed_values`` and
    every other vertex zero: the graph Laplacian system L_FF x = A_FC v."""
    if not len(free):
        return np.zeros((0, 3))
    deg = np.asarray(A.sum(axis=1)).ravel()
    L_ff = (sp.diags(deg[free]) - A[free][:, free]).tocsc()
    rhs = A[free][:, fixed] @ fixed_values
    return np.asarray(spla.splu(L_ff).solve(np.asarray(rhs)))


class Settler:
    """Settle driven frames of one character (its part layout and rest shape).

    layout: ``core.parts.PartLayout`` of the character's own polygons with the labels
    carried through the binding; rest: (m, 3) the character's rest vertices (its rest
    overlaps are not repaired); polygons: the character's polygons. margin, tolerance:
    metres; rings: spread of a push over neighbours; fold_rings: rings relaxed around a
    fold; rounds: penetration rounds; ground: the ground height (None: no ground).
    """

    def __init__(self, layout, rest, polygons, margin: float = 2e-4, tolerance: float = 2e-4,
                 rings: int = 3, fold_rings: int = 1, rounds: int = 3, ground: float | None = 0.0,
                 joint_radius_factor: float = 1.5, volume_tolerance: float = 0.005):
        from .volume import part_volumes
        self.layout = layout
        self.volume_tolerance = float(volume_tolerance)
        self.rest_volumes = part_volumes(layout, np.asarray(rest, dtype=np.float64))
        self.margin, self.tolerance = float(margin), float(tolerance)
        self.rings, self.fold_rings, self.rounds = int(rings), int(fold_rings), int(rounds)
        self.ground = ground
        self.model = CollisionModel(layout, joint_radius_factor)
        self.model.ignore_rest_overlaps(np.asarray(rest, dtype=np.float64))
        self.A = _adjacency(layout.n_vertices, polygons)
        from .mesh import _polygon_arrays
        self._corners, _, sizes = _polygon_arrays(polygons)
        self._poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
        self._edges = unique_edges(polygons)
        self._flip_checks = {}      # binding id -> FlipCheck (built on first ``drive``)
        self._polygons = polygons
        self._blend = None          # (m, p) part blend weights (``keep_volumes``, on first use)
        self._template_layouts = {}  # binding id -> (binding, template PartLayout, its bound volumes)
        self._contact_points = {}    # binding id -> (binding, SurfacePoints, rest offsets)

    def unfold(self, vertices, flipped, rings=None):
        """Relax the vertices of the flipped faces ((f,) bool over the character's
        polygons) and ``rings - 1`` rings more (default ``fold_rings``): harmonic fill
        from the ring around them. Returns (vertices, count)."""
        V = np.array(vertices, dtype=np.float64)
        flipped = np.asarray(flipped, dtype=bool)
        if not flipped.any():
            return V, 0
        mask = np.zeros(len(V), dtype=bool)
        mask[self._corners[flipped[self._poly]]] = True
        mask = _grow(self.A, mask, (self.fold_rings if rings is None else rings) - 1)
        ring = _grow(self.A, mask, 1) & ~mask
        free, fixed = np.flatnonzero(mask), np.flatnonzero(ring)
        V[free] = _harmonic(self.A, V[fixed], fixed, free)
        return V, int(len(free))

    def untangle(self, vertices, bad, check, template_posed, rings: int = 1, floor: float = 0.1,
                 stiffness: float = 0.01, anchor: float = 1e-4, iterations: int = 200, fixed=None,
                 pose=None):
        """Repair flipped faces by moving the vertices of the ``bad`` polygons ((f,) bool) and
        ``rings - 1`` rings more, the ring around them fixed: minimise

            sum_f relu(floor - s_f / a_f)^2 + stiffness sum_e |d_e - d0_e|^2 / h^2
                                             + anchor sum_v |x_v - x0_v|^2 / h^2

        over the faces f touching a moved vertex (those not already flipped at rest), with
        s_f = N_f . r_f the face's Newell vector along its unit reference normal r_f
        (``check.reference``: the bound template normals, the flip criterion itself), a_f
        twice its rest area, d_e the edge vectors (d0 the given ones: the displacement
        spreads like a membrane instead of making a spike) and h the region's mean rest edge
        length. A face ends with s_f > 0 when the region allows it (its orientation agrees
        with the template's). ``check``: the ``binding.FlipCheck`` of this character;
        ``fixed``: optional (m,) bool of vertices that must not move; ``pose``:
        ``check.pose(template_posed)`` if already computed. Conjugate gradients on the few
        hundred coordinates, stopped once every face of the region is clearly unfolded
        (s_f / a_f > floor / 4). Returns (vertices, moved vertex count)."""
        from scipy.optimize import minimize

        V = np.array(vertices, dtype=np.float64)
        bad = np.asarray(bad, dtype=bool)
        if not bad.any():
            return V, 0
        corners, nxt, prv, poly = check.corners, check.next, check.prev, check.poly
        mask = np.zeros(len(V), dtype=bool)
        mask[corners[bad[poly]]] = True
        mask = _grow(self.A, mask, rings - 1)
        if fixed is not None:
            mask &= ~np.asarray(fixed, dtype=bool)
        free = np.flatnonzero(mask)
        if not len(free):
            return V, 0
        faces = check.faces_of(mask)                         # (ascending; the region's few)
        faces = faces[check.rest_side[faces]]
        sizes = check.sizes[faces]                           # their corners, in order
        kf = np.repeat(np.arange(len(faces)), sizes)
        k = check.starts[faces].repeat(sizes) + np.arange(int(sizes.sum())) - (np.cumsum(sizes) - sizes).repeat(sizes)
        ref = (check.reference(template_posed) if pose is None else pose[0])[faces]
        ref /= np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-15)
        kv, kn, kp = corners[k], nxt[k], prv[k]
        a = np.maximum(check.rest_area2[faces], 1e-14)
        e = self._edges
        e = e[mask[e[:, 0]] | mask[e[:, 1]]]
        h = max(float(np.linalg.norm(check.rest[e[:, 0]] - check.rest[e[:, 1]], axis=1).mean()), 1e-9)
        # the few vertices involved, renumbered (the free ones first)
        used = np.unique(np.concatenate([free, kv, e.ravel()]))
        used = np.concatenate([free, used[~mask[used]]])
        local = np.full(len(V), -1, dtype=np.int64)
        local[used] = np.arange(len(used))
        kv, kn, kp, e = local[kv], local[kn], local[kp], local[e]
        X0 = V[used].copy()
        d0 = X0[e[:, 0]] - X0[e[:, 1]]
        nf, nfree = len(faces), len(free)
        w = stiffness / (h * h)
        rk = ref[kf]
        scatter = np.concatenate([kv, e[:, 0], e[:, 1]])

        def positions(y):                                # y: displacements of the free vertices / h
            P = X0.copy()
            P[:nfree] += h * y.reshape(-1, 3)
            return P

        def ratio(P):
            return np.bincount(kf, weights=np.einsum("ij,ij->i", cross(P[kv], P[kn]), rk), minlength=nf) / a

        def energy(y):
            P = positions(y)
            g = np.maximum(floor - ratio(P), 0.0)
            d = P[e[:, 0]] - P[e[:, 1]] - d0
            # one bincount over the three scatters in their order: np.add.at's sums, bit for bit
            terms = np.concatenate([(-2.0 * g / a)[kf, None] * cross(rk, P[kp] - P[kn]), 2.0 * w * d, -2.0 * w * d])
            grad = np.stack([np.bincount(scatter, weights=terms[:, j], minlength=len(P)) for j in range(3)], axis=1)
            total = float((g * g).sum() + w * (d * d).sum() + anchor * (y * y).sum())
            return total, h * grad[:nfree].ravel() + 2.0 * anchor * y

        state = {}

        def done(y):                                     # every face of the region clearly unfolded
            if ratio(positions(y)).min() > 0.25 * floor:
                state["y"] = np.array(y)
                raise StopIteration

        y = np.zeros(3 * nfree)
        if ratio(X0).min() <= 0.25 * floor:
            try:
                y = minimize(energy, y, jac=True, method="CG", callback=done,
                             options={"maxiter": int(iterations), "gtol": 1e-10}).x
            except StopIteration:                        # a scipy that lets the callback's exception out
                pass
            y = state.get("y", y)
        V[free] = X0[:nfree] + h * y.reshape(-1, 3)
        return V, int(len(free))

    def keep_volumes(self, vertices, targets, parts, held=None, steps: int = 2):
        """The vertices (m, 3) with each of ``parts`` ((p,) bool) brought to its ``targets``
        volume ((p,) m^3) by a smooth offset along the normals: ``volume.volume_correction``
        with the parts' blend weights (``warm_start.blend_weights``: no ridge at a seam), only
        the chosen parts' columns (the other parts' vertices move only within the blend's
        few rings of a chosen part's seam), ``held`` ((m,) bool) vertices not moving (the
        pushed ones: a contact holds them, the flesh it displaced bulges elsewhere on the
        part). ``steps`` first-order steps. Returns (vertices, (m,) bool moved)."""
        from .volume import part_volumes
        from .warm_start import blend_weights

        V = np.array(vertices, dtype=np.float64)
        parts = np.flatnonzero(np.asarray(parts, dtype=bool))
        moved = np.zeros(len(V), dtype=bool)
        if not len(parts):
            return V, moved
        if self._blend is None:
            self._blend = blend_weights(self.layout, self._polygons)
        W = self._blend[:, parts]
        touched = W.sum(1) > 1e-9
        free = touched if held is None else touched & ~np.asarray(held, dtype=bool)
        # only the free vertices move: normals, areas and offsets are computed there alone
        # and the volumes of the chosen parts alone (the same sums as the whole mesh's, bit
        # for bit: every other vertex's area and offset is zero)
        at = np.flatnonzero(free)
        Wf, label = W[at], self.layout.label[at]
        for step in range(int(steps)):
            normals, area = _vertex_normals_at(V, self.layout.triangles, at)
            # (the first step's volumes are those ``__call__`` just computed: kept by part_volumes)
            now = part_volumes(self.layout, V) if step == 0 else _some_part_volumes(self.layout, V, parts)
            dV = np.asarray(targets, dtype=np.float64)[parts] - now[parts]
            # M[P, Q] = sum over P's vertices of area * W[:, Q]
            M = np.stack([np.bincount(label, weights=area * Wf[:, k], minlength=self.layout.n_parts)
                          for k in range(len(parts))], axis=1)[parts]
            s = np.linalg.lstsq(M, dV, rcond=1e-9)[0]
            off = Wf @ s
            V[at] = V[at] + normals * off[:, None]
            moved[at] |= off != 0.0
        return V, moved

    def pushes(self, V, candidates=None):
        """(m, 3) push per vertex (zero for most) and the deepest penetration (m)."""
        push = np.zeros_like(V)
        depth = np.zeros(len(V))
        if candidates is not None and not np.any(candidates):
            return push, depth
        pen = self.model.penetrations(V, candidates=candidates)
        if len(pen.vertex):
            deep = pen.depth > self.tolerance
            v, d, near = pen.vertex[deep], pen.depth[deep], pen.nearest[deep]
            order = np.argsort(d)                       # the deepest entry of a vertex wins
            v, d, near = v[order], d[order], near[order]
            direction = near - V[v]
            direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
            push[v] = near + self.margin * direction - V[v]
            depth[v] = d
        if self.ground is not None:
            below = V[:, 2] < self.ground - self.tolerance
            if candidates is not None:
                below &= candidates
            dz = self.ground + self.margin - V[below, 2]
            push[below, 2] = np.maximum(push[below, 2], dz)
            depth[below] = np.maximum(depth[below], dz - self.margin)
        return push, depth

    def __call__(self, vertices, flipped=None, volumes=None):
        """Settle one frame (m, 3). flipped: optional (f,) bool, the character's faces
        flipped by the binding (``binding.flip_mask``). volumes: optional (p,) part volumes
        (m^3) the frame should have: after the pushes, each part further than
        ``volume_tolerance`` from its target is brought back to it (``keep_volumes``, the
        pushed vertices held), then the vertices that moved are tested once more.
        Returns (vertices, SettleReport)."""
        t0 = time.perf_counter()
        rep = SettleReport()
        V0 = np.asarray(vertices, dtype=np.float64)
        V = V0.copy()
        if flipped is not None:
            V, rep.unfolded = self.unfold(V, flipped)
        pushed = self._push_rounds(V, rep, self.rounds)
        V = pushed[0]
        if volumes is not None:
            from .volume import part_volumes
            target = np.asarray(volumes, dtype=np.float64)
            off = np.abs(part_volumes(self.layout, V) - target) > self.volume_tolerance * np.abs(target)
            rep.volume_parts = [self.layout.names[q] for q in np.flatnonzero(off)]
            if off.any():
                V, moved = self.keep_volumes(V, target, off, held=pushed[1])
                again = SettleReport()
                V, more = self._push_rounds(V, again, 1, candidates=_grow(self.A, moved, 1))
                pushed = (V, pushed[1] | more)
        rep.pushed = int(pushed[1].sum())
        rep.moved = int(np.any(V != V0, axis=1).sum())
        rep.seconds = time.perf_counter() - t0
        return V, rep

    def contact_snap(self, vertices, template_posed, template_triangles, points, offsets, template_layout, reach,
                     tolerance):
        """(vertices, (m,) moved, count): the character's surface moved onto the solved
        template where the template touches a non-adjacent part (see the module docstring).
        vertices (m, 3) and template_posed (n, 3) in one space (the binding's); points: the
        template vertices' ``binding.SurfacePoints`` on the character's rest (only those
        within ``tolerance`` x 2 of it take part: a template vertex inside a fused region
        has no surface of its own); offsets: (n,) where each such point sat from its
        template vertex at rest, along the template's vertex normal (its triangles:
        ``template_triangles``); template_layout: the template's ``PartLayout``."""
        from scipy.spatial import cKDTree

        from .mesh import vertex_normals
        V = np.asarray(vertices, dtype=np.float64)
        T = np.asarray(template_posed, dtype=np.float64)
        dev = T + offsets[:, None] * vertex_normals(T, template_triangles) - points.evaluate(V)
        off = np.flatnonzero((np.einsum("ij,ij->i", dev, dev) > tolerance ** 2)
                             & (points.distance <= 2.0 * tolerance))
        moved = np.zeros(len(V), dtype=bool)
        if not len(off):
            return V, moved, 0
        lab, adj = template_layout.label, template_layout.adjacent
        near = cKDTree(T).query_ball_point(T[off], reach)
        counts = np.fromiter(map(len, near), dtype=np.int64, count=len(near))
        js = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
        vs = np.repeat(off, counts)
        other = (lab[js] != lab[vs]) & ~adj[lab[vs], lab[js]]
        touching = np.bincount(np.repeat(np.arange(len(off)), counts), weights=other, minlength=len(off)) > 0
        snap = off[touching]
        if not len(snap):
            return V, moved, 0
        corners, w = points.triangles[snap].ravel(), points.weights[snap].ravel()
        wsum = np.bincount(corners, weights=w, minlength=len(V))
        D = np.zeros_like(V)
        for c in range(3):
            D[:, c] = np.bincount(corners, weights=w * np.repeat(dev[snap, c], 3), minlength=len(V))
        fixed = np.flatnonzero(wsum > 0)
        D[fixed] /= wsum[fixed, None]
        moved[fixed] = True
        region = _grow(self.A, moved, self.rings)
        free = np.flatnonzero(region & ~moved)
        D[free] = _harmonic(self.A, D[fixed], fixed, free)
        return V + D, region, int(len(snap))

    def _push_rounds(self, V, rep, rounds, candidates=None):
        """Up to ``rounds`` rounds of pushes (see the module docstring); (vertices, (m,) bool
        pushed). ``rep`` gets the rounds' details."""
        pushed = np.zeros(len(V), dtype=bool)
        for k in range(rounds):
            push, depth = self.pushes(V, candidates)
            hit = np.flatnonzero(depth > 0)
            rep.rounds_detail.append({"pushed": int(len(hit)), "deepest_mm": float(depth.max() * 1000.0)})
            if k == 0:
                rep.deepest_mm = float(depth.max() * 1000.0)
            if not len(hit):
                break
            rep.rounds = k + 1
            pushed[hit] = True
            hit_mask = np.zeros(len(V), dtype=bool)
            hit_mask[hit] = True
            region = _grow(self.A, hit_mask, self.rings)
            free = np.flatnonzero(region & ~hit_mask)
            D = np.zeros_like(V)
            D[hit] = push[hit]
            D[free] = _harmonic(self.A, push[hit], hit, free)
            V = V + D
            candidates = _grow(self.A, region, 1)
        return V, pushed


def volume_targets(settler: Settler, binding, template_posed, template_polygons=None):
    """(p,) the part volumes (m^3, the settler's space) the character should have with the
    template posed as ``template_posed``: its rest volumes, each scaled by the change of the
    template's same part from the template the binding was made on (the solver keeps its
    Target's part volumes, within 0.4 % measured: the character's parts follow what the solve
    did, not what the binding's sampling of it does). Without ``template_polygons``: the
    rest volumes."""
    if template_polygons is None:
        return settler.rest_volumes.copy()
    from .volume import part_volumes
    _, tl, bound = _template_layout(settler, binding, template_polygons)
    return settler.rest_volumes * part_volumes(tl, np.asarray(template_posed, dtype=np.float64)) / bound


def _template_layout(settler, binding, template_polygons):
    """(binding, the template's PartLayout with the character's part names, its part volumes
    as bound), built once per binding."""
    from .parts import part_layout
    from .volume import part_volumes
    cached = settler._template_layouts.get(id(binding))
    if cached is None or cached[0] is not binding:
        lay = settler.layout
        carried = [int(binding.labels[m[0]]) for m in lay.members]       # the binding's part id of each
        parts = {lay.names[q]: np.flatnonzero(binding.template_labels == k) for q, k in enumerate(carried)}
        tl = part_layout(template_polygons, parts, lay.names[lay.root])
        cached = settler._template_layouts[id(binding)] = (binding, tl, part_volumes(tl, binding.template_rest))
    return cached


def _contact_points(settler, binding, character_rest, character_polygons):
    """(SurfacePoints of the bound template's vertices on the character's rest, their (n,)
    offsets from the template vertices along its vertex normals), built once per binding."""
    cached = settler._contact_points.get(id(binding))
    if cached is None or cached[0] is not binding:
        from .binding import surface_points
        from .mesh import vertex_normals
        pts = surface_points(binding.template_rest, character_rest, character_polygons)
        # along the template's normal (a turned part turns it): the nearest surface point lies
        # along the surface's normal, nearly the template's where they are this close
        normals = vertex_normals(binding.template_rest, binding.template_triangles)
        offsets = np.einsum("ij,ij->i", pts.evaluate(character_rest) - binding.template_rest, normals)
        cached = settler._contact_points[id(binding)] = (binding, pts, offsets)
    return cached[1], cached[2]


def drive(binding, template_posed, settler: Settler | None, character_rest, character_polygons,
          template_polygons=None, unfold_passes: int = 3, method: str = "untangle", matrix=None,
          keep_volumes: bool = True, keep_contacts: bool = True, contact_reach: float | None = None,
          contact_tolerance: float = 1e-3):
    """The character's vertices (m, 3) for a solved template (n, 3): the binding
    evaluated, then (with a ``settler``) the folds the binding introduced repaired
    (``fold_repair``: ``Settler.untangle``, or the harmonic fill with ``method`` "relax"),
    the penetrations pushed out, and the faces the pushes folded (if any) repaired once
    more. ``character_rest`` and ``template_posed`` are in the binding's space;
    ``matrix``: optional 4x4 from that space to the settler's (the character's local space
    to world: the ground is the scene's), the result is then in the settler's space.
    keep_contacts (with ``template_polygons``): the character's surface follows the template
    where it touches a non-adjacent part, within ``contact_reach`` metres (default: the
    solver's contact threshold for the character's height), points more than
    ``contact_tolerance`` off moved (module docstring).
    Returns (vertices, SettleReport or None)."""
    from . import binding as bn
    out = bn.evaluate(binding, template_posed)
    if settler is None:
        return out, None
    check = settler._flip_checks.get(id(binding))
    if check is None or check.binding is not binding:
        check = settler._flip_checks[id(binding)] = bn.FlipCheck(binding, character_polygons, character_rest,
                                                                 template_polygons)
    if matrix is None:
        to_settler = to_binding = lambda X: X  # noqa: E731
    else:
        M = np.asarray(matrix, dtype=np.float64)
        Mi = np.linalg.inv(M)
        to_settler = lambda X: X @ M[:3, :3].T + M[:3, 3]  # noqa: E731
        to_binding = lambda X: X @ Mi[:3, :3].T + Mi[:3, 3]  # noqa: E731
    t0 = time.perf_counter()
    raw = out
    pose = check.pose(template_posed)
    bad = introduced_flips(check, out, template_posed, pose)
    folds = int(bad.sum())
    # (each later flip check measures again only the faces around the vertices that moved)
    out, relaxed, left = fold_repair(out, template_posed, settler, check, unfold_passes, method, pose=pose, bad=bad)
    snapped = 0
    if keep_contacts and template_polygons is not None:
        # metres in the settler's space (world, Z up); the snap runs in the binding's
        scale = 1.0 if matrix is None else float(np.cbrt(abs(np.linalg.det(np.asarray(matrix)[:3, :3]))))
        if contact_reach is None:
            from .settings import Settings
            contact_reach = Settings().threshold(float(np.ptp(to_settler(np.asarray(character_rest))[:, 2])))
        points, offsets = _contact_points(settler, binding, character_rest, character_polygons)
        _, tl, _ = _template_layout(settler, binding, template_polygons)
        before = out
        out, region, snapped = settler.contact_snap(out, template_posed, binding.template_triangles, points,
                                                    offsets, tl, contact_reach / scale, contact_tolerance / scale)
        if snapped:                    # a snap can fold a face: repaired as the binding's folds
            bad = check.update(out, before, left, pose) & ~pose[1]
            if bad.any():
                fixed, more, after = fold_repair(out, template_posed, settler, check, unfold_passes, method,
                                                 pose=pose, bad=bad)
                new = after & ~left
                if new.any():          # folds the repair could not untangle: there the snap is undone
                    undo = np.zeros(len(out), dtype=bool)
                    undo[settler._corners[np.isin(settler._poly, np.flatnonzero(new))]] = True
                    undo = _grow(settler.A, undo, settler.rings) & region
                    restored = fixed.copy()
                    restored[undo] = before[undo]
                    after = check.update(restored, fixed, after, pose) & ~pose[1]
                    fixed = restored
                out, left = fixed, after
                relaxed += more
    volumes = volume_targets(settler, binding, template_posed, template_polygons) if keep_volumes else None
    start = to_settler(out)
    pushed, rep = settler(start, volumes=volumes)
    if rep.moved:                      # the pushes can fold a face again: repair it once more
        if matrix is None:
            back = pushed
        else:                          # the vertices the settler left exactly as they were
            back = out.copy()
            changed = np.any(pushed != start, axis=1)
            back[changed] = to_binding(pushed[changed])
        again, more, left = fold_repair(back, template_posed, settler, check, unfold_passes, method, pose=pose,
                                        bad=check.update(back, out, left, pose) & ~pose[1])
        out = again
        if more:
            pushed = to_settler(again) if matrix is not None else again
            relaxed += more
            # the repair can move a pushed vertex back inside the part it was pushed out of
            # (hand.R 2.4 mm inside the hips, the T-pose fat female's hand on her belly): the
            # vertices it moved are tested, and pushed, once more
            moved = np.linalg.norm(again - back, axis=1) > 0.0
            before = pushed
            pushed, last = settler._push_rounds(pushed, SettleReport(), settler.rounds,
                                                candidates=_near_moved(settler, to_settler(back), pushed, moved))
            if last.any():
                if matrix is None:
                    out = pushed
                else:
                    changed = np.any(pushed != before, axis=1)
                    out = again.copy()
                    out[changed] = to_binding(pushed[changed])
                left = check.update(out, again, left, pose) & ~pose[1]
                # a face this push folds is repaired once more, kept if the repair puts no vertex
                # back inside a part (it moved the T-pose fat female's hand vertex 2.3 mm back
                # inside on the core run of that case). Where it does, those vertices are pushed
                # only to within ``FOLD_DEPTH`` of the surface, kept if that folds fewer faces
                # (a T-pose mitten hand tucked under the other arm: 9 faces left folded, the
                # repair 1.85 mm inside; partly pushed, none folded, 0.49 mm inside). Up to
                # ``FINAL_ROUNDS`` rounds; what remains is reported as left
                for _ in range(FINAL_ROUNDS):
                    if not left.any():
                        break
                    trial, more, trial_left = fold_repair(out, template_posed, settler, check, unfold_passes,
                                                          method, pose=pose, bad=left)
                    moved = np.any(trial != out, axis=1)
                    if trial_left.sum() >= left.sum() or not moved.any():
                        break
                    probe = pushed.copy()
                    probe[moved] = to_settler(trial[moved])
                    push, depth = settler.pushes(probe, _near_moved(settler, pushed, probe, moved))
                    if depth.max() > settler.tolerance:
                        deep = depth > FOLD_DEPTH
                        probe[deep] += push[deep] * ((depth[deep] - FOLD_DEPTH) / depth[deep])[:, None]
                        trial = trial.copy()
                        trial[deep] = to_binding(probe[deep]) if matrix is not None else probe[deep]
                        trial_left = check.update(trial, out, left, pose) & ~pose[1]
                        moved |= deep
                        if trial_left.sum() >= left.sum() or \
                                settler.pushes(probe, _near_moved(settler, pushed, probe, moved))[1].max() > \
                                FOLD_DEPTH + settler.tolerance:
                            break
                    out, pushed, left = trial, probe, trial_left
                    relaxed += more
    rep.folds = folds
    rep.snapped = snapped
    rep.folds_left = int(left.sum())
    rep.unfolded = relaxed
    rep.moved = int(np.any(out != raw, axis=1).sum()) if matrix is None else \
        int((np.linalg.norm(out - raw, axis=1) > 1e-9).sum())
    rep.seconds = time.perf_counter() - t0
    return pushed, rep


def introduced_flips(check, vertices, template_posed, pose=None):
    """(f,) bool: the character's polygons flipped by the binding (``binding.FlipCheck``),
    not the template's own folds carried through. ``pose``: ``check.pose(template_posed)``."""
    flipped, carried, _ = check(vertices, template_posed, pose)
    return flipped & ~carried


def fold_repair(vertices, template_posed, settler, check, passes: int = 3, method: str = "untangle",
                fixed=None, pose=None, bad=None):
    """The introduced flipped faces repaired (``Settler.untangle`` or, with method
    "relax", ``Settler.unfold``): up to ``passes`` passes, each one ring wider, while flips
    remain; a pass is kept only if it lowers their count. ``bad``: the introduced flips of
    ``vertices`` if already known. Returns (vertices, moved, the introduced flips left (f,)
    bool)."""
    pose = check.pose(template_posed) if pose is None else pose
    out = vertices
    bad = introduced_flips(check, out, template_posed, pose) if bad is None else bad
    relaxed = 0
    for k in range(passes):
        if not bad.any():
            break
        if method == "relax":
            trial, count = settler.unfold(out, bad, rings=settler.fold_rings + k)
        else:
            trial, count = settler.untangle(out, bad, check, template_posed, rings=1 + k, fixed=fixed, pose=pose)
        trial_bad = check.update(trial, out, bad, pose) & ~pose[1]   # only its region moved
        if trial_bad.sum() >= bad.sum():
            continue
        out, bad = trial, trial_bad
        relaxed += count
    return out, relaxed, bad
