# SPDX-License-Identifier: GPL-3.0-or-later
"""Warm start for animation frames: carry the previous frame's correction over.

A solved frame is split into its cold start P (what one pose would start from:
the posed source, or the target's rest posed part by part with the source's
part rotations) and the correction that turns it into the result R: one rigid alignment per part (Kabsch, P's part -> R's
part) blended smoothly across the seams, plus the remaining non-rigid offsets
(the target's shape: fatter limbs, shorter bones ...), expressed in per-vertex
local frames (``core.mesh.local_frames``) of the rigidly aligned source. For the
next frame the same rigid alignments are applied to the new cold start and
the offsets are rebuilt in its local frames:

    W_t = A_{t-1}(P_t) + F(A_{t-1}(P_t))^T F(A_{t-1}(P_{t-1})) (R_{t-1} - A_{t-1}(P_{t-1}))

where A_{t-1} turns each part about its own centroid (the cold start's travel since
t-1 is carried as it is, not turned by the correction: ``_carried_offsets``), so W_t
already has the target's shape, the previous frame's contact
corrections, and the new frame's pose; the minimizer then only fixes what the
motion changed. The correction is measured against the cold start (the
source's joint angles on the target), not the result of the frame before, so
it stays small and does not accumulate drift. Units: metres.
"""

import numpy as np

from .mesh import local_frames, uniform_laplacian


def part_alignments(layout, source, result):
    """Per-part rigid alignment source -> result (least squares, no scale).

    Returns (R (p, 3, 3), b (p, 3)) with result[part] ~= source[part] @ R.T + b.
    All parts at once: the vertices grouped by part (the members' order), the centroids
    and the cross-covariances as sums over each group, one batched SVD (the centroids are
    the per-part means bit for bit; the covariances are added in vertex order, not by a
    BLAS product, so they round differently, ~1e-16 relative).
    """
    S = np.asarray(source, dtype=np.float64)
    T = np.asarray(result, dtype=np.float64)
    order, starts, counts, lab = _grouped(layout)
    Sg, Tg = np.take(S, order, axis=0), np.take(T, order, axis=0)
    cs = np.add.reduceat(Sg, starts, axis=0) / counts[:, None]
    ct = np.add.reduceat(Tg, starts, axis=0) / counts[:, None]
    dS, dT = Sg - np.take(cs, lab, axis=0), Tg - np.take(ct, lab, axis=0)
    H = np.add.reduceat(dS[:, :, None] * dT[:, None, :], starts, axis=0)
    U, _, Vt = np.linalg.svd(H)
    VU = np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))
    d = np.sign(np.linalg.det(VU))
    D = np.zeros((len(d), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.transpose(Vt, (0, 2, 1)) @ D @ np.transpose(U, (0, 2, 1))
    b = ct - np.einsum("pij,pj->pi", R, cs)
    return R, b


def _grouped(layout):
    """The vertices grouped by part (members in order, parts in order): (order (n,),
    starts (p,), counts (p,), part of each grouped vertex (n,)); kept on the layout."""
    g = layout.extra.get("grouped")
    if g is None:
        order = np.concatenate([np.asarray(m, dtype=np.int64) for m in layout.members])
        counts = np.array([len(m) for m in layout.members], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        g = layout.extra["grouped"] = (order, starts, counts.astype(np.float64),
                                       np.repeat(np.arange(len(counts)), counts))
    return g


def blend_weights(layout, polygons, smoothing_steps=6):
    """(n, p) per-vertex weights of the part alignments: each part's indicator,
    diffused ``smoothing_steps`` times over mesh edges (rows sum to 1), so a seam
    between two differently aligned parts blends over a few edge rings instead
    of tearing."""
    n, p = layout.n_vertices, layout.n_parts
    W = np.zeros((n, p))
    W[np.arange(n), layout.label] = 1.0
    L = uniform_laplacian(n, polygons)
    for _ in range(int(smoothing_steps)):
        W = W + 0.5 * (L @ W)
    return W / W.sum(axis=1, keepdims=True)


def blended_motion(weights, R, b, vertices):
    """Vertices (n, 3) moved by per-part motions x -> R x + b blended per vertex with
    (n, p) weights: the blended (3, 4) matrices are one (n, p) @ (p, 12) product."""
    V = np.asarray(vertices, dtype=np.float64)
    T = np.concatenate([R, b[:, :, None]], axis=2).reshape(len(R), 12)
    M = (np.asarray(weights) @ T).reshape(-1, 3, 4)
    return np.einsum("nij,nj->ni", M[:, :, :3], V) + M[:, :, 3]


def _carried_offsets(layout, R, b, prev_source, source):
    """Translations (p, 3) of the part alignments x -> R x + b (fitted on ``prev_source``)
    carried to ``source``: each part's correction turns it about its own centroid and
    offsets it as before, x -> R (x - c) + c + (b + R c' - c') with c' / c the part's
    centroid in prev_source / source, i.e. b + (I - R)(c - c').

    Applying the fitted x -> R x + b itself to the next frame turns the frame's own travel
    too: a part that walked d since the fit lands at R d instead of d, off by (R - I) d. A
    hips correction tilted by a few degrees then lowers (or lifts) the whole body by
    sin(tilt) x the stride every frame, and what the solve does not undo is carried on:
    the CMU walk onto the fat female sank 33 cm over 4 m (root 0.69 -> 0.36 m, knees
    bent into the belly and thighs). Turned about the part's own centroid, a start that
    only travelled gets exactly its travel."""
    S0 = np.asarray(prev_source, dtype=np.float64)
    S1 = np.asarray(source, dtype=np.float64)
    shift = np.array([S1[idx].mean(axis=0) - S0[idx].mean(axis=0) for idx in layout.members])
    return b + shift - np.einsum("pij,pj->pi", R, shift)


class WarmStart:
    """Builds the starting vertices of frame t from the solved frame t-1."""

    def __init__(self, layout, polygons, triangles, anchors, smoothing_steps=6):
        self.layout = layout
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.anchors = np.asarray(anchors, dtype=np.int64)
        self.weights = blend_weights(layout, polygons, smoothing_steps)

    def align(self, vertices, R, b):
        """Vertices moved by the blended part alignments (n, 3)."""
        return blended_motion(self.weights, R, b, vertices)

    def __call__(self, prev_source, prev_result, source, relax=0.0):
        """Starting vertices (n, 3) for ``source`` (this frame's cold start),
        given the previous frame's cold start and result. relax in [0, 1]: blend
        this share of the rigid alignment back to the cold start (moved with the
        corrected root), so that articulated corrections fade unless the
        energies keep asking for them."""
        R, b = part_alignments(self.layout, prev_source, prev_result)
        A_prev = self.align(prev_source, R, b)
        A_now = self.align(source, R, _carried_offsets(self.layout, R, b, prev_source, source))
        if relax > 0:
            # relax the articulated correction and the root's height, not its travel
            # over the ground: that one is the target's own stride (a child's planted
            # feet make it shorter). The height is relaxed too: the cold start stands
            # on the source's lowest point, and a carried height nothing pulls back
            # ratchets down (a foot above the ground is pulled down by lowering the
            # body, one below it pushed up by bending the leg, the cheaper motion)
            S = np.asarray(source, dtype=np.float64)
            root = self.layout.members[self.layout.root]
            shift = A_now[root].mean(axis=0) - S[root].mean(axis=0)
            shift[2] = 0.0
            S = S + shift
            A_now = (1.0 - relax) * A_now + relax * S
        offsets = np.asarray(prev_result, dtype=np.float64) - A_prev
        F_prev = local_frames(A_prev, self.triangles, self.anchors)
        F_now = local_frames(A_now, self.triangles, self.anchors)
        coords = np.einsum("nkj,nj->nk", F_prev, offsets)
        return A_now + np.einsum("nk,nkj->nj", coords, F_now)
