# SPDX-License-Identifier: GPL-3.0-or-later
"""The energy of Eq. 1 and the contact residuals both minimizers use.

E = gS*E_shape + gV*E_vol + gR*E_r + gRG*E_rg + gA*E_a + gAG*E_ag, with
E_shape (m^2, Eq. 3), E_vol = sum_P n_P * ((V_P - V_T,P) / A_P)^2 (m^2), E_r = sum of
squared depths of vertices inside other parts (Eq. 6), E_rg = sum of squared
depths below the ground, E_a = sum over kept pairs of max(d - t, 0)^2 and
E_ag = sum over ground-contact vertices of max(height - t, 0)^2 (Eq. 7).
The paper writes gR inside E_r and again in E_C; here each weight is applied once.
Volume: the paper's Eq. 4 sums squared volume differences (m^6), which next to
E_shape (m^2) weighs nothing. Here each part's gap is expressed as the normal
offset that closes it (divergence theorem: dV / A_P metres, the paper's own
volume direction), squared and counted once per vertex of the part (n_P), so
the term is in the same units as E_shape and the paper's vertex step
eps * (ds + dv) is a gradient step on E_shape + E_vol.
Overlaps already present in the target's rest shape (vertex inside a part) are
not repelled: they belong to the shape, not to the pose.
"""

import hashlib

import numpy as np

from . import rigid
from .collision import CollisionModel
from .mesh import vertex_normals
from .parts import joints
from .shape import ShapeModel
from .volume import part_volumes

_TARGET_CACHE = {}

TERMS = ("shape", "volume", "repulsion", "ground_repulsion", "attraction", "ground_attraction")


def push_residual(depth, margin):
    """Residual of a vertex ``depth`` metres inside a part or below the ground (depth >= 0)
    that the rigid steps push ``margin`` metres past the surface, and its slope d r / d depth.

    r = d^2 (d + m) / (d^2 + m^2): d + m once d >> m (the push lands about m outside), and
    d^2 / m near the surface, so r and its slope are 0 where a vertex enters (issue 12). The
    plain d + m jumped by m there and made every step depend on which vertices the ray
    parity calls inside; its push direction (nearest point - vertex) / d turns arbitrarily
    fast as d -> 0, and with r ~ m that turned the steps: 1e-9 m of noise on the Target
    moved results by millimetres.
    """
    d = np.maximum(np.asarray(depth, dtype=np.float64), 0.0)
    if margin <= 0:
        return d, np.ones_like(d)
    m = float(margin)
    d2, m2 = d * d, m * m
    den = d2 + m2
    num = d2 * (d + m)
    r = num / den
    slope = ((3.0 * d2 + 2.0 * m * d) * den - num * 2.0 * d) / (den * den)
    return r, slope


class EnergyModel:
    """Everything one transfer needs to evaluate Eq. 1 and its contact residuals."""

    def __init__(self, layout, polygons, target_rest, settings, pairs, ground_vertices, threshold,
                 shape_operator=None, collision=None, volume_weights=None):
        self.layout = layout
        # optional (n, p) part blend for volume corrections (``volume.volume_correction``)
        self.volume_weights = volume_weights
        self.settings = settings
        target = np.asarray(target_rest, dtype=np.float64)
        if collision is None or collision.joint_radius_factor != settings.joint_radius_factor:
            collision = CollisionModel(layout, settings.joint_radius_factor)
        # the target's part of the model (offsets, volumes, rest overlaps) is kept for
        # the next transfer onto the same target (animations, benchmarks)
        key = (id(layout), id(shape_operator), collision.joint_radius_factor,
               hashlib.blake2b(np.ascontiguousarray(target).tobytes(), digest_size=16).digest())
        cached = _TARGET_CACHE.get(key)
        if cached is None:
            shape = ShapeModel(polygons, layout.triangles, target, shape_operator)
            coll = collision.fresh()
            coll.ignore_rest_overlaps(target)
            cached = (shape.omega, coll.ignore, part_volumes(layout, target))
            _TARGET_CACHE.clear()
            _TARGET_CACHE[key] = cached
        self.shape = ShapeModel(polygons, layout.triangles, target, shape_operator, omega=cached[0])
        self.collision = collision.fresh()
        self.collision.ignore = cached[1].copy()
        self.target_volumes = cached[2]
        self.part_sizes = np.bincount(layout.label, minlength=layout.n_parts).astype(np.float64)
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.ground_vertices = np.asarray(ground_vertices, dtype=np.int64)
        self.threshold = float(threshold)
        self.ground = float(settings.ground_height)
        s = settings
        self.weights = {"shape": s.gamma_shape, "volume": s.gamma_volume, "repulsion": s.gamma_repulsion,
                        "ground_repulsion": s.gamma_ground_repulsion if s.use_ground else 0.0,
                        "attraction": s.gamma_attraction,
                        "ground_attraction": s.gamma_ground_attraction if s.use_ground else 0.0}

    def pair_distances(self, V):
        p = self.pairs
        return np.linalg.norm(V[p[:, 0]] - V[p[:, 1]], axis=1)

    def volume_energy(self, V):
        """sum_P n_P * ((V_P - V_T,P) / A_P)^2 in m^2 (A_P: area of P's vertices)."""
        _, area = vertex_normals(V, self.layout.triangles, return_area=True)
        A = np.bincount(self.layout.label, weights=area, minlength=self.layout.n_parts)
        gap = (part_volumes(self.layout, V) - self.target_volumes) / np.where(A > 0, A, 1.0)
        return float(np.sum(self.part_sizes * gap ** 2))

    def energies(self, V, penetrations=None):
        """Dict of the six terms (unweighted) and ``total`` (weighted), for vertices V."""
        pen = self.collision.penetrations(V) if penetrations is None else penetrations
        below = np.maximum(self.ground - V[:, 2], 0.0)
        gap = np.maximum(self.pair_distances(V) - self.threshold, 0.0)
        gg = np.maximum(V[self.ground_vertices, 2] - self.ground - self.threshold, 0.0)
        e = {"shape": self.shape.energy(V),
             "volume": self.volume_energy(V),
             "repulsion": pen.energy,
             "ground_repulsion": float(np.sum(below ** 2)) if self.settings.use_ground else 0.0,
             "attraction": float(np.sum(gap ** 2)),
             "ground_attraction": float(np.sum(gg ** 2))}
        e["total"] = float(sum(self.weights[k] * e[k] for k in TERMS))
        return e

    def push_rows(self, V, pen):
        """How many of ``contact_residuals``' first rows push vertices out (of parts, then
        of the ground): one-sided rows, zero once a vertex is outside."""
        k = len(pen.vertex) if self.weights["repulsion"] > 0 else 0
        if self.weights["ground_repulsion"] > 0:
            k += int(np.count_nonzero(V[:, 2] < self.ground))
        return k

    def contact_residuals(self, V, pen, attraction_margin=0.0, repulsion_margin=0.0,
                          repulsion_scale=1.0, no_attract=None, ground_scale=None, jacobian=True):
        """Weighted contact residuals r (k,) and their Jacobian J (k, 3p + 3) w.r.t.
        per-part rotation increments about the current joints and the root translation.
        |r|^2 is the weighted contact energy (with the margins: a stricter one).
        repulsion_scale multiplies the repulsion weights (ground_scale, if given, the
        ground repulsion's instead); no_attract: (n,) bool, pairs
        with a masked vertex do not attract (used for vertices already inside another
        part: the pull would only sink them deeper, a rigid hand cannot follow a
        rounder belly everywhere). jacobian=False: J is None (a line search needs r only)."""
        lay = self.layout
        w = self.weights
        label = lay.label
        c = joints(lay, V)
        rows_r, rows_J = [], []
        ez = np.array([0.0, 0.0, 1.0])
        if len(pen.vertex) and w["repulsion"] > 0:
            v = V[pen.vertex]
            u = pen.nearest - v
            ln = np.linalg.norm(u, axis=1, keepdims=True)
            u = u / np.where(ln > 0, ln, 1.0)
            sw = np.sqrt(w["repulsion"] * repulsion_scale)
            r, slope = push_residual(pen.depth, repulsion_margin)
            rows_r.append(sw * r)
            if jacobian:
                Jv = rigid.point_jacobian_rows(lay, v, label[pen.vertex], u, c)
                Jp = rigid.point_jacobian_rows(lay, pen.nearest, pen.part, u, c)
                rows_J.append(-sw * slope[:, None] * (Jv - Jp))
        if w["ground_repulsion"] > 0:
            idx = np.flatnonzero(V[:, 2] < self.ground)
            if idx.size:
                sw = np.sqrt(w["ground_repulsion"] * (repulsion_scale if ground_scale is None else ground_scale))
                r, slope = push_residual(self.ground - V[idx, 2], repulsion_margin)
                rows_r.append(sw * r)
                if jacobian:
                    rows_J.append(-sw * slope[:, None] * rigid.point_jacobian_rows(
                        lay, V[idx], label[idx], np.tile(ez, (len(idx), 1)), c))
        t = self.threshold * (1.0 - attraction_margin)
        if len(self.pairs) and w["attraction"] > 0:
            d = self.pair_distances(V)
            sel = d > t
            if no_attract is not None:
                sel &= ~(no_attract[self.pairs[:, 0]] | no_attract[self.pairs[:, 1]])
            if np.any(sel):
                i, j = self.pairs[sel, 0], self.pairs[sel, 1]
                u = (V[i] - V[j]) / d[sel][:, None]
                sw = np.sqrt(w["attraction"])
                rows_r.append(sw * (d[sel] - t))
                if jacobian:
                    rows_J.append(sw * (rigid.point_jacobian_rows(lay, V[i], label[i], u, c)
                                        - rigid.point_jacobian_rows(lay, V[j], label[j], u, c)))
        if len(self.ground_vertices) and w["ground_attraction"] > 0:
            gv = self.ground_vertices
            h = V[gv, 2] - self.ground
            # no margin here: vertices up to t above the ground were in contact
            sel = h > self.threshold
            if np.any(sel):
                idx = gv[sel]
                sw = np.sqrt(w["ground_attraction"])
                rows_r.append(sw * (h[sel] - self.threshold))
                if jacobian:
                    rows_J.append(sw * rigid.point_jacobian_rows(lay, V[idx], label[idx],
                                                                 np.tile(ez, (len(idx), 1)), c))
        if not rows_r:
            return np.zeros(0), (np.zeros((0, 3 * lay.n_parts + 3)) if jacobian else None), c
        return np.concatenate(rows_r), (np.vstack(rows_J) if jacobian else None), c

    def apply_increment(self, V, delta, c):
        """Move V by the increment (3p rotation-vector entries, then 3 translation)."""
        p = self.layout.n_parts
        return rigid.apply(self.layout, V, delta[:3 * p].reshape(p, 3), delta[3 * p:], c)
