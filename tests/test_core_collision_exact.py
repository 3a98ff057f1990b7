# SPDX-License-Identifier: GPL-3.0-or-later
"""The inside queries' cheaper bookkeeping gives the same bits as what it replaced
(issue #16, docs/mocap.md "Session 13"): the exact nearest points of all parts' penetrating
points in one pass."""

import importlib

import numpy as np

from conftest import PACKAGE

bd = importlib.import_module(PACKAGE + ".core.body_data")
collision = importlib.import_module(PACKAGE + ".core.collision")
mesh = importlib.import_module(PACKAGE + ".core.mesh")
parts_mod = importlib.import_module(PACKAGE + ".core.parts")


def _posed_model():
    topo, body = bd.load_topology(), bd.load_body("fat_female")
    layout = parts_mod.part_layout(topo.polygons, topo.parts, topo.root)
    model = collision.CollisionModel(layout)
    model.ignore_rest_overlaps(body.rest)
    posed = bd.skin(topo, body, bd.load_pose(body.name, "sitting"))
    model.set_ray_frame(posed)
    return layout, model, posed


def test_nearest_points_of_all_parts_at_once_equal_each_part_alone():
    """The float64 nearest points around the tree's faces, for the penetrating points of
    several parts in one call, are bit for bit those of one call per part, and each is the
    nearest of its face's ring by a plain per-point search."""
    layout, model, posed = _posed_model()
    pen = model.penetrations(posed)
    assert len(np.unique(pen.part)) >= 3                   # the case has several parts
    snap = model._last
    SV = snap["SV"]
    rng = np.random.default_rng(11)
    # points around each part's surface, with faces of that part (any face: the ring search
    # starts there)
    pts, faces, parts = [], [], []
    for q in np.unique(pen.part).tolist():
        nt = len(model._surf_tris[q])
        k = 40
        f = rng.integers(0, nt, k)
        corners = SV[model._all_tris[model._tri_starts[q] + f]]
        pts.append(corners.mean(axis=1) + rng.normal(0.0, 3e-3, (k, 3)))
        faces.append(model._tri_starts[q] + f)
        parts.append(np.full(k, q))
    P, F, Q = np.concatenate(pts), np.concatenate(faces), np.concatenate(parts)
    near, dist = model._nearest64(SV, P, F)
    indptr, indices = model._all_ring
    for q in np.unique(Q).tolist():
        m = Q == q
        n1, d1 = model._nearest64(SV, P[m], F[m])
        assert np.array_equal(n1, near[m]) and np.array_equal(d1, dist[m])
    for i in range(0, len(P), 17):
        ring = indices[indptr[F[i]]:indptr[F[i] + 1]]
        t = model._all_tris[ring]
        cand = mesh.closest_points_on_triangles(np.repeat(P[i:i + 1], len(t), axis=0), SV[t[:, 0]], SV[t[:, 1]],
                                                SV[t[:, 2]])
        d = np.linalg.norm(P[i] - cand, axis=1)
        assert dist[i] == d.min() and np.array_equal(near[i], cand[np.argmin(d)])
