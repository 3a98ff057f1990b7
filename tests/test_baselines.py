# SPDX-License-Identifier: GPL-3.0-or-later
"""Peer baselines on hand-made meshes whose answers are known."""

import importlib

import bpy
import numpy as np
import pytest

from conftest import PACKAGE

baselines = importlib.import_module(PACKAGE + ".bench.baselines")
surface_deform = importlib.import_module(PACKAGE + ".bench.surface_deform")


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _sphere():
    """A closed UV sphere from Blender: (vertices, polygons, triangles)."""
    bpy.ops.mesh.primitive_uv_sphere_add(segments=24, ring_count=12, radius=0.5)
    ob = bpy.context.object
    mesh = ob.data
    v = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", v)
    polygons = [tuple(p.vertices) for p in mesh.polygons]
    bpy.data.objects.remove(ob)
    tris = np.array([(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)])
    return v.reshape(-1, 3), polygons, tris


def _shapes(v):
    """A 'source' and a differently proportioned 'target' standing above z = 0."""
    source = v * [0.3, 0.25, 0.9] + [0, 0, 0.9]
    target = v * [0.5, 0.4, 0.7] + [0.1, -0.2, 0.7]
    return source, target


def test_copy_returns_an_independent_copy():
    posed = np.arange(12.0).reshape(4, 3)
    out = baselines.copy_pose(posed)
    assert np.array_equal(out, posed)
    out[0, 0] = 99.0
    assert posed[0, 0] == 0.0


def test_deformation_transfer_of_a_rigid_rotation_rotates_the_target():
    v, _, tris = _sphere()
    source, target = _shapes(v)
    r = _rotation([0.3, -0.5, 0.8], 1.1)
    posed = source @ r.T + [0.4, 0.1, 0.0]
    dt = baselines.DeformationTransfer(target, tris)
    out = dt.transfer(source, posed)
    expected = target @ r.T
    # Translation is placed by the anchor rule (tested below); compare shapes.
    expected += out.mean(axis=0) - expected.mean(axis=0)
    assert np.abs(out - expected).max() < 1e-9


def test_deformation_transfer_rest_pose_gives_the_target_rest():
    v, _, tris = _sphere()
    source, target = _shapes(v)
    dt = baselines.DeformationTransfer(target, tris)
    assert np.abs(dt.transfer(source, source) - target).max() < 1e-9


def test_deformation_transfer_places_the_anchor_like_the_source():
    v, _, tris = _sphere()
    source, target = _shapes(v)
    anchor = np.flatnonzero(v[:, 2] < 0)  # the lower half
    shift = np.array([0.5, 0.0, 0.2])
    dt = baselines.DeformationTransfer(target, tris)
    out = dt.transfer(source, source + shift, anchor=anchor, ground=0.0)
    h_source = source[anchor, 2].mean()
    h_target = target[anchor, 2].mean()
    expected = target + [0.5, 0.0, 0.2 * h_target / h_source]
    assert np.abs(out - expected).max() < 1e-9


def test_deformation_transfer_bends_the_target_like_the_source():
    # Non-rigid: a bend of the source is transferred, so the target must
    # differ from its rest shape by more than a rigid motion.
    v, _, tris = _sphere()
    source, target = _shapes(v)
    posed = source.copy()
    upper = source[:, 2] > 0.9
    posed[upper] = (source[upper] - [0, 0, 0.9]) @ _rotation([1, 0, 0], 0.4).T + [0, 0, 0.9]
    out = baselines.DeformationTransfer(target, tris).transfer(source, posed)
    top = np.argmax(target[:, 2])
    # The bend about +X moves the top towards -Y: the target's top follows.
    assert out[top, 1] - out[:, 1].mean() < target[top, 1] - target[:, 1].mean() - 0.05


def test_deformation_transfer_rejects_mismatched_sources():
    v, _, tris = _sphere()
    source, target = _shapes(v)
    dt = baselines.DeformationTransfer(target, tris)
    with pytest.raises(ValueError, match=str(len(v))):
        dt.transfer(source[:-1], source[:-1])


def test_surface_deform_follows_a_rigid_motion_of_the_source():
    v, polygons, _ = _sphere()
    source, target = _shapes(v)
    rig = surface_deform.SurfaceDeform(source, target, polygons)
    try:
        assert rig.modifier.is_bound
        assert np.abs(rig.transfer(source) - target).max() < 1e-4
        r = _rotation([0.0, 1.0, 0.2], 0.7)
        moved = rig.transfer(source @ r.T + [0.3, 0.0, 0.1])
        assert np.abs(moved - (target @ r.T + [0.3, 0.0, 0.1])).max() < 1e-4
    finally:
        rig.close()
    assert not [ob for ob in bpy.data.objects if ob.name.startswith("csx_sd_")]


def test_surface_deform_refusal_is_reported_and_cleaned_up():
    # Three faces on one edge: Blender refuses to bind ("edges with more than two polygons").
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], dtype=float)
    polygons = [(0, 1, 2), (1, 0, 3), (0, 1, 4)]
    with pytest.raises(surface_deform.SurfaceDeformRefused, match="5 target vertices"):
        surface_deform.SurfaceDeform(v, v + [0.0, 0.0, 0.1], polygons)
    assert not [ob for ob in bpy.data.objects if ob.name.startswith("csx_sd_")]
