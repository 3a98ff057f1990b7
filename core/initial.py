# SPDX-License-Identifier: GPL-3.0-or-later
"""Starting configuration for the minimizers.

The paper starts from the posed source. Laplacian offsets in local frames fix
local shape but barely constrain global scale (they grow only linearly with
size and are expressed relative to neighbours), so from the posed adult the
energies alone do not shrink the body to a child's size in any practical
number of iterations. The "parts" start poses the target's rest shape part by
part instead: each part gets the rotation that best maps its source rest
vertices onto its posed ones (Kabsch), applied about its joint, and the joints
are chained down the part tree with the target's own joint positions
(forward kinematics on the target's proportions), each child offset from its
parent at the joint as the source's is. The part motions are blended over a
few edge rings across the seams; what remains is healed by the shape term like
any other shape difference.
"""

import numpy as np

from .parts import joints


def kabsch(a, b):
    """Rotation R (3, 3) minimising |R (a - mean a) - (b - mean b)|^2."""
    a0, b0 = a - a.mean(axis=0), b - b.mean(axis=0)
    U, _, Vt = np.linalg.svd(a0.T @ b0)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    return Vt.T @ D @ U.T


def part_rotations(layout, source_rest, source_posed):
    """(p, 3, 3) best rigid rotation of each part from the source's rest to its pose."""
    return np.stack([kabsch(source_rest[m], source_posed[m]) for m in layout.members])


def part_fits(layout, source_rest, source_posed):
    """Best rigid motion of each part from the source's rest to its pose:
    (R (p, 3, 3), b (p, 3)), x -> R x + b (metres)."""
    R = part_rotations(layout, source_rest, source_posed)
    b = np.stack([source_posed[m].mean(axis=0) - R[q] @ source_rest[m].mean(axis=0)
                  for q, m in enumerate(layout.members)])
    return R, b


def posed_by_parts(layout, source_rest, source_posed, target_rest, ground_height=None, weights=None):
    """The target's rest shape posed part by part with the source's part rotations (n, 3).

    The root part's centroid goes to the posed source's root centroid; each child
    part hangs from its joint as carried by its parent, offset as the source's
    child is: a skinned source's parent and child fits disagree at the joint (a
    bent knee by 1-3 cm), and chaining the target's parts exactly would shift whole
    limbs by that much (run poses: 12.6 mm mean error vs 3.8 mm with the offsets).
    The offsets are scaled by the ratio of body heights. weights: optional (n, p)
    per-vertex blend of the part motions (``warm_start.blend_weights``), so seams
    start closed instead of torn. If ground_height is given, the result is
    shifted vertically so that its lowest vertex is as high above the ground as
    the posed source's lowest vertex.
    """
    sr = np.asarray(source_rest, dtype=np.float64)
    sp = np.asarray(source_posed, dtype=np.float64)
    tr = np.asarray(target_rest, dtype=np.float64)
    R, b = part_fits(layout, sr, sp)
    Js, Jt = joints(layout, sr), joints(layout, tr)
    scale = (tr[:, 2].max() - tr[:, 2].min()) / max(sr[:, 2].max() - sr[:, 2].min(), 1e-12)
    p = layout.n_parts
    A = np.zeros((p, 3, 3))   # world rotation of each part
    o = np.zeros((p, 3))      # x -> A x + o
    r = layout.root
    for q in layout.order:
        A[q] = R[q]
        if q == r:
            o[q] = sp[layout.members[r]].mean(axis=0) - R[q] @ Jt[q]
        else:
            par = layout.parent[q]
            jq = A[par] @ Jt[q] + o[par]     # the joint, carried by the parent
            # where the source's child puts its joint, relative to its parent's image
            gap = (R[par] @ Js[q] + b[par]) - (R[q] @ Js[q] + b[q])
            o[q] = jq - R[q] @ Jt[q] - scale * gap
    if weights is None:
        lab = layout.label
        X = np.einsum("nij,nj->ni", A[lab], tr) + o[lab]
    else:
        M = (np.asarray(weights) @ np.concatenate([A, o[:, :, None]], axis=2).reshape(p, 12)).reshape(-1, 3, 4)
        X = np.einsum("nij,nj->ni", M[:, :, :3], tr) + M[:, :, 3]
    if ground_height is not None:
        X[:, 2] += sp[:, 2].min() - X[:, 2].min()
    return X
