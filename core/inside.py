# SPDX-License-Identifier: GPL-3.0-or-later
"""Inside tests by ray parity against a closed triangle surface (mathutils BVHTree).

mathutils is importable only once Blender's ``bpy`` module has been imported by
the caller (the add-on, the tests, the benchmark); this package never imports bpy.
"""

import contextlib
import gc

import numpy as np

from . import errors

# A skewed ray direction: never parallel to axis-aligned faces or edges of
# typical meshes, so grazing hits along edges are rare.
RAY_DIRECTION = np.array([0.5390, 0.3176, 0.7801]) / np.linalg.norm([0.5390, 0.3176, 0.7801])
# Second and third directions for the parity vote (unit, unrelated to the first).
SECOND_DIRECTION = np.array([-0.48, 0.21, -0.85]) / np.linalg.norm([-0.48, 0.21, -0.85])
THIRD_DIRECTION = np.array([0.27, -0.91, 0.31]) / np.linalg.norm([0.27, -0.91, 0.31])
MAX_HITS = 64


def bvh_class():
    """mathutils.bvhtree.BVHTree, or DependencyError if bpy has not been imported."""
    try:
        from mathutils.bvhtree import BVHTree
    except ImportError as exc:
        raise errors.DependencyError(
            "mathutils.bvhtree is unavailable: import bpy (Blender's Python module) before "
            "calling the solver") from exc
    return BVHTree


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector off for the block (back on after, if it was on).

    A tree's vertex lists and each ray cast's returned tuple and Vectors are many small
    container objects: every 700 of them start a collection, and the older generations'
    collections traverse every object the process holds (Blender's, the add-on's). Results
    are unchanged: only when garbage is collected differs (the collector catches up after)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def build_tree(surf_vertices, surf_tris):
    """BVHTree over a triangle surface (lists are 3-5x faster to pass than arrays)."""
    BVHTree = bvh_class()
    v = np.asarray(surf_vertices, dtype=np.float64)
    t = np.asarray(surf_tris, dtype=np.int64)
    return BVHTree.FromPolygons(v.tolist(), t.tolist(), all_triangles=True)


def inside_mask_tree(tree, points, extent, direction=RAY_DIRECTION):
    """Ray parity against a prebuilt tree. extent: the surface's size in metres (sets the re-cast step)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(pts), dtype=bool)
    d = tuple(float(x) for x in direction)
    # BVHTree works in float32: step well past the hit (10 um on a 1 m surface)
    step = max(float(extent), 1e-9) * 1e-5
    dx, dy, dz = d[0] * step, d[1] * step, d[2] * step
    cast = tree.ray_cast
    for i, (x, y, z) in enumerate(pts.tolist()):
        hits = 0
        origin = (x, y, z)
        while hits < MAX_HITS:
            loc = cast(origin, d)[0]
            if loc is None:
                break
            hits += 1
            # re-cast from just past the hit, so each crossing counts once
            origin = (loc[0] + dx, loc[1] + dy, loc[2] + dz)
        out[i] = hits & 1
    return out


def inside_vote_tree(tree, points, extent, rotation=None, symmetric=False):
    """Ray parity robust to grazing rays: a ray along an edge or through a vertex can
    count a crossing twice or not at all, so a point is inside when two of three
    unrelated directions say so. Only the points the first direction finds inside are
    cast again (few, and a false inside would cost a push or a penetration report).
    rotation: optional (3, 3), the directions turned with it (the solver turns them with
    the body, so that a turned scene casts the same rays through the same triangles).
    symmetric: cast the second direction for every point and the third where the two
    disagree (a majority of three whatever the first says): otherwise a first ray that
    grazes an edge and misses a crossing calls the point outside alone, and which edges a
    ray grazes within float32 rounding changes with any tiny change of the input (a vertex
    1.1 mm inside the belly was outside in the same scene turned, measured)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dirs = (RAY_DIRECTION, SECOND_DIRECTION, THIRD_DIRECTION)
    if rotation is not None:
        dirs = tuple(np.asarray(rotation, dtype=np.float64) @ d for d in dirs)
    inside = inside_mask_tree(tree, pts, extent, dirs[0])
    if symmetric:
        second = inside_mask_tree(tree, pts, extent, dirs[1])
        j = np.flatnonzero(second != inside)
        if j.size:
            inside[j] = inside_mask_tree(tree, pts[j], extent, dirs[2])
        return inside
    k = np.flatnonzero(inside)
    if k.size:
        second = inside_mask_tree(tree, pts[k], extent, dirs[1])
        if not second.all():
            j = k[~second]
            second[~second] = inside_mask_tree(tree, pts[j], extent, dirs[2])
        inside[k] = second
    return inside


def inside_mask(points, surf_vertices, surf_tris):
    """(k,) bool: points strictly inside a closed, consistently oriented triangle surface
    (coordinates in metres), by the parity of ray crossings (2 of 3 directions)."""
    from .inputs import shaped

    v = np.asarray(shaped("surf_vertices", surf_vertices, 3, "iuf", "coordinates"), dtype=np.float64)
    pts = np.asarray(shaped("points", points, 3, "iuf", "coordinates"), dtype=np.float64)
    surf_tris = shaped("surf_tris", surf_tris, 3, "iu", "vertex index triples")
    if len(surf_tris) and (surf_tris.min() < 0 or surf_tris.max() >= len(v)):
        raise errors.InputTypeError(f"surf_tris: indices outside 0..{len(v) - 1}")
    if len(pts) == 0 or len(surf_tris) == 0:
        return np.zeros(len(pts), dtype=bool)
    extent = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    return inside_vote_tree(build_tree(v, surf_tris), pts, extent)
