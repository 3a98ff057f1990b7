# SPDX-License-Identifier: GPL-3.0-or-later
"""Fit Template pre-poses the template onto a Target in another pose from the two rigs'
bone heads (issue #13, docs/topology.md "Pre-pose in the add-on").

The character: the decimated fat female (6,691 vertices, ``tests/data``) skinned into a
T-pose by her own weights, parented to a Mixamo-named armature ('mixamorig:' bones) whose
rest heads are her joints in that pose. The Source: the demo's average male in the A-pose
(MPFB2 default bone names). The same mesh without an armature is fitted as well.
"""

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.core import bone_maps
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import rig_landmarks as rl
from bl_ext.user_default.contact_shape_transfer.core import template_fit as tf
from bl_ext.user_default.contact_shape_transfer.core.mesh import triangulate
from bl_ext.user_default.contact_shape_transfer.operators import fit, fit_store, mesh_io
from test_addon_topology import ngon_object

CHARACTER = "fat_female_decimate"


def t_pose_character():
    """(T-pose vertices, polygons, {MPFB bone name: T-pose head (3,)}) of the fixture."""
    topo = bd.load_topology()
    ch = bd.load_remeshed(CHARACTER)
    body = bd.load_body(ch.body)
    pose = bd.load_pose(ch.body, "t_pose")
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    return bd.skin_remeshed(topo, ch, pose), ch.polygons, dict(zip(topo.bone_names, heads))


def mixamo_rig(name, heads):
    """A Mixamo-named armature: one bone per joint of the Mixamo preset the MPFB rig has,
    its head the mean of the MPFB bones' heads (the five toes -> one), 5 cm tall."""
    mpfb, mixamo = bone_maps.PRESETS["MPFB_DEFAULT"], bone_maps.PRESETS["MIXAMO"]
    armature = bpy.data.armatures.new(name)
    rig = bpy.data.objects.new(name, armature)
    bpy.context.scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    with bpy.context.temp_override(active_object=rig, object=rig, selected_objects=[rig]):
        bpy.ops.object.mode_set(mode='EDIT')
        for joint, names in mixamo.items():
            found = [heads[n] for n in mpfb.get(joint, ()) if n in heads]
            if found:
                head = np.mean(found, axis=0)
                eb = armature.edit_bones.new("mixamorig:" + names[0])
                eb.head, eb.tail = head.tolist(), (head + (0.0, 0.0, 0.05)).tolist()
        bpy.ops.object.mode_set(mode='OBJECT')
    return rig


def build_scene(with_rig):
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    vertices, polygons, heads = t_pose_character()
    character = ngon_object("t_pose_character", vertices, polygons)
    if with_rig:
        rig = mixamo_rig("t_pose_rig", heads)
        character.parent = rig
    settings.target = character
    bpy.context.view_layer.update()
    return settings


def fit_and_measure(settings):
    """Fit Template as a button does; (summary, surface distances measured from the .blend's fit)."""
    before = np.array(mesh_io.rest_vertices(settings.target))
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True) == {'FINISHED'}
    character = settings.target
    obj = fit_store.find_fit_object(bpy.context.scene, character)
    summary = fit_store.fit_summary(obj)
    template = mesh_io._to_world(np.array(obj["cst_fit_template"].to_list(), dtype=np.float64).reshape(-1, 3),
                                 character.matrix_world)
    rest = mesh_io.rest_vertices(character)
    assert np.array_equal(rest, before)
    d = tf.fit_distance(template, triangulate(mesh_io.polygons(settings.source)), rest,
                        triangulate(mesh_io.polygons(character)))
    print(f"{summary['prepose']}: surface {d['mean_mm']:.2f} mm mean both ways "
          f"(p95 {d['p95_template_mm']:.1f} mm), {summary['seconds']:.0f} s; {summary['text']}")
    return summary, d


@pytest.mark.parametrize("with_rig", [True, False], ids=["mixamo_rig", "no_armature"])
def test_fit_template_pre_poses_a_t_pose_target_from_its_armature(with_rig):
    """With the Mixamo rig: 24 joints matched (the MPFB rig's 27 less Neck1 and the hip
    joints Mixamo has not), pre-posed, within the surface bound (1.5 mm). Without an
    armature the fit still runs, without pre-pose, and says so."""
    settings = build_scene(with_rig)
    summary, d = fit_and_measure(settings)
    if with_rig:
        assert summary["prepose"] == "pre-posed from 24 bones of armature 't_pose_rig'"
        assert summary["prepose_bones"] == 24
        assert d["mean_mm"] <= 1.5
        assert d["character_to_template_mm"] <= 1.5 and d["template_to_character_mm"] <= 1.5
    else:
        assert summary["prepose"] == "'t_pose_character' has no armature: fitted without pre-pose"
        assert summary["prepose_bones"] == 0
        assert np.isfinite(d["mean_mm"])
    assert summary["surface_mm"] == pytest.approx(d["mean_mm"], rel=1e-3)


def test_a_rig_with_few_known_bones_is_fitted_without_pre_pose():
    """Landmarks only from bones both rigs name: a rig with three Mixamo bones is refused
    with the counts, before any fit."""
    settings = build_scene(False)
    rig = bpy.data.objects.new("few_bones", bpy.data.armatures.new("few_bones"))
    bpy.context.scene.collection.objects.link(rig)
    bpy.context.view_layer.objects.active = rig
    with bpy.context.temp_override(active_object=rig, object=rig, selected_objects=[rig]):
        bpy.ops.object.mode_set(mode='EDIT')
        for k, n in enumerate(("Hips", "Spine", "Head")):
            eb = rig.data.edit_bones.new("mixamorig:" + n)
            eb.head, eb.tail = (0, 0, 1 + 0.2 * k), (0, 0, 1.1 + 0.2 * k)
        bpy.ops.object.mode_set(mode='OBJECT')
    modifier = settings.target.modifiers.new("Armature", 'ARMATURE')
    modifier.object = rig
    marks, line = fit.rig_landmarks_of(settings.source, settings.target, mesh_io.rest_vertices(settings.source))
    assert marks is None
    assert line == ("armature 'few_bones': 3 of 27 bones matched (no LeftUpLeg, LeftLeg, RightUpLeg): "
                    "fitted without pre-pose")
    assert rl.MIN_LANDMARKS > 3
