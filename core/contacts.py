# SPDX-License-Identifier: GPL-3.0-or-later
"""Contacts of the posed source (paper section 4.3.2), as data the caller controls.

A vertex closer than the threshold t to a vertex of another part is in contact
with that part; the contact is the pair (vertex, its closest vertex there).
Pairs are grouped by part pair and by origin: a vertex already in contact with
the same part in the source's standard pose is shape-driven (e.g. heavy thighs
touching), otherwise pose-driven (e.g. a hand on the belly). A pair is also
shape-driven if it is a *resting* contact: neither part is an end of the part
tree (hands, feet, head: what a pose places on purpose), its two vertices were
already closer than ``resting_contact_ratio`` x height in the standard pose,
so little motion and the flesh in between made it (a heavy source's arms
hanging against its belly), and it is not a flexion crease. A slimmer body in
the same pose would not touch, and keeping the contact pulls a thin target's
arms into its sides (the paper's fat-to-thin limitation). A crease is a pair
whose two parts both border a third part and whose vertices both lie within
``CREASE_RADII`` seam radii of those seams (belly on thigh and thigh on thigh
when seated, across the hips): the pose makes it by bending that joint, and a
seated target of any build has it. Measured on the 7 fixture bodies (median per
group): resting pairs were 7-11 % of the height apart at rest, every hand
contact, and every forearm laid on a belly or a thigh, 16 % or more; crease
pairs lay 0.8-1.3 seam radii from the seams, a hanging upper arm's 2.0-2.1.
Default: keep pose-driven groups, drop shape-driven ones. Seam neighbours (parent and child)
are never in contact: they touch along their seam anyway, and around the joint
(armpit, back of the knee) their closeness is the skinning's, which the shape
term owns; pulling such pairs fights the repulsion of the same two parts.
Ground contacts (vertices within t of the ground in the posed source) form
groups with ``parts = (part, "ground")`` and pairs (vertex, -1); they are kept
by default whatever their origin (feet stand in the standard pose too).
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import errors, inputs
from .parts import seam_joints, seam_vertices
from .settings import as_settings

GROUND = "ground"
# a pair is a flexion crease if both vertices are within this many seam radii of the
# seams their parts share with a common neighbour
CREASE_RADII = 1.6


@dataclass
class ContactGroup:
    """parts: (name_a, name_b) (name_b may be "ground"); pairs: (k, 2) int vertex
    pairs (a-vertex, b-vertex; -1 for the ground); pose_driven: made by the pose
    (absent in the source's standard pose, and not a resting contact: see the
    module docstring); keep: whether the solver attracts them."""

    parts: tuple
    pairs: np.ndarray
    pose_driven: bool
    keep: bool

    @property
    def is_ground(self):
        return self.parts[1] == GROUND

    def __len__(self):
        return len(self.pairs)


def body_height(vertices):
    """Height in metres: extent along Z."""
    v = np.asarray(vertices, dtype=np.float64)
    return float(v[:, 2].max() - v[:, 2].min())


def _close_pairs(layout, vertices, t, exclude=None):
    """For each vertex i and each other part q with a vertex within t: (i, nearest j in q)."""
    V = vertices
    label = layout.label
    rows = []
    for q in range(layout.n_parts):
        mem = layout.members[q]
        pq = V[mem]
        lo, hi = pq.min(axis=0) - t, pq.max(axis=0) + t
        cand = np.flatnonzero(np.all((V >= lo) & (V <= hi), axis=1) & (label != q)
                              & ~layout.adjacent[q][label])
        if exclude is not None:
            cand = cand[~exclude[cand]]
        if cand.size == 0:
            continue
        d, j = cKDTree(pq).query(V[cand], k=1, distance_upper_bound=t)
        ok = np.isfinite(d) & (d <= t)
        i, j = cand[ok], mem[j[ok]]
        if exclude is not None:
            keep = ~exclude[j]
            i, j = i[keep], j[keep]
        keep = np.ones(len(i), dtype=bool)
        rows.append(np.stack([i[keep], j[keep]], axis=1))
    return np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.int64)


def _creases(layout, rest, pairs, a, b):
    """(k,) bool: pairs (i in part a, j in part b) lying at a joint both parts border:
    some part c adjacent to both, with i within CREASE_RADII seam radii of the a-c
    seam and j of the b-c seam (rest positions, metres)."""
    seams = seam_joints(rest, seam_vertices(layout))
    out = np.zeros(len(pairs), dtype=bool)
    adj = layout.adjacent
    for pa, pb in set(zip(a.tolist(), b.tolist())):
        sel = np.flatnonzero((a == pa) & (b == pb))
        for c in np.flatnonzero(adj[pa] & adj[pb]):
            (ca, ra), (cb, rb) = seams[(pa, int(c))], seams[(pb, int(c))]
            near = (np.linalg.norm(rest[pairs[sel, 0]] - ca, axis=1) <= CREASE_RADII * ra) & \
                   (np.linalg.norm(rest[pairs[sel, 1]] - cb, axis=1) <= CREASE_RADII * rb)
            out[sel[near]] = True
    return out


def never_attract_mask(never_attract, n):
    """The (n,) bool mask of vertices that never attract, or None; checks its length."""
    return inputs.mask("never_attract", never_attract, n)


def detect_contacts(source_rest, source_posed, polygons, parts, root, settings=None,
                    never_attract=None, layout=None):
    """Contact groups of the posed source (list of ContactGroup).

    source_rest, source_posed: (n, 3) metres; polygons, parts, root: the shared
    topology (see ``transfer_pose``). The threshold is the settings' threshold
    for the source's rest height. never_attract: optional (n,) bool mask of
    vertices that never attract (left out of every group). settings: a Settings
    or a dict of its fields. Checks every argument first (``core.validate``'s
    typed errors: InputTypeError, NonFiniteError, SettingsError, ...).
    """
    from .validate import validate

    s = as_settings(settings)
    lay = validate(source_rest, source_posed, source_rest, polygons, parts, root, s, layout=layout)
    rest = np.asarray(source_rest, dtype=np.float64)
    posed = np.asarray(source_posed, dtype=np.float64)
    excl = inputs.mask("never_attract", never_attract, lay.n_vertices)
    return _detect(rest, posed, lay, s, excl)


def _detect(rest, posed, lay, s, excl=None, rest_pairs=None):
    """detect_contacts on checked inputs: (n, 3) float64 arrays, the layout, checked
    Settings and the never-attract mask (or None). rest_pairs: ``_close_pairs`` of the
    rest at the threshold with that mask, when the caller has them (an animation's
    frames share one rest: half of its detection time was the rest's pairs again)."""
    t = s.threshold(body_height(rest))
    posed_pairs = _close_pairs(lay, posed, t, excl)
    if rest_pairs is None:
        rest_pairs = _close_pairs(lay, rest, t, excl)
    label = lay.label
    # (vertex, other part) already in contact at rest -> shape-driven
    rest_key = set((rest_pairs[:, 0] * lay.n_parts + label[rest_pairs[:, 1]]).tolist())
    # ends of the part tree (hands, feet, head): their contacts are placed by the pose
    leaf = np.ones(lay.n_parts, dtype=bool)
    leaf[lay.parent[lay.parent >= 0]] = False
    groups = []
    if len(posed_pairs):
        a, b = label[posed_pairs[:, 0]], label[posed_pairs[:, 1]]
        shape = np.array([k in rest_key for k in (posed_pairs[:, 0] * lay.n_parts + b).tolist()],
                         dtype=bool).reshape(-1)
        if s.resting_contact_ratio > 0:
            gap = np.linalg.norm(rest[posed_pairs[:, 0]] - rest[posed_pairs[:, 1]], axis=1)
            resting = ~leaf[a] & ~leaf[b] & (gap < s.resting_contact_ratio * body_height(rest))
            if np.any(resting):
                resting &= ~_creases(lay, rest, posed_pairs, a, b)
            shape |= resting
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        for (pa, pb, sd) in sorted(set(zip(lo.tolist(), hi.tolist(), shape.tolist()))):
            sel = (lo == pa) & (hi == pb) & (shape == sd)
            pr = posed_pairs[sel]
            # orient pairs as (vertex in pa, vertex in pb)
            flip = label[pr[:, 0]] != pa
            pr[flip] = pr[flip][:, ::-1]
            pr = np.unique(pr, axis=0)
            groups.append(ContactGroup((lay.names[pa], lay.names[pb]), pr, pose_driven=not sd, keep=not sd))
    if s.use_ground:
        g = s.ground_height
        near = posed[:, 2] - g <= t
        if excl is not None:
            near &= ~excl
        at_rest = rest[:, 2] - g <= t
        for q in range(lay.n_parts):
            sel = near & (label == q)
            if np.any(sel):
                idx = np.flatnonzero(sel)
                pr = np.stack([idx, np.full(len(idx), -1)], axis=1)
                groups.append(ContactGroup((lay.names[q], GROUND), pr,
                                           pose_driven=not bool(np.any(at_rest[idx])), keep=True))
    return groups


def kept_pairs(groups, n, never_attract=None):
    """(vertex pairs (k, 2), ground vertices (g,)) of the kept groups, minus never-attract vertices."""
    pairs, ground = [], []
    for gr in groups or ():
        if not gr.keep:
            continue
        pr = np.asarray(gr.pairs, dtype=np.int64).reshape(-1, 2)
        if pr.size and (pr[:, 0].min() < 0 or pr[:, 0].max() >= n or pr[:, 1].max() >= n
                        or (not gr.is_ground and pr[:, 1].min() < 0)):
            raise errors.ContactError(
                f"contact group {gr.parts} has vertex indices outside 0..{n - 1}")
        (ground if gr.is_ground else pairs).append(pr)
    P = np.concatenate(pairs) if pairs else np.zeros((0, 2), dtype=np.int64)
    G = np.concatenate(ground)[:, 0] if ground else np.zeros(0, dtype=np.int64)
    if never_attract is not None:
        m = np.asarray(never_attract, dtype=bool).reshape(-1)
        P = P[~(m[P[:, 0]] | m[P[:, 1]])]
        G = G[~m[G]]
    return P, np.unique(G)
