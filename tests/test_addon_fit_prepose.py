# SPDX-License-Identifier: GPL-3.0-or-later
"""Fit Template pre-poses the template onto a Target in another pose from the two rigs'
bone heads (issue #13, docs/topology.md "Pre-pose in the add-on").

The character: the decimated fat female (6,691 vertices, ``tests/data``) skinned into a
T-pose by her own weights, parented to a Mixamo-named armature ('mixamorig:' bones), or
deformed by an MPFB-named one, whose rest heads are her joints in that pose. The Source:
the demo's average male in the A-pose (MPFB2 default bone names). The same mesh without an
armature is fitted as well.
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
from test_addon_mesh_io import armature_object
from test_addon_topology import ngon_object

CHARACTER = "fat_female_decimate"


def t_pose_character():
    """(T-pose vertices, polygons, {MPFB bone name: T-pose head (3,)}, her hm08 mesh in the
    T-pose: the true correspondence) of the fixture."""
    topo = bd.load_topology()
    ch = bd.load_remeshed(CHARACTER)
    body = bd.load_body(ch.body)
    pose = bd.load_pose(ch.body, "t_pose")
    G = bd.bone_transforms(topo.bone_parents, body.bone_heads, pose.rotations, pose.root_translation)[0]
    heads = np.einsum("bij,bj->bi", G[:, :, :3], body.bone_heads) + G[:, :, 3]
    return (bd.skin_remeshed(topo, ch, pose), ch.polygons, dict(zip(topo.bone_names, heads)),
            bd.skin(topo, body, pose))


def t_pose_rig(name, heads, style):
    """An armature in the T-pose, bones 5 cm tall. ``style`` "mixamo": one 'mixamorig:' bone
    per joint of the Mixamo preset the MPFB rig has, its head the mean of the MPFB bones'
    heads (the five toes -> one); "mpfb": MakeHuman's 152 bones under their own names."""
    mpfb, mixamo = bone_maps.PRESETS["MPFB_DEFAULT"], bone_maps.PRESETS["MIXAMO"]
    if style == "mixamo":
        bones = {"mixamorig:" + names[0]: np.mean([heads[n] for n in mpfb[joint] if n in heads], axis=0)
                 for joint, names in mixamo.items() if any(n in heads for n in mpfb.get(joint, ()))}
    else:
        bones = heads
    return armature_object(name, [(bone, None, np.asarray(head).tolist(),
                                   (np.asarray(head) + (0.0, 0.0, 0.05)).tolist())
                                  for bone, head in bones.items()])


def build_scene(rig_style):
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    vertices, polygons, heads, _truth = t_pose_character()
    character = ngon_object("t_pose_character", vertices, polygons)
    if rig_style:
        rig = t_pose_rig("t_pose_rig", heads, rig_style)
        if rig_style == "mpfb":                               # through an Armature modifier
            character.modifiers.new("Armature", 'ARMATURE').object = rig
        else:                                                 # as its parent
            character.parent = rig
    settings.target = character
    bpy.context.view_layer.update()
    return settings


def fit_and_measure(settings):
    """Fit Template as a button does; (summary, surface distances measured from the .blend's
    fit, mean correspondence error in mm against her hm08 mesh in the same pose)."""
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
    err = tf.correspondence_error(template, mesh_io.polygons(settings.source), t_pose_character()[3], rest)
    print(f"{summary['prepose']}: surface {d['mean_mm']:.2f} mm mean both ways "
          f"(p95 {d['p95_template_mm']:.1f} mm), correspondence {err.mean() * 1000:.1f} mm "
          f"(p95 {np.percentile(err, 95) * 1000:.1f}), {summary['seconds']:.0f} s; {summary['text']}")
    return summary, d, err.mean() * 1000.0


@pytest.mark.parametrize("rig_style", ["mixamo", "mpfb", None], ids=["mixamo_rig", "mpfb_rig", "no_armature"])
def test_fit_template_pre_poses_a_t_pose_target_from_its_armature(rig_style):
    """With the Mixamo rig: 24 joints matched (the MPFB rig's 27 less Neck1 and the hip
    joints Mixamo has not); with an MPFB rig also every other bone of the same name (144
    of MakeHuman's 152: the five toe bones of a foot are one joint);
    pre-posed, within the surface bound (1.5 mm). Without an armature the fit still runs,
    without pre-pose, and says so."""
    settings = build_scene(rig_style)
    summary, d, err_mm = fit_and_measure(settings)
    if rig_style:
        count = summary["prepose_bones"]
        assert count == 24 if rig_style == "mixamo" else count > 100
        assert summary["prepose"] == f"pre-posed from {count} bones of armature 't_pose_rig'"
        assert d["mean_mm"] <= 1.5
        assert d["character_to_template_mm"] <= 1.5 and d["template_to_character_mm"] <= 1.5
        assert err_mm <= 20.0        # the core's all-bone pre-pose: 15.6 mm (docs/topology.md)
    else:
        assert summary["prepose"] == "'t_pose_character' has no armature: fitted without pre-pose"
        assert summary["prepose_bones"] == 0
        assert np.isfinite(d["mean_mm"])
    assert summary["surface_mm"] == pytest.approx(d["mean_mm"], rel=1e-3)


def test_a_rig_with_few_known_bones_is_fitted_without_pre_pose():
    """Landmarks only from bones both rigs name: a rig with three Mixamo bones is refused
    with the counts, before any fit."""
    settings = build_scene(None)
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


def test_batch_fit_pre_poses_from_the_targets_armature(tmp_path):
    """``batch.py --fit`` builds the same landmarks when it fits (no stored fit): the log and
    the report's fit say so. The transfer onto the T-pose fit is then refused by the
    placement's up check (the fit in the T-pose read as tilted 3 degrees from the A-pose
    Source): a known limitation (docs/topology.md), marked xfail here, not hidden."""
    import json

    from test_batch import batch

    settings = build_scene("mixamo")
    path = tmp_path / "t_pose.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    out = tmp_path / "fitted.blend"
    run = batch([path, "--source", settings.source.name, "--posed-source", settings.posed_source.name,
                 "--target", "t_pose_character", "--frame", "1", "--max-iterations", "3", "--fit",
                 "--output", out], tmp_path)
    assert "fit: pre-posed from 24 bones of armature 't_pose_rig'" in run.stderr
    assert "fit: fit within 1.5 mm on every part" in run.stderr
    if run.returncode == 1 and "is tilted" in run.stderr and "Traceback" not in run.stderr:
        pytest.xfail("the transfer onto a fit in another pose than the Source's is refused by the up check")
    assert run.returncode == 0, run.stderr[-2000:]
    fit_info = json.loads(out.with_suffix(".json").read_text())["character"]["fit"]
    assert not fit_info["reused"] and fit_info["prepose_bones"] == 24 and fit_info["surface_mm"] <= 1.5
