# SPDX-License-Identifier: GPL-3.0-or-later
"""Per-part signed volumes of the closed part surfaces (divergence theorem)."""

import numpy as np

from .mesh import cross
from .parts import _layout_vertices, closing_triangles


def _terms(layout, vertices):
    v = np.asarray(vertices, dtype=np.float64)
    aug, tris, part = closing_triangles(layout, v)
    # relative to the mesh centroid: same volume for closed surfaces, better rounding
    aug = aug - v.mean(axis=0)
    return v, aug, tris, part


# the last part volumes computed, with the layout and a copy of the vertices: a solve asks
# twice for the volumes of the same vertices (a volume correction and the energies; 19 % of
# the calls of a mocap frame onto the fat female)
_LAST_VOLUMES = [None]


def part_volumes(layout, vertices):
    """(p,) signed volume in m^3 of each closed part (positive for outward-oriented surfaces):
    the sum over the part's triangles and closing fans of det(a, b, c) / 6.

    The last call's answer is kept with a copy of its input and returned (copied) when the
    same layout and vertices come again."""
    v = _layout_vertices(layout, vertices)
    last = _LAST_VOLUMES[0]
    if last is not None and last[0] is layout and np.array_equal(last[1], v):
        return last[2].copy()
    _, aug, tris, part = _terms(layout, v)
    T = np.take(aug, tris, axis=0)
    vol = np.einsum("ij,ij->i", T[:, 0], cross(T[:, 1], T[:, 2])) / 6.0
    out = np.bincount(part, weights=vol, minlength=layout.n_parts)
    _LAST_VOLUMES[0] = (layout, v.copy(), out)
    return out.copy()


def volume_gradient(layout, vertices):
    """(p, n, 3) gradient of each part's volume w.r.t. the vertex positions, m^3 per m.

    Includes the closing fans (their centroids are averages of seam vertices).
    """
    v, aug, tris, part = _terms(layout, vertices)
    n, m, p = len(v), len(aug), layout.n_parts
    a, b, c = aug[tris[:, 0]], aug[tris[:, 1]], aug[tris[:, 2]]
    g = np.zeros((p, m, 3))
    for idx, gr in ((tris[:, 0], cross(b, c)), (tris[:, 1], cross(c, a)), (tris[:, 2], cross(a, b))):
        flat = part * m + idx
        for k in range(3):
            g[:, :, k] += np.bincount(flat, weights=gr[:, k] / 6.0, minlength=p * m).reshape(p, m)
    gv = g[:, :n, :].copy()
    if m > n:
        CT = layout.centroid_matrix.T.tocsr()
        for q in range(p):
            gv[q] += CT @ g[q, n:, :]
    return gv


def volume_correction(layout, vertices, target_volumes, triangles, fraction=1.0, normals=None, weights=None,
                      fixed=None):
    """(n, 3) displacement along vertex normals that changes each part's volume by
    ``fraction`` of its gap to ``target_volumes`` (m^3), to first order.

    By the divergence theorem, moving a surface by s along its normals changes the
    enclosed volume by s times its area, so part P moves by
    s_P = fraction * (V_T,P - V_P) / A_P (metres), where A_P is the area of P's
    vertices (each vertex: a third of its triangles' area). normals: optional
    precomputed (normals, area) of a nearby configuration (Newton steps reuse them).

    weights: optional (n, p) per-vertex blend of the parts (``warm_start.blend_weights``).
    A per-part offset jumps at every seam and leaves a visible ridge where one part
    needs much more than its neighbour (a seated hips part); with weights the offset
    field is W s, smooth across seams, and s solves the (p, p) system
    sum_{v in P} area_v (W s)_v = fraction * dV_P, so each part still gets its volume
    to first order.

    fixed: optional (n,) bool, vertices that do not move (a contact holds them: the
    flesh a contact displaces bulges elsewhere); the other vertices of each part carry
    its whole change.
    """
    from .mesh import vertex_normals

    V = np.asarray(vertices, dtype=np.float64)
    normals, area = vertex_normals(V, triangles, return_area=True) if normals is None else normals
    vol = part_volumes(layout, V)
    p = layout.n_parts
    dV = fraction * (np.asarray(target_volumes) - vol)
    move = None
    if fixed is not None:
        move = ~np.asarray(fixed, dtype=bool)
        area = area * move
    if weights is not None:
        import scipy.sparse as sp
        W = np.asarray(weights, dtype=np.float64)
        n = len(V)
        onehot = sp.csr_matrix((area, (layout.label, np.arange(n))), shape=(p, n))
        M = onehot @ W     # M[P, q] = sum over P's vertices of area * W[:, q]
        held = move is not None and np.any(np.bincount(layout.label, weights=area, minlength=p) <= 0.0)
        if not held:
            s = np.linalg.solve(M + 1e-12 * np.eye(p), dV)
        else:
            # a part whose vertices are all held cannot carry its change: least squares
            # (minimum norm) instead of a singular solve
            s = np.linalg.lstsq(M, dV, rcond=1e-9)[0]
        off = W @ s
        return normals * (off if move is None else off * move)[:, None]
    A = np.bincount(layout.label, weights=area, minlength=p)
    s = dV / np.where(A > 0, A, 1.0)
    off = s[layout.label]
    return normals * (off if move is None else off * move)[:, None]
