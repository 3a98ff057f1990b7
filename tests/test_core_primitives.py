# SPDX-License-Identifier: GPL-3.0-or-later
"""Geometry primitives on hand-made meshes with known answers."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import mesh, parts, tube


def test_triangulate_mixed_ngons():
    tris, poly = mesh.triangulate([[0, 1, 2, 3], [3, 2, 4], [0, 3, 4, 5, 6]], return_index=True)
    assert tris.dtype == np.int64
    assert tris.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4], [0, 3, 4], [0, 4, 5], [0, 5, 6]]
    assert poly.tolist() == [0, 0, 1, 2, 2, 2]
    assert core.triangulate(np.array([[0, 1, 2, 3]])).shape == (2, 3)


def test_edges_and_laplacian_on_a_quad_strip():
    polys = np.array([[0, 1, 4, 3], [1, 2, 5, 4]])
    e = core.unique_edges(polys)
    assert np.all(e[:, 0] < e[:, 1])
    assert len(e) == 7  # the quad diagonals are not edges
    rng = np.random.default_rng(1)
    V = rng.normal(size=(6, 3))
    L = core.uniform_laplacian(6, polys)
    # vertex 1 has neighbours 0, 2, 4
    assert np.allclose((L @ V)[1], (V[0] + V[2] + V[4]) / 3 - V[1])
    assert np.allclose(L @ np.ones(6), 0)


def _box():
    v = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float)
    # outward-oriented quads of the unit cube
    polys = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    return v, polys


def test_normals_point_outward_and_frames_are_orthonormal():
    v, polys = _box()
    tris = core.triangulate(polys)
    n = core.vertex_normals(v, tris)
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    assert np.all(np.sum(n * (v - 0.5), axis=1) > 0)
    anchors = mesh.frame_anchors(len(v), polys)
    F = core.local_frames(v, tris, anchors)
    assert np.allclose(np.einsum("nij,nkj->nik", F, F), np.eye(3))
    assert np.allclose(F[:, 0], n)
    # f2 lies in the plane spanned by the normal and the anchor direction
    d = v[anchors] - v
    assert np.allclose(np.einsum("ni,ni->n", np.cross(F[:, 0], F[:, 1]), d), np.einsum("ni,ni->n", F[:, 2], d))
    assert np.allclose(np.einsum("ni,ni->n", F[:, 2], d), 0, atol=1e-12)


def test_tube_parts_are_a_chain_with_watertight_closed_surfaces():
    v, polys, pts = tube.tube([0.3, 0.2, 0.25], radius=0.05, ring_vertices=24, rings_per_part=8)
    lay = core.part_layout(polys, pts, "p0")
    assert lay.names == ("p0", "p1", "p2")
    assert lay.parent.tolist() == [-1, 0, 1]
    assert lay.order.tolist() == [0, 1, 2]
    assert lay.open_edges.tolist() == [0, 0, 0]
    vols = core.part_volumes(lay, v)
    whole = core.part_volumes(core.part_layout(polys, {"all": np.arange(len(v))}, "all"), v)[0]
    assert np.isclose(vols.sum(), whole)
    # a polygonal tube: volume ~ area of the 24-gon times length, minus the cone-like caps
    assert np.all(vols > 0)
    for p in range(3):
        sv, st = core.closed_surface(lay, v, p)
        und = np.sort(np.concatenate([st[:, [0, 1]], st[:, [1, 2]], st[:, [2, 0]]]), axis=1)
        _, cnt = np.unique(und, axis=0, return_counts=True)
        assert np.all(cnt == 2)  # every edge in exactly two triangles
    J = core.joints(lay, v)
    assert np.allclose(J[1, 1:], 0, atol=1e-12)
    # the seam between p0 and p1 lies between their rings
    assert 0.26 < J[1, 0] < 0.32


def test_part_volumes_of_a_cut_box_add_up_to_one():
    # a 2x1x1 box made of two unit cubes split per vertex; exact volume 2
    xs = [0, 1, 2]
    v = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in xs], dtype=float)
    idx = {tuple(p): i for i, p in enumerate(v.astype(int).tolist())}
    q = lambda *c: [idx[t] for t in c]
    polys = [q((0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0)), q((1, 0, 0), (1, 1, 0), (2, 1, 0), (2, 0, 0)),
             q((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)), q((1, 0, 1), (2, 0, 1), (2, 1, 1), (1, 1, 1)),
             q((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)), q((1, 0, 0), (2, 0, 0), (2, 0, 1), (1, 0, 1)),
             q((0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)), q((1, 1, 0), (1, 1, 1), (2, 1, 1), (2, 1, 0)),
             q((0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0)), q((2, 0, 0), (2, 1, 0), (2, 1, 1), (2, 0, 1))]
    left = np.flatnonzero(v[:, 0] < 0.5)
    right = np.flatnonzero(v[:, 0] >= 0.5)
    lay = core.part_layout(polys, {"a": left, "b": right}, "a")
    vols = core.part_volumes(lay, v)
    assert np.isclose(vols.sum(), 2.0)
    # the side quads of the first cube have two corners in each part: the tie goes to "a",
    # so "a" is exactly the first cube, closed by the seam square at x = 1
    assert np.allclose(vols, [1.0, 1.0])
    assert lay.open_edges.tolist() == [0, 0]


def test_inside_mask_matches_an_analytic_box():
    v, polys = _box()
    tris = core.triangulate(polys)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.5, 1.5, size=(4000, 3))
    inside = core.inside_mask(pts, v, tris)
    truth = np.all((pts > 0) & (pts < 1), axis=1)
    assert np.array_equal(inside, truth)
    # points on a grid aligned with the box's edges and diagonals (grazing rays)
    g = np.array([[x, y, z] for x in (0.25, 0.5, 0.75) for y in (0.5, 1.5) for z in (0.5, -0.5)])
    assert np.array_equal(core.inside_mask(g, v, tris), np.all((g > 0) & (g < 1), axis=1))


def test_inside_mask_on_a_tube_part():
    v, polys, pts = tube.tube([0.3, 0.3], radius=0.05, ring_vertices=32, rings_per_part=8)
    lay = core.part_layout(polys, pts, "p0")
    sv, st = core.closed_surface(lay, v, "p1")
    q = np.array([[0.45, 0.0, 0.0], [0.45, 0.03, 0.03], [0.45, 0.05, 0.05], [0.1, 0, 0], [0.59, 0, 0.0]])
    assert core.inside_mask(q, sv, st).tolist() == [True, True, False, False, True]


def test_real_body_parts_close_watertight_and_volumes_add_up():
    from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
    topo = bd.load_topology()
    rest = bd.load_body("average_male").rest
    lay = core.part_layout(topo.polygons, topo.parts, topo.root)
    assert lay.names[lay.root] == "hips"
    assert lay.names[lay.parent[lay.index("hand.L")]] == "forearm.L"
    assert lay.names[lay.parent[lay.index("upperarm.R")]] == "chest"
    assert lay.open_edges.sum() == 0
    for p in range(lay.n_parts):
        sv, st = core.closed_surface(lay, rest, p)
        directed = np.concatenate([st[:, [0, 1]], st[:, [1, 2]], st[:, [2, 0]]])
        _, cnt = np.unique(directed, axis=0, return_counts=True)
        assert np.all(cnt == 1), lay.names[p]  # no directed edge twice: consistently oriented
        und = np.sort(directed, axis=1)
        _, cnt = np.unique(und, axis=0, return_counts=True)
        assert np.all(cnt == 2), lay.names[p]  # every edge in two triangles: watertight
    vols = core.part_volumes(lay, rest)
    whole = core.part_volumes(core.part_layout(topo.polygons, {"all": np.arange(len(rest))}, "all"), rest)[0]
    assert np.all(vols > 0)
    assert np.isclose(vols.sum(), whole, rtol=1e-9)
    assert 0.055 < whole < 0.07  # the average male is about 63 L


def test_volume_gradient_matches_finite_differences():
    from bl_ext.user_default.contact_shape_transfer.core.volume import volume_gradient
    v, polys, pts = tube.tube([0.2, 0.2], radius=0.05, ring_vertices=10, rings_per_part=4)
    lay = core.part_layout(polys, pts, "p0")
    rng = np.random.default_rng(5)
    v = v + rng.normal(scale=0.003, size=v.shape)
    G = volume_gradient(lay, v)
    for i, k in [(3, 0), (17, 1), (40, 2), (len(v) - 1, 0)]:
        d = np.zeros_like(v)
        d[i, k] = 1e-6
        fd = (core.part_volumes(lay, v + d) - core.part_volumes(lay, v - d)) / 2e-6
        assert np.allclose(fd, G[:, i, k], atol=1e-9)


def test_rigid_jacobian_and_motion_metric_match_finite_differences():
    from bl_ext.user_default.contact_shape_transfer.core import rigid
    v, polys, pts = tube.tube([0.2, 0.15, 0.1], radius=0.04, ring_vertices=10, rings_per_part=4)
    lay = core.part_layout(polys, pts, "p0")
    c = core.joints(lay, v)
    rng = np.random.default_rng(2)
    idx = rng.choice(len(v), 30)
    u = rng.normal(size=(30, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    J = rigid.point_jacobian_rows(lay, v[idx], lay.label[idx], u, c)
    H = rigid.motion_hessian(lay, v, c)
    for k in range(J.shape[1]):
        d = np.zeros(J.shape[1])
        d[k] = 1e-7
        moved = rigid.apply(lay, v, d[:-3].reshape(-1, 3), d[-3:], c)
        assert np.allclose(np.sum((moved[idx] - v[idx]) * u, axis=1) / 1e-7, J[:, k], atol=1e-5)
    d = rng.normal(size=J.shape[1]) * 1e-6
    moved = rigid.apply(lay, v, d[:-3].reshape(-1, 3), d[-3:], c)
    assert np.isclose(np.sum((moved - v) ** 2), d @ H @ d, rtol=1e-4)


def test_a_push_out_target_is_outside_every_half_space_it_was_pushed_from():
    """The local contact step's target for a vertex pushed out of two parts in turn: the
    nearest point outside both tangent planes (a crease), not the last push alone."""
    from bl_ext.user_default.contact_shape_transfer.core.minimize_fast import _outside_planes
    x = np.array([0.2, 0.3, 0.0])
    a = (np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))    # x >= 1
    b = (np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0]))    # y >= 1
    np.testing.assert_allclose(_outside_planes(x, [a, b]), [1.0, 1.0, 0.0], atol=1e-9)
    # one plane alone: its projection; a point already outside both: itself
    np.testing.assert_allclose(_outside_planes(x, [a]), [1.0, 0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(_outside_planes([2.0, 3.0, 0.5], [a, b]), [2.0, 3.0, 0.5], atol=1e-12)
    # planes at 60 degrees: the corner is on both planes
    c = (np.zeros(3), np.array([np.cos(np.pi / 3), np.sin(np.pi / 3), 0.0]))
    p = _outside_planes([-1.0, -1.0, 0.0], [a, c])
    assert p[0] >= 1.0 - 1e-9 and c[1] @ (p - c[0]) >= -1e-9
    np.testing.assert_allclose(p[:2], [1.0, -np.cos(np.pi / 3) / np.sin(np.pi / 3)], atol=1e-7)
