# SPDX-License-Identifier: GPL-3.0-or-later
"""The solver's hot geometry (vertex normals, vertex areas, local frames, part volumes) on
a real body mesh equals a straightforward row-wise implementation written here, bit for
bit: the fast forms (one coordinate at a time, corner sums by a kept incidence matrix, the
last answer kept) must not change a single result of a solve (issue 16)."""

import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.core import body_data, mesh, parts, volume


def _reference_normals(v, tris):
    """Area-weighted vertex normals and vertex areas, row-wise: np.cross, one np.add.at per
    triangle corner (each in triangle order), the three corners' sums added in order."""
    T = v[tris]
    fn = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    sums, areas = [], []
    w = 0.5 * np.sqrt(np.einsum("ij,ij->i", fn, fn))
    for j in range(3):
        s = np.zeros((len(v), 3))
        np.add.at(s, tris[:, j], fn)
        sums.append(s)
        a = np.zeros(len(v))
        np.add.at(a, tris[:, j], w)
        areas.append(a)
    acc = (sums[0] + sums[1]) + sums[2]
    ln = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.where(ln > 0, ln, 1.0), ((areas[0] + areas[1]) + areas[2]) / 3.0


def _reference_frames(v, normals, anchors):
    d = v[np.where(anchors >= 0, anchors, np.arange(len(v)))] - v
    f2 = d - np.sum(d * normals, axis=1, keepdims=True) * normals
    ln = np.linalg.norm(f2, axis=1)
    assert ln.min() > 1e-12   # no fallback tangents on a body mesh
    f2 = f2 / ln[:, None]
    return np.stack([normals, f2, np.cross(normals, f2)], axis=1)


@pytest.fixture(scope="module")
def body():
    topo = body_data.load_topology()
    rest = body_data.load_body("fat_male").rest
    # a second configuration: turned, moved and roughened (no symmetry left to hide behind)
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rough = rest @ R.T + [0.3, -1.2, 0.05] + np.random.default_rng(16).normal(scale=2e-3, size=rest.shape)
    return topo, mesh.triangulate(topo.polygons), (rest, rough)


def test_vertex_normals_and_areas_equal_the_row_wise_form(body):
    topo, tris, configs = body
    for v in configs:
        ref_n, ref_a = _reference_normals(v, tris)
        n, a = mesh.vertex_normals(v, tris, return_area=True)
        assert np.array_equal(n, ref_n)
        assert np.array_equal(a, ref_a)
        assert np.array_equal(mesh.vertex_normals(v, tris), ref_n)
        assert np.array_equal(mesh.face_normals(v, tris, normalize=False),
                              np.cross(v[tris[:, 1]] - v[tris[:, 0]], v[tris[:, 2]] - v[tris[:, 0]]))
        # and they are what the names say: unit, outward on average, areas summing to the surface's
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        assert np.isclose(a.sum(), 0.5 * np.linalg.norm(mesh.face_normals(v, tris, normalize=False), axis=1).sum())


def test_local_frames_equal_the_row_wise_form(body):
    topo, tris, configs = body
    anchors = mesh.frame_anchors(len(configs[0]), topo.polygons)
    for v in configs:
        ref_n, _ = _reference_normals(v, tris)
        ref = _reference_frames(v, ref_n, anchors)
        assert np.array_equal(mesh.local_frames(v, tris, anchors), ref)
        assert np.array_equal(mesh.local_frames(v, tris, anchors, normals=ref_n), ref)
        assert np.allclose(np.einsum("nij,nkj->nik", ref, ref), np.eye(3))


def test_kept_answers_follow_the_vertices_not_the_array(body):
    topo, tris, (rest, rough) = body
    v = rest.copy()
    first = mesh.vertex_normals(v, tris)
    first[:] = 0.0                       # a caller scribbling on its answer
    again = mesh.vertex_normals(v, tris)
    assert np.array_equal(again, _reference_normals(rest, tris)[0])
    v[:] = rough                         # the same array, changed in place
    assert np.array_equal(mesh.vertex_normals(v, tris), _reference_normals(rough, tris)[0])
    # another triangle list of the same vertex count (reversed orientation) is not confused with it
    flipped = mesh.vertex_normals(v, tris[:, ::-1].copy())
    assert np.allclose(flipped, -_reference_normals(rough, tris)[0], rtol=0.0, atol=1e-12)
    assert np.array_equal(mesh.vertex_normals(v, tris), _reference_normals(rough, tris)[0])

    layout = parts.part_layout(topo.polygons, topo.parts, topo.root)
    w = rest.copy()
    vol = volume.part_volumes(layout, w)
    aug, ctris, part = parts.closing_triangles(layout, rest)
    T = (aug - rest.mean(axis=0))[ctris]
    ref = np.bincount(part, weights=np.einsum("ij,ij->i", T[:, 0], np.cross(T[:, 1], T[:, 2])) / 6.0,
                      minlength=layout.n_parts)
    assert np.allclose(vol, ref, rtol=1e-14, atol=0.0)
    vol[:] = 0.0
    assert np.array_equal(volume.part_volumes(layout, w), volume.part_volumes(layout, rest.copy()))
    w *= 1.1                             # every volume grows by 1.1^3
    assert np.allclose(volume.part_volumes(layout, w), 1.331 * ref, rtol=1e-12)
