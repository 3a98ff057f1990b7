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

    def __init__(self, verts: np.ndarray, faces: np.ndarray):
        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces)
        self.tree = BVHTree.FromPolygons(self.verts.tolist(), self.faces.tolist())

    def signed_distance(self, points: np.ndarray, max_dist: float = 1.0):
        out = np.full(len(points), np.inf)
        normals = np.zeros((len(points), 3))
        nearest = np.zeros((len(points), 3))
        for i, p in enumerate(np.asarray(points, dtype=np.float64)):
            loc, nor, _, d = self.tree.find_nearest(Vector(p), max_dist)
            if loc is None:
                continue
            loc, nor = np.array(loc), np.array(nor)
            s = 1.0 if np.dot(p - loc, nor) >= 0 else -1.0
            out[i], normals[i], nearest[i] = s * d, nor, loc
        return out, normals, nearest

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Ray-parity inside test (valid only for a closed surface)."""
        res = np.zeros(len(points), dtype=bool)
        d = Vector((0.5773, 0.5774, 0.5773)).normalized()  # skewed, avoids axis-aligned edges
        for i, p in enumerate(np.asarray(points, dtype=np.float64)):
            o, hits = Vector(p), 0
            while True:
                loc, _, _, _ = self.tree.ray_cast(o, d)
                if loc is None:
                    break
                hits += 1
                o = loc + d * 1e-6
            res[i] = hits % 2 == 1
        return res


def faces_without(quads: np.ndarray, labels: np.ndarray, excluded_parts) -> np.ndarray:
    """Triangles of the quads that touch none of the excluded part indices."""
    ex = np.isin(labels, list(excluded_parts))
    keep = ~ex[quads].any(axis=1)
    return tris_of(quads[keep])
