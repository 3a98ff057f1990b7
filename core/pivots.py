# SPDX-License-Identifier: GPL-3.0-or-later
"""The limbs' pivots from a body's own rig, when it has one (issue #15; docs/solver.md).

The method is rigging-free: without rigs, each part's start turns about the centroid of its
seam with its parent, offset as the source's joint is (``core.initial``). But where a rig
bends a limb is not always where its mesh narrows: MakeHuman's height, age and weight targets
move the rig's knee up to 80 mm along the leg against the knee's seam (docs/solver.md,
"Contact-free PVE and the target's rig"), and an animator's Target bends where its rig says.
So when the Source and the Target both have an armature, each part whose joint both rigs give
turns about the Target's (``core.initial.posed_by_parts``); this module finds a rig's joints.

A part's joint is found from the rig's skin weights, with the bone-name presets only as a
hint, so any rig works (MPFB2, Mixamo, Rigify, a studio's own): each bone belongs to the part
that holds most of its weight (a bone without weight, like a control or a root bone, to its
parent's part). A part's candidates are its *entry bones* (its bones whose parent bone belongs
to another part) and, when the rig fits a preset of ``core.bone_maps``, its bones that are a
preset joint (MPFB2's shoulder01 holds most of the deltoid and enters the upper arm, but the arm
turns about upperarm01's head, the preset's LeftArm; twist bones, upperleg02 or Rigify's .001
segments, are neither). The part's pivot is the candidate's head nearest the centroid of the
part's seam with its parent, if it lies within ``MAX_SEAM_RADII`` seam radii of it (a rig far
from its mesh gives no pivot, and the part keeps the rigging-free start). Metres, the body's
rest coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import bone_maps
from .parts import joints, seam_vertices

#: Farthest a rig joint may be from the centroid of the part's seam, in seam radii (the mean
#: distance of the seam's vertices from their centroid). The fixtures' rigs put the knee up
#: to ~1.6 knee-seam radii away (short stocky male); a bone 3 radii off is not that joint.
MAX_SEAM_RADII = 3.0


@dataclass
class RigPivots:
    """Per part (layout order): the pivot (p, 3) metres (NaN rows: none, the root and parts
    without a rig joint), the rig bone whose head it is (-1: none), and one line per part
    that has a parent but got no pivot, saying why."""

    points: np.ndarray
    bones: np.ndarray
    refused: list = field(default_factory=list)

    @property
    def count(self):
        return int(np.isfinite(self.points[:, 0]).sum())

    def by_name(self, names):
        """{part name: (3,) pivot} for the parts that have one (``transfer_pose``'s input)."""
        return {names[q]: self.points[q].copy() for q in range(len(names)) if np.isfinite(self.points[q, 0])}


def bone_parts(layout, bone_parents, weights):
    """(b,) the part each bone belongs to: the part holding most of its weight; a bone
    without weight takes its parent's part (-1 when no ancestor has weight).
    weights: (n, b) dense or scipy sparse, the body's skin weights per vertex."""
    parents = np.asarray(bone_parents, dtype=np.int64)
    b = len(parents)
    mass = np.zeros((b, layout.n_parts))
    W = weights.tocsc() if hasattr(weights, "tocsc") else np.asarray(weights, dtype=np.float64)
    for q, idx in enumerate(layout.members):
        mass[:, q] = np.asarray(W[np.asarray(idx, dtype=np.int64)].sum(axis=0)).ravel()
    own = np.where(mass.max(axis=1) > 0, mass.argmax(axis=1), -1)
    out = own.copy()
    for i in range(b):
        j, steps = i, 0
        while own[j] < 0 and parents[j] >= 0 and steps < b:    # up to an ancestor with weight
            j, steps = parents[j], steps + 1
        out[i] = own[j]
    return out


def rig_pivots(layout, rest, bone_heads, bone_parents, weights, bone_names=None):
    """The pivots of ``layout``'s parts from a rig (a RigPivots).

    rest: (n, 3) the body's rest vertices; bone_heads: (b, 3) the rig's rest bone heads in
    the same coordinates (metres); bone_parents: (b,) parent index, -1 = root; weights:
    (n, b) skin weights (dense or scipy sparse; a vertex's row need not sum to 1);
    bone_names: optional, for the report lines."""
    heads = np.asarray(bone_heads, dtype=np.float64).reshape(-1, 3)
    parents = np.asarray(bone_parents, dtype=np.int64)
    X = np.asarray(rest, dtype=np.float64)
    part = bone_parts(layout, parents, weights)
    J = joints(layout, X)
    seams = seam_vertices(layout)
    p = layout.n_parts
    points = np.full((p, 3), np.nan)
    bones = np.full(p, -1, dtype=np.int64)
    refused = []
    names = [str(n) for n in bone_names] if bone_names is not None else None
    name = (lambda i: names[i]) if names is not None else (lambda i: f"bone {i}")
    joint_bones = _preset_bones(names) if names is not None else set()
    for q in range(p):
        par = int(layout.parent[q])
        if par < 0:
            continue
        cand = [i for i in range(len(parents)) if part[i] == q
                and (parents[i] < 0 or part[parents[i]] != q or i in joint_bones)]
        if not cand:
            refused.append(f"{layout.names[q]}: no bone of the rig holds most of its weight there")
            continue
        loop = seams.get((min(q, par), max(q, par)))
        ring = (np.concatenate([np.asarray(x, dtype=np.int64).ravel() for x in loop]) if loop is not None
                else np.asarray(layout.members[q], dtype=np.int64))
        radius = float(np.linalg.norm(X[ring] - J[q], axis=1).mean())
        d = np.linalg.norm(heads[cand] - J[q], axis=1)
        k = int(np.argmin(d))
        if d[k] > MAX_SEAM_RADII * radius:
            refused.append(f"{layout.names[q]}: the head of {name(cand[k])} is {d[k] * 1000:.0f} mm from its "
                           f"seam with {layout.names[par]} ({d[k] / max(radius, 1e-12):.1f} seam radii; at most "
                           f"{MAX_SEAM_RADII:g})")
            continue
        points[q] = heads[cand[k]]
        bones[q] = cand[k]
    return RigPivots(points=points, bones=bones, refused=refused)


def _preset_bones(names):
    """Indices of the bones that are a joint of the preset the names fit (a joint the rig
    splits over several bones, MakeHuman's five toes, is none); empty without a preset."""
    preset, _ = bone_maps.detect_preset(names)
    if preset is None:
        return set()
    index = {}
    for i, n in enumerate(names):
        index.setdefault(bone_maps.normalise(n), i)
    out = set()
    for group in bone_maps.PRESETS[preset].values():
        found = [index[bone_maps.normalise(g)] for g in group if bone_maps.normalise(g) in index]
        if len(found) == 1:      # several found: parallel bones (toes), no single joint
            out.add(found[0])
    return out
