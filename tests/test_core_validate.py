# SPDX-License-Identifier: GPL-3.0-or-later
"""Each validation failure raises its typed error with a message naming the counts."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import errors, tube


@pytest.fixture
def case():
    v, polys, parts = tube.tube([0.2, 0.2, 0.2], radius=0.04, ring_vertices=12, rings_per_part=4)
    v = v + [0, 0, 1.0]
    return v, v.copy(), v * [1, 1.2, 1.2], polys, parts


def run(case, **changes):
    args = dict(zip(("source_rest", "source_posed", "target_rest", "polygons", "parts"), case))
    args["root"] = "p0"
    args.update(changes)
    return core.validate(**args)


def test_valid_inputs_return_the_layout(case):
    lay = run(case)
    assert lay.names == ("p0", "p1", "p2")
    assert issubclass(errors.VertexCountMismatch, core.TransferError)
    assert issubclass(core.TransferError, ValueError)


def test_vertex_counts_differ(case):
    with pytest.raises(errors.VertexCountMismatch, match="source rest has 146, source posed has 146, target rest has 145"):
        run(case, target_rest=case[2][:-1])


def test_polygon_lists_differ(case):
    other = [list(p) for p in case[3]]
    other[0] = other[0][::-1]
    with pytest.raises(errors.PolygonMismatch, match="target's polygon list differs"):
        run(case, target_polygons=other)
    bad = [list(p) for p in case[3]] + [[0, 1, 999]]
    with pytest.raises(errors.PolygonMismatch, match="outside 0..145"):
        run(case, polygons=bad)


def test_vertex_in_no_part_or_two(case):
    parts = dict(case[4])
    parts["p1"] = parts["p1"][1:]
    with pytest.raises(errors.PartAssignmentError, match="1 of 146 vertices are in no part"):
        run(case, parts=parts)
    parts = dict(case[4])
    parts["p1"] = np.concatenate([parts["p1"], parts["p0"][:3]])
    with pytest.raises(errors.PartAssignmentError, match="3 of 146 vertices are in more than one part"):
        run(case, parts=parts)


def test_empty_part(case):
    parts = dict(case[4])
    parts["p3"] = []
    with pytest.raises(errors.EmptyPartError, match="'p3' has no vertices"):
        run(case, parts=parts)


def test_parts_not_one_tree(case):
    with pytest.raises(errors.PartTreeError, match="root part 'hips' is not one of the 3 parts"):
        run(case, root="hips")
    # two separate tubes, one part each: no seam joins them
    v, polys, parts = tube.tube([0.2, 0.2], radius=0.04, ring_vertices=12, rings_per_part=4)
    w = v + [1.0, 0, 1.0]
    n = len(v)
    two = np.vstack([v + [0, 0, 1.0], w])
    polys2 = [list(p) for p in polys] + [[i + n for i in p] for p in polys]
    parts2 = {"a": np.arange(n), "b": np.arange(n, 2 * n)}
    with pytest.raises(errors.PartTreeError, match="1 of 2 parts are not connected to the root 'a'"):
        run((two, two, two, polys2, parts2), root="a")


def test_open_part_surface(case):
    polys = [list(p) for p in case[3]]
    del polys[20]  # a quad of p0's side: a hole
    with pytest.raises(errors.OpenPartSurfaceError, match=r"p0 \(4 boundary edges\)"):
        run(case, polygons=polys)


def test_nan_coordinates(case):
    bad = case[1].copy()
    bad[[3, 7], 1] = np.nan
    with pytest.raises(errors.NonFiniteError, match="source posed: 2 of 146 vertices"):
        run(case, source_posed=bad)


def test_degenerate_faces(case):
    polys = [list(p) for p in case[3]]
    polys[5] = [polys[5][0], polys[5][0], polys[5][1], polys[5][2]]
    with pytest.raises(errors.DegenerateFaceError, match="repeat a vertex"):
        run(case, polygons=polys)
    flat = case[2].copy()
    q = case[3][5]
    flat[q[1]] = flat[q[0]]  # two corners at one point: zero-area triangles
    with pytest.raises(errors.DegenerateFaceError, match="target rest: 2 of"):
        run(case, target_rest=flat)


def test_transfer_pose_validates_before_any_work(case):
    with pytest.raises(errors.VertexCountMismatch):
        core.transfer_pose(case[0], case[1][:-2], case[2], case[3], case[4], "p0")
    with pytest.raises(errors.SettingsError, match="minimizer .*= 'slow' is not one of the choices; allowed: 'fast' or 'paper'"):
        core.transfer_pose(*case, "p0", core.Settings(minimizer="slow"))
