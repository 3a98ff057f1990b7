# SPDX-License-Identifier: GPL-3.0-or-later
"""Settle a character mesh driven through a binding, on the character's own surface.

The solver keeps the fitted template's vertices out of other parts and above the
ground; the character's vertices lie between the template's (a denser or differently
laid surface), so in a deep crease (the belly on the thigh when sitting) the
character's surface can enter a non-adjacent part where no template vertex does:
2.5-5 mm measured before this step (docs/topology.md). And where the solver crushes
a crease (armpit, groin, palm) the bound offsets of neighbouring character vertices
can cross, folding a few faces. ``Settler`` repairs both on the character's mesh,
after ``binding.evaluate``:

1. **Folds**: the faces the caller marks as flipped (``binding.flip_mask``: the face
   turned against the bound template normal) are relaxed: their vertices (and
   ``fold_rings - 1`` rings more) take the harmonic fill of their neighbours (each the
   mean of its neighbours, the ring around them fixed) -- a crushed crease becomes a
   smooth membrane a few millimetres wide instead of a fold.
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

Nothing else moves: the vertices outside these small regions keep exactly the
binding's positions. Units: metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .collision import CollisionModel
from .mesh import unique_edges


@dataclass
class SettleReport:
    """What a ``Settler`` call did: pushed (vertices pushed out of a part or above the
    ground, counted once), deepest_mm (the deepest penetration found, first round),
    moved (vertices that moved at all), unfolded (vertices relaxed in folds),
    rounds (penetration rounds run), seconds (wall time)."""

    pushed: int = 0
    deepest_mm: float = 0.0
    moved: int = 0
    unfolded: int = 0
    rounds: int = 0
    seconds: float = 0.0
    rounds_detail: list = field(default_factory=list)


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
                 joint_radius_factor: float = 1.5):
        self.layout = layout
        self.margin, self.tolerance = float(margin), float(tolerance)
        self.rings, self.fold_rings, self.rounds = int(rings), int(fold_rings), int(rounds)
        self.ground = ground
        self.model = CollisionModel(layout, joint_radius_factor)
        self.model.ignore_rest_overlaps(np.asarray(rest, dtype=np.float64))
        self.A = _adjacency(layout.n_vertices, polygons)
        from .mesh import _polygon_arrays
        self._corners, _, sizes = _polygon_arrays(polygons)
        self._poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
        self._flip_checks = {}      # binding id -> FlipCheck (built on first ``drive``)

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

    def pushes(self, V, candidates=None):
        """(m, 3) push per vertex (zero for most) and the deepest penetration (m)."""
        push = np.zeros_like(V)
        depth = np.zeros(len(V))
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

    def __call__(self, vertices, flipped=None):
        """Settle one frame (m, 3). flipped: optional (f,) bool, the character's faces
        flipped by the binding (``binding.flip_mask``). Returns (vertices, SettleReport)."""
        t0 = time.perf_counter()
        rep = SettleReport()
        V0 = np.asarray(vertices, dtype=np.float64)
        V = V0.copy()
        if flipped is not None:
            V, rep.unfolded = self.unfold(V, flipped)
        candidates = None
        pushed = np.zeros(len(V), dtype=bool)
        for k in range(self.rounds):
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
        rep.pushed = int(pushed.sum())
        rep.moved = int(np.any(V != V0, axis=1).sum())
        rep.seconds = time.perf_counter() - t0
        return V, rep


def drive(binding, template_posed, settler: Settler | None, character_rest, character_polygons,
          template_polygons=None, unfold_passes: int = 3):
    """The character's vertices (m, 3) for a solved template (n, 3): the binding
    evaluated, then (with a ``settler``) the folds the binding introduced relaxed (up to
    ``unfold_passes`` passes, each one ring wider, while flips remain; a pass is kept only
    if it lowers their count) and the
    penetrations pushed out. Returns (vertices, SettleReport or None)."""
    from . import binding as bn
    out = bn.evaluate(binding, template_posed)
    if settler is None:
        return out, None
    check = settler._flip_checks.get(id(binding))
    if check is None or check.binding is not binding:
        check = settler._flip_checks[id(binding)] = bn.FlipCheck(binding, character_polygons, character_rest,
                                                                 template_polygons)

    def introduced(V):
        flipped, carried, _ = check(V, template_posed)
        return flipped & ~carried

    t0 = time.perf_counter()
    raw = out
    relaxed = 0
    bad = introduced(out)
    for k in range(unfold_passes):
        if not bad.any():
            break
        # a wider relaxation of an irregular triangulation can fold more faces than it
        # unfolds (its vertices drift along the surface): keep a pass only if it helps
        trial, count = settler.unfold(out, bad, rings=settler.fold_rings + k)
        trial_bad = introduced(trial)
        if trial_bad.sum() >= bad.sum():
            continue
        out, bad = trial, trial_bad
        relaxed += count
    out, rep = settler(out)
    rep.unfolded = relaxed
    rep.moved = int(np.any(out != raw, axis=1).sum())
    rep.seconds = time.perf_counter() - t0
    return out, rep
