# SPDX-License-Identifier: GPL-3.0-or-later
"""Per-part signed volumes of the closed part surfaces (divergence theorem)."""

import numpy as np

from .parts import closing_triangles


def _terms(layout, vertices):
    v = np.asarray(vertices, dtype=np.float64)
    aug, tris, part = closing_triangles(layout, v)
    # relative to the mesh centroid: same volume for closed surfaces, better rounding
    aug = aug - v.mean(axis=0)
    return v, aug, tris, part


def part_volumes(layout, vertices):
    """(p,) signed volume in m^3 of each closed part (positive for outward-oriented surfaces):
    the sum over the part's triangles and closing fans of det(a, b, c) / 6."""
    _, aug, tris, part = _terms(layout, vertices)
    a, b, c = aug[tris[:, 0]], aug[tris[:, 1]], aug[tris[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return np.bincount(part, weights=vol, minlength=layout.n_parts)


def volume_gradient(layout, vertices):
    """(p, n, 3) gradient of each part's volume w.r.t. the vertex positions, m^3 per m.

    Includes the closing fans (their centroids are averages of seam vertices).
    """
    v, aug, tris, part = _terms(layout, vertices)
    n, m, p = len(v), len(aug), layout.n_parts
    a, b, c = aug[tris[:, 0]], aug[tris[:, 1]], aug[tris[:, 2]]
    g = np.zeros((p, m, 3))
    for idx, gr in ((tris[:, 0], np.cross(b, c)), (tris[:, 1], np.cross(c, a)), (tris[:, 2], np.cross(a, b))):
        flat = part * m + idx
        for k in range(3):
            g[:, :, k] += np.bincount(flat, weights=gr[:, k] / 6.0, minlength=p * m).reshape(p, m)
    gv = g[:, :n, :].copy()
    if m > n:
        CT = layout.centroid_matrix.T.tocsr()
        for q in range(p):
            gv[q] += CT @ g[q, n:, :]
    return gv
