# SPDX-License-Identifier: GPL-3.0-or-later
"""Distances and inside tests used while generating fixtures (BVHTree; needs bpy's mathutils)."""

from __future__ import annotations

import numpy as np

try:
    import bpy  # noqa: F401  (mathutils.bvhtree is only importable after bpy)
except ImportError:  # pragma: no cover
    pass
from mathutils import Vector
from mathutils.bvhtree import BVHTree


def tris_of(quads: np.ndarray) -> np.ndarray:
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


class Surface:
    """A (possibly open) triangle surface with signed distances from face normals.

    Negative = behind the nearest face (inside, for an outward-oriented surface). Reliable
    near the surface and away from its open borders; the generator only asks there.
    """

    def __init__(self, verts: np.ndarray, faces: np.ndarray, ignore=None):
        """``ignore``: per-face mask; a point whose nearest face is ignored (e.g. the rim of
        an open border) gets distance +inf (no opinion)."""
        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces)
        self.ignore = None if ignore is None else np.asarray(ignore, dtype=bool)
        self.tree = BVHTree.FromPolygons(self.verts.tolist(), self.faces.tolist())

    def signed_distance(self, points: np.ndarray, max_dist: float = 1.0):
        out = np.full(len(points), np.inf)
        normals = np.zeros((len(points), 3))
        nearest = np.zeros((len(points), 3))
        for i, p in enumerate(np.asarray(points, dtype=np.float64)):
            loc, nor, fi, d = self.tree.find_nearest(Vector(p), max_dist)
            if loc is None or (self.ignore is not None and self.ignore[fi]):
                continue
            loc, nor = np.array(loc), np.array(nor)
            s = 1.0 if np.dot(p - loc, nor) >= 0 else -1.0
            out[i], normals[i], nearest[i] = s * d, nor, loc
        return out, normals, nearest

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Ray-parity inside test (closed surface), majority of three skewed directions:
        skinned meshes fold over themselves at the armpits, where one ray can miscount."""
        dirs = [Vector(v).normalized() for v in ((0.5773, 0.5774, 0.5773), (-0.3, 0.2, 0.93),
                                                 (0.41, -0.83, 0.37))]
        res = np.zeros(len(points), dtype=bool)
        for i, p in enumerate(np.asarray(points, dtype=np.float64)):
            votes = 0
            for d in dirs:
                o, hits = Vector(p), 0
                while True:
                    loc, _, _, _ = self.tree.ray_cast(o, d)
                    if loc is None:
                        break
                    hits += 1
                    o = loc + d * 1e-6
                votes += hits % 2
            res[i] = votes >= 2
        return res


def open_surface(verts, quads, labels, excluded_parts) -> Surface:
    """Surface of the quads touching none of the excluded parts; the ring of faces
    next to the removed ones is ignored (signs are unreliable at an open border)."""
    ex = np.isin(labels, list(excluded_parts))
    removed = ex[quads].any(axis=1)
    keep = quads[~removed]
    border = np.zeros(len(labels), dtype=bool)
    border[quads[removed].ravel()] = True
    rim = border[keep].any(axis=1)
    tris = tris_of(keep)
    return Surface(verts, tris, ignore=np.concatenate([rim, rim]))


def faces_without(quads: np.ndarray, labels: np.ndarray, excluded_parts) -> np.ndarray:
    """Triangles of the quads that touch none of the excluded part indices."""
    ex = np.isin(labels, list(excluded_parts))
    keep = ~ex[quads].any(axis=1)
    return tris_of(quads[keep])
