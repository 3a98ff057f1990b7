# SPDX-License-Identifier: GPL-3.0-or-later
"""Input validation, run before any work; raises typed errors with counts."""

import numpy as np

from . import errors, inputs
from .face_sets import polygon_difference
from .mesh import _polygon_arrays, face_normals, triangulate
from .parts import labels_from_parts, part_layout
from .settings import as_settings
from .placement import place

# triangles smaller than this (m^2; 1 um x 1 um) are degenerate
MIN_TRIANGLE_AREA = 1e-12


def _points(name, a):
    return inputs.points(name, a)


def validate(source_rest, source_posed, target_rest, polygons, parts, root, settings=None,
             contacts=None, source_polygons=None, target_polygons=None, layout=None, names=None,
             target_axes=None):
    """Check the inputs of ``transfer_pose``; return the PartLayout.

    layout: the PartLayout of this exact topology if already validated (skips the
    part tree and watertightness checks). source_polygons, target_polygons: the
    other meshes' polygon lists, compared with ``polygons`` as meshes (the same
    faces in another order pass; ``core.face_sets``).

    Raises SettingsError (settings: a Settings, a dict of its fields or None),
    InputTypeError (wrong type, shape or dtype of any argument; ``core.inputs``),
    NonFiniteError / CoordinateRangeError (NaN, inf, or beyond 10 km: names the
    array, the vertex and its value), VertexCountMismatch (names the counts),
    PolygonMismatch (polygon lists differ: names the first differing face; or
    index missing vertices), PartAssignmentError, EmptyPartError, PartTreeError,
    OpenPartSurfaceError (names the part and the boundary edges left after
    closing seams), DegenerateFaceError, ContactError.
    PartIslandError (a part of several pieces), and the units checks of
    ``core.placement.place``: UnitsError (Target/Source heights, posed source
    scale). Whether the Source stands is the scene's question: ``core.placement.place``
    (the add-on and the batch call it) refuses a lying Source.
    names: optional {"source", "posed", "target"} -> how those messages name them.
    target_axes: optional (3, 3) rotation of the Target's object: its axes are candidate
    ups (``core.placement.target_alignment``; PlacementError when the Target's up is near
    none of them nor a world axis).
    """
    from .contacts import kept_pairs

    settings = as_settings(settings)
    sr = _points("source rest", source_rest)
    sp_ = _points("source posed", source_posed)
    tr = _points("target rest", target_rest)
    counts = {"source rest": len(sr), "source posed": len(sp_), "target rest": len(tr)}
    if len(set(counts.values())) != 1:
        raise errors.VertexCountMismatch(
            "vertex counts differ: " + ", ".join(f"{k} has {v}" for k, v in counts.items()))
    n = len(sr)
    parts = inputs.parts(parts)
    inputs.root(root, parts)
    inputs.layout(layout, n)
    _polygon_arrays(polygons)  # InputTypeError for a wrong type, shape or dtype
    for name, other in (("source", source_polygons), ("target", target_polygons)):
        if other is None:
            continue
        _polygon_arrays(other, f"{name} polygons")
        diff = polygon_difference(polygons, other, "the shared list", f"the {name}'s")
        if diff is not None:
            raise errors.PolygonMismatch(f"the {name}'s polygon list differs from the shared one: {diff}")
    corners, _, sizes = _polygon_arrays(polygons)
    if len(sizes) == 0:
        raise errors.PolygonMismatch("the polygon list is empty")
    if np.any(sizes < 3):
        raise errors.DegenerateFaceError(f"{int(np.sum(sizes < 3))} polygons have fewer than 3 corners")
    if corners.min() < 0 or corners.max() >= n:
        raise errors.PolygonMismatch(
            f"polygons index vertices outside 0..{n - 1} (min {corners.min()}, max {corners.max()}); "
            f"the meshes have {n} vertices")
    labels_from_parts(n, parts)  # PartAssignmentError / EmptyPartError with counts
    tris = triangulate(polygons)
    rep = (tris[:, 0] == tris[:, 1]) | (tris[:, 1] == tris[:, 2]) | (tris[:, 0] == tris[:, 2])
    if rep.any():
        raise errors.DegenerateFaceError(f"{int(rep.sum())} triangles repeat a vertex")
    for name, v in (("source rest", sr), ("target rest", tr), ("source posed", sp_)):
        area = 0.5 * np.linalg.norm(face_normals(v, tris, normalize=False), axis=1)
        small = area < MIN_TRIANGLE_AREA
        if small.any():
            raise errors.DegenerateFaceError(
                f"{name}: {int(small.sum())} of {len(tris)} triangles have (near) zero area "
                f"(< {MIN_TRIANGLE_AREA} m^2)")
    lay = part_layout(polygons, parts, root) if layout is None else layout  # PartTreeError
    if lay.n_vertices != n:
        raise errors.PolygonMismatch(f"the topology has {lay.n_vertices} vertices, the meshes {n}")
    openp = np.flatnonzero(lay.open_edges > 0)
    if openp.size:
        desc = ", ".join(f"{lay.names[q]} ({int(lay.open_edges[q])} boundary edges)" for q in openp)
        raise errors.OpenPartSurfaceError(
            f"{openp.size} part(s) are not watertight after closing their seams: {desc}; "
            "the mesh must be closed and consistently oriented")
    if contacts is not None:
        kept_pairs(inputs.contacts(contacts, n, lay.names), n)
    place(sr, sp_, tr, polygons, settings, names, upright=False,
          target_axes=inputs.rotation("target_axes", target_axes))   # UnitsError, the Target's up
    return lay
