# SPDX-License-Identifier: GPL-3.0-or-later
"""Comparing two polygon lists as meshes: the same faces, in any order, are the same mesh.

A face is its loop of vertex indices up to rotation: (0, 1, 5, 4) and (5, 4, 0, 1) are
the same face, (4, 5, 1, 0) is the same face flipped (the other orientation: not the
same). Every per-vertex quantity of the solver (shape, volume, contacts, seams) is
defined by which faces exist, not by their order, so two meshes whose faces are the
same multiset are one topology, and the solver uses the source's list. Faces
split along their diagonals (a triangulating importer) keep every vertex and every
edge, so they are accepted too. See
docs/inputs.md, "Topology check".
"""

from collections import Counter
from dataclasses import dataclass

import numpy as np

from .mesh import _polygon_arrays


@dataclass
class FaceComparison:
    """same: one topology. order: "identical" (same list), "rotated" (same order, some
    loops start at another corner), "reordered" (same faces in another order),
    "triangulated" (the faces split along diagonals, as an OBJ/glTF importer may do:
    the same surface on the same vertices) or "different". message: what differs (None when same). differing: faces of the first
    list that the second lacks (0 when same)."""

    same: bool
    order: str
    message: str = None
    differing: int = 0


def _canonical(corners, starts, sizes, reverse=False):
    """(m, 1 + K) int64 rows: size, then the loop rotated to start at its smallest
    index, padded with -1 (K = the largest size). ``reverse``: the flipped loops."""
    m = len(sizes)
    K = int(sizes.max()) if m else 0
    k = np.arange(K, dtype=np.int64)
    size = np.maximum(sizes, 1)[:, None]
    valid = k[None, :] < sizes[:, None]
    step = (-k if reverse else k)[None, :]
    pos = np.where(valid, step % size, 0)
    loop = np.where(valid, corners[np.minimum(starts[:, None] + pos, max(len(corners) - 1, 0))], -1) \
        if len(corners) else np.full((m, K), -1, dtype=np.int64)
    big = np.iinfo(np.int64).max
    first = np.argmin(np.where(valid, loop, big), axis=1)
    pos = np.where(valid, (first[:, None] + k[None, :]) % size, 0)
    rows = np.take_along_axis(loop, pos, axis=1)
    rows = np.where(valid, rows, -1)
    return np.concatenate([sizes[:, None].astype(np.int64), rows], axis=1)


def _half_edge_keys(corners, starts, sizes, n):
    poly = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    pos = np.arange(len(corners), dtype=np.int64) - starts[poly]
    nxt = corners[starts[poly] + (pos + 1) % sizes[poly]]
    return corners * n + nxt


def _refines(ca, sa, za, cb, sb, zb):
    """True when the faces of b are those of a split along diagonals (a triangulation, as
    an importer makes): every directed edge of a is one of b, every other edge of b
    joins two corners of one face of a in both directions, and each of them adds a face."""
    if len(zb) <= len(za) or not len(ca) or not len(cb):
        return False
    n = int(max(ca.max(), cb.max())) + 1
    ha, hb = np.unique(_half_edge_keys(ca, sa, za, n)), np.unique(_half_edge_keys(cb, sb, zb, n))
    if not np.isin(ha, hb, assume_unique=True).all():
        return False
    extra = np.setdiff1d(hb, ha, assume_unique=True)
    if len(extra) != 2 * (len(zb) - len(za)):
        return False
    u, v = extra // n, extra % n
    if not np.isin(v * n + u, extra).all():
        return False   # a diagonal must be used once in each direction
    same_face = []
    for k in np.unique(za[za > 3]).tolist():
        rows = ca[sa[za == k][:, None] + np.arange(k)[None, :]]
        i, j = np.triu_indices(k, 1)
        same_face.append(np.concatenate([rows[:, i] * n + rows[:, j], rows[:, j] * n + rows[:, i]], axis=None))
    if not same_face:
        return False
    return bool(np.isin(extra, np.concatenate(same_face)).all())


def _face_text(corners, starts, sizes, i):
    return ", ".join(str(int(v)) for v in corners[starts[i]:starts[i] + sizes[i]])


def compare_polygons(a, b, name_a="the first list", name_b="the second list"):
    """Compare two polygon lists (each an (m, k) array or a list of index sequences) as
    meshes; returns a FaceComparison whose message names the first differing face."""
    ca, sa, za = _polygon_arrays(a)
    cb, sb, zb = _polygon_arrays(b)
    if len(za) == len(zb) and np.array_equal(za, zb) and np.array_equal(ca, cb):
        return FaceComparison(True, "identical")
    A, B = _canonical(ca, sa, za), _canonical(cb, sb, zb)
    if A.shape[1] < B.shape[1]:
        A = np.pad(A, ((0, 0), (0, B.shape[1] - A.shape[1])), constant_values=-1)
    elif B.shape[1] < A.shape[1]:
        B = np.pad(B, ((0, 0), (0, A.shape[1] - B.shape[1])), constant_values=-1)
    if len(A) == len(B) and np.array_equal(A, B):
        return FaceComparison(True, "rotated")
    if len(A) == len(B):
        sa_rows, sb_rows = A[np.lexsort(A.T[::-1])], B[np.lexsort(B.T[::-1])]
        if np.array_equal(sa_rows, sb_rows):
            return FaceComparison(True, "reordered")
    if _refines(ca, sa, za, cb, sb, zb):
        return FaceComparison(True, "triangulated")
    ta, tb = [tuple(r) for r in A.tolist()], [tuple(r) for r in B.tolist()]
    left, right = Counter(ta) - Counter(tb), Counter(tb) - Counter(ta)
    if not left and not right:
        return FaceComparison(True, "reordered")
    count = f"{len(za)} faces in {name_a}, {len(zb)} in {name_b}"
    parts = []
    if left:
        i = next(k for k, t in enumerate(ta) if t in left)
        face = f"face {i} of {name_a} (vertices {_face_text(ca, sa, za, i)})"
        flipped = _canonical(ca[sa[i]:sa[i] + za[i]], np.zeros(1, np.int64), za[i:i + 1], reverse=True)[0]
        flipped = tuple(np.pad(flipped, (0, A.shape[1] - len(flipped)), constant_values=-1).tolist())
        if flipped in right:
            j = tb.index(flipped)
            parts.append(f"{face} is flipped in {name_b} (its face {j}: vertices {_face_text(cb, sb, zb, j)})")
        else:
            parts.append(f"{face} is not in {name_b}")
    if right and not (left and "flipped" in parts[-1]):
        j = next(k for k, t in enumerate(tb) if t in right)
        parts.append(f"face {j} of {name_b} (vertices {_face_text(cb, sb, zb, j)}) is not in {name_a}")
    n_left = sum(left.values())
    return FaceComparison(False, "different", f"{count}, {n_left} of {name_a}'s not in {name_b}; first: "
                          + "; ".join(parts), n_left)


def polygon_difference(a, b, name_a="the first list", name_b="the second list"):
    """None when the two polygon lists are one mesh (see ``compare_polygons``), else the message."""
    result = compare_polygons(a, b, name_a, name_b)
    return None if result.same else result.message
