# SPDX-License-Identifier: GPL-3.0-or-later
"""Rigid part motion: one rotation per part about its joint, applied to the part
and its descendants, plus a root translation (the paper's Eq. 8 parametrisation).

Rotations are rotation vectors (axis * angle, radians) in world axes, applied
about the joints of the current mesh; translations are metres.
"""

import numpy as np

from .mesh import cross


def rotvec_to_matrix(rv):
    """(..., 3) rotation vectors -> (..., 3, 3) matrices (Rodrigues)."""
    rv = np.asarray(rv, dtype=np.float64)
    th = np.linalg.norm(rv, axis=-1)[..., None, None]
    safe = np.where(th > 1e-12, th, 1.0)
    k = rv / safe[..., 0]
    K = np.zeros(rv.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    I = np.broadcast_to(np.eye(3), K.shape)
    R = I + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
    return np.where(th > 1e-12, R, I + _skew(rv))


def _skew(v):
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def part_transforms(layout, rotvecs, translation, joint_positions):
    """World transforms per part, (p, 3, 3) rotations and (p, 3) offsets: x -> R x + o.

    A part's transform is its parent's composed with its own rotation about its
    joint; the root's is also preceded... followed by the translation.
    """
    R_own = rotvec_to_matrix(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3))
    c = np.asarray(joint_positions, dtype=np.float64)
    p = layout.n_parts
    R = np.zeros((p, 3, 3))
    o = np.zeros((p, 3))
    for q in layout.order:
        # local: x -> R_q (x - c_q) + c_q
        Rl, ol = R_own[q], c[q] - R_own[q] @ c[q]
        par = layout.parent[q]
        if par < 0:
            R[q], o[q] = Rl, ol + np.asarray(translation, dtype=np.float64)
        else:
            R[q] = R[par] @ Rl
            o[q] = R[par] @ ol + o[par]
    return R, o


def apply(layout, vertices, rotvecs, translation, joint_positions):
    """Vertices moved by the per-part rotations (about the given joints) and the root translation."""
    R, o = part_transforms(layout, rotvecs, translation, joint_positions)
    lab = layout.label
    return np.einsum("nij,nj->ni", R[lab], vertices) + o[lab]


def point_jacobian_rows(layout, points, point_parts, directions, joint_positions, with_translation=True):
    """Rows d(u . x) / d(params) for points rigidly attached to parts, at zero increment.

    points (k, 3), point_parts (k,), directions u (k, 3). Params: 3 per part
    (rotation vector increments, about the joints) then 3 for the root translation.
    Returns (k, 3p + 3). A point moves with its part's rotation and every ancestor's:
    d x = w_q x (x - c_q), so d(u . x)/d w_q = (x - c_q) x u.
    """
    pts = np.asarray(points, dtype=np.float64)
    u = np.asarray(directions, dtype=np.float64)
    k, p = len(pts), layout.n_parts
    J = np.zeros((k, 3 * p + 3))
    c = np.asarray(joint_positions, dtype=np.float64)
    # all parts at once, zero where the point's part is not in q's subtree
    rot = cross(pts[:, None, :] - c[None, :, :], u[:, None, :])
    rot *= layout.subtree[:, np.asarray(point_parts)].T[:, :, None]
    J[:, :3 * p] = rot.reshape(k, 3 * p)
    if with_translation:
        J[:, 3 * p:] = u
    return J


def _related_pairs(layout):
    """Part pairs (q, q2), q <= q2, where one is an ancestor of the other (or equal), and
    the deeper of the two u (their shared vertices are u's subtree): three (k,) arrays in
    the order q, then q2; kept on the layout."""
    pr = layout.extra.get("related_pairs")
    if pr is None:
        sub = layout.subtree
        out = [(a, b, b if sub[a, b] else a) for a in range(len(sub)) for b in range(a, len(sub))
               if sub[a, b] or sub[b, a]]
        pr = layout.extra["related_pairs"] = tuple(np.array(x, dtype=np.int64) for x in zip(*out))
    return pr


def motion_hessian(layout, vertices, joint_positions):
    """(3p + 3, 3p + 3) matrix H with d^T H d = sum over vertices of |dv|^2 for a
    small increment d (rotation vectors per part about the joints, root translation).

    Used to damp the Gauss-Newton steps in physical units (m^2 of vertex motion),
    so parameters the contact residuals barely see (e.g. a neck twist) stay put.
    Built from per-part moments: for parts q, q' whose subtrees share vertices U,
    the block is tr(M) I - M^T with M = sum_U (v - c_q)(v - c_q')^T.
    """
    V = np.asarray(vertices, dtype=np.float64)
    c = np.asarray(joint_positions, dtype=np.float64)
    p = layout.n_parts
    lab = layout.label
    N = np.bincount(lab, minlength=p).astype(np.float64)
    s = np.stack([np.bincount(lab, weights=V[:, k], minlength=p) for k in range(3)], axis=1)
    S = np.zeros((p, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            S[:, i, j] = S[:, j, i] = np.bincount(lab, weights=V[:, i] * V[:, j], minlength=p)
    sub = layout.subtree.astype(np.float64)  # (p, p): subtree[q, r]
    Ns, ss, SS = sub @ N, sub @ s, np.einsum("qr,rij->qij", sub, S)
    H = np.zeros((3 * p + 3, 3 * p + 3))
    I = np.eye(3)
    # every related pair (q <= q2, one an ancestor of the other) at once, with the same
    # operations in the same order as one pair at a time (bit for bit)
    q, q2, u = _related_pairs(layout)
    cq, cq2, su = c[q], c[q2], ss[u]
    M = SS[u] - su[:, :, None] * cq2[:, None, :] - cq[:, :, None] * su[:, None, :] \
        + Ns[u][:, None, None] * (cq[:, :, None] * cq2[:, None, :])
    tr = (M[:, 0, 0] + M[:, 1, 1]) + M[:, 2, 2]
    B = tr[:, None, None] * I - np.transpose(M, (0, 2, 1))
    k = np.arange(3)
    rows = (3 * q)[:, None, None] + k[None, :, None]
    cols = (3 * q2)[:, None, None] + k[None, None, :]
    H[rows, cols] = B
    H[cols.transpose(0, 2, 1), rows.transpose(0, 2, 1)] = np.transpose(B, (0, 2, 1))   # (wins on the diagonal)
    a = ss - Ns[:, None] * c
    T = _skew(a)
    H[3 * np.arange(p)[:, None, None] + k[None, :, None], 3 * p + k[None, None, :]] = T
    H[3 * p + k[None, :, None], 3 * np.arange(p)[:, None, None] + k[None, None, :]] = np.transpose(T, (0, 2, 1))
    H[3 * p:, 3 * p:] = N.sum() * I
    return H
