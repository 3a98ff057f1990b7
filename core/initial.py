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
from .warm_start import blended_motion, part_alignments


def posed_by_parts(layout, source_rest, source_posed, target_rest, ground_height=None, weights=None,
                   pivots=None):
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
    the posed source's lowest vertex. pivots: optional pair of (p, 3) arrays in metres, the
    Source's and the Target's rig joints (in ``source_rest``'s and ``target_rest``'s frames;
    NaN rows: none; ``core.pivots``): a part both rigs give a joint turns about the Target's,
    carried by its parent, offset as the source's child is at the Source's joint (what the
    parts' rigid fits disagree by there: a clavicle's lift of the shoulder, not a misplaced
    knee).
    """
    sr = np.asarray(source_rest, dtype=np.float64)
    sp = np.asarray(source_posed, dtype=np.float64)
    tr = np.asarray(target_rest, dtype=np.float64)
    R, b = part_alignments(layout, sr, sp)   # x -> R x + b per part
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
            js, jt = Js[q], Jt[q]
            if pivots is not None and np.isfinite(pivots[0][q, 0]) and np.isfinite(pivots[1][q, 0]):
                js, jt = pivots[0][q], pivots[1][q]
            jq = A[par] @ jt + o[par]     # the joint, carried by the parent
            # where the source's child puts its joint, relative to its parent's image
            gap = (R[par] @ js + b[par]) - (R[q] @ js + b[q])
            o[q] = jq - R[q] @ jt - scale * gap
    if weights is None:
        lab = layout.label
        X = np.einsum("nij,nj->ni", A[lab], tr) + o[lab]
    else:
        X = blended_motion(weights, A, o, tr)
    if ground_height is not None:
        X[:, 2] += sp[:, 2].min() - X[:, 2].min()
    return X
