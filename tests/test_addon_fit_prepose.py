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
    pre-posed, within the surface bound (1.5 mm). Without an armature the pre-pose comes from
    her shape. Transfer Pose onto the fit then meets issue #13's bounds on her own mesh (with
    the Mixamo rig too: its hand.R lost 5-11 % of its volume before the settle step kept part
    volumes), and the report states the mapped kept share (without a rig it was 94.1 %, an
    expected failure, before session 9)."""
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
        # no armature: her joints estimated from her shape (core.shape_prepose), the Source's
        # rig onto itself (before: fitted as if in the A-pose, 68 mm / 460 mm)
        assert summary["prepose"].startswith("'t_pose_character' has no armature: pre-posed from its shape (arms ")
        assert summary["prepose_from"] == "shape" and summary["prepose_bones"] > 100
        assert d["mean_mm"] <= 1.5
        assert d["character_to_template_mm"] <= 1.5 and d["template_to_character_mm"] <= 1.5
        assert err_mm <= 25.0        # 14.6 mm since the hands are registered (19.9 mm before; docs/topology.md)
    assert summary["surface_mm"] == pytest.approx(d["mean_mm"], rel=1e-3)
    # Transfer Pose onto the T-pose fit: solved in the template's pose, her own mesh driven
    # and judged (issue #13's bounds) whichever way the pre-pose came
    judged = transfer_and_judge(settings)
    # (session 9: every pre-pose met them with small margins, 96.3-97.8 % of 270 mapped pairs,
    # her fingers registered one finger off; since the fit registers each hand onto hers,
    # 99.6 % with all three pre-poses on 5.0.1: docs/topology.md, "Fingers registered finger
    # by finger")
    assert_bounds(judged)
    assert judged["kept"] >= 98.0
    if rig_style == "mixamo":
        changed_rig_needs_a_new_fit(settings)


def changed_rig_needs_a_new_fit(settings):
    """The fit records the armatures its pre-pose came from: a bone of hers moved asks for a
    new fit (the transfer says why), moving her with her rig does not."""
    from bl_ext.user_default.contact_shape_transfer.operators.common import gather_inputs

    rig = settings.target.parent
    rig.location.x += 0.5                                     # she moves with it: still current
    bpy.context.view_layer.update()
    assert fit.FitJob(bpy.context).reused and gather_inputs(settings).fit is not None
    bpy.context.view_layer.objects.active = rig
    with bpy.context.temp_override(active_object=rig, object=rig, selected_objects=[rig]):
        bpy.ops.object.mode_set(mode='EDIT')
        bone = rig.data.edit_bones["mixamorig:LeftForeArm"]
        bone.head.z += 0.05
        bone.tail.z += 0.05
        bpy.ops.object.mode_set(mode='OBJECT')
    assert not fit.FitJob(bpy.context).reused
    with pytest.raises(mesh_io.MeshInputError, match="armature of 't_pose_character' or of the Source changed"):
        gather_inputs(settings)


def transfer_and_judge(settings):
    """Transfer Pose (the hand on the belly) onto the fitted character as a button does; the
    result's bounds on her own mesh (``judge_on_character``) and no face left folded."""
    posed_source(settings)
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    lines = settings.report_lines.split("\n")
    print("\n".join(lines))
    settled = [line for line in lines if line.startswith("Settled on the character's own surface")]
    assert len(settled) == 1 and " left" not in settled[0]
    result = settings.report_result
    key = result.data.shape_keys.key_blocks[mesh_io.frame_key_name(bpy.context.scene.frame_current)]
    shown = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
    key.data.foreach_get("co", shown)
    shown = mesh_io._to_world(shown.reshape(-1, 3).astype(np.float64), result.matrix_world)
    judged = judge_on_character(settings, shown, fit_store.find_fit_object(bpy.context.scene, settings.target))
    # the report states the target's measure (mapped, on her own mesh), then the template's
    contacts = [line for line in lines if line.startswith("Contacts kept: ")]
    assert len(contacts) == 1 and f" on '{settings.target.name}' itself (each pair at the points of its " \
        "surface where the template's vertices sit); " in contacts[0]
    assert float(contacts[0][len("Contacts kept: "):].split(" % of ")[0]) == pytest.approx(judged["kept"], abs=0.051)
    return judged


def test_a_rig_with_few_known_bones_is_not_used_for_the_pre_pose():
    """Landmarks only from bones both rigs name: a rig with three Mixamo bones is refused
    with the counts, before any fit; the pre-pose then comes from her shape."""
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
    # not from the rig: from her shape (the Source's rig onto itself, her joints estimated)
    assert marks is not None and marks.from_shape and marks.source_bones == marks.character_bones
    assert line == ("armature 'few_bones': 3 of 27 bones matched (no LeftUpLeg, LeftLeg, RightUpLeg): "
                    "pre-pose from its shape")
    assert rl.MIN_LANDMARKS > 3


POSE = "hand_on_belly"


def posed_source(settings):
    """A copy of the demo's Source in a contact pose (the hand on the belly): the Posed Source."""
    from bl_ext.user_default.contact_shape_transfer.operators.demo_characters import body_mesh

    topo = bd.load_topology()
    posed = bd.skin(topo, bd.load_body("average_male"), bd.load_pose("average_male", POSE))
    settings.posed_source = body_mesh(f"average_male {POSE}", topo, posed, bpy.context.scene.collection, x=-1.0)
    return settings.posed_source


def judge_on_character(settings, shown, obj):
    """Issue #13's bounds on the character's own mesh ``shown`` (m, 3, world) with the part
    labels carried through the stored fit ``obj``: deepest vertex inside a non-adjacent part
    and below the ground (mm), kept share of the Source's pose-driven contact pairs mapped to
    the points of the character's surface where the template's vertices sit (the mapped
    definition, docs/topology.md), the largest part volume error (%) against her rest."""
    from bl_ext.user_default.contact_shape_transfer import core
    from bl_ext.user_default.contact_shape_transfer.core import binding as bn
    from bl_ext.user_default.contact_shape_transfer.core import metrics
    from bl_ext.user_default.contact_shape_transfer.core.parts import part_layout

    character, source = settings.target, settings.source
    stored = fit_store.load_fit(obj, mesh_io.polygons(source))
    rest, polygons = mesh_io.rest_vertices(character), mesh_io.polygons(character)
    parts = bn.parts_of(stored.binding, stored.part_names)
    layout = part_layout(polygons, parts, settings.root_part)
    pen = metrics.penetration(layout, shown)
    volumes = metrics.Evaluator(rest, polygons, parts, settings.root_part)(shown)["volume_error_max_percent"]
    src_parts = mesh_io.parts_from_vertex_groups(source, [i.name for i in settings.parts if i.use])
    groups = core.detect_contacts(mesh_io.rest_vertices(source), mesh_io.posed_vertices(settings.posed_source),
                                  mesh_io.polygons(source), src_parts, settings.root_part)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    points = bn.surface_points(stored.template_world(character), rest, polygons)
    threshold = core.Settings().threshold(np.ptp(stored.solve_world(character)[:, 2]))
    kept = metrics.contacts(points.evaluate(shown), pairs, threshold)["kept_percent"]
    out = {"depth_mm": pen["max_depth_nonadjacent_mm"], "ground_mm": pen["ground_depth_mm"], "kept": kept,
           "pairs": len(pairs), "volume_percent": volumes}
    print("on the character:", out)
    return out


def assert_bounds(judged):
    assert judged["depth_mm"] <= 2.0 and judged["ground_mm"] <= 2.0
    assert judged["pairs"] > 50 and judged["kept"] >= 95.0
    assert judged["volume_percent"] <= 3.0


def test_batch_fit_pre_poses_and_transfers_onto_the_t_pose_character(tmp_path):
    """``batch.py --fit`` builds the same landmarks when it fits (no stored fit): the log and
    the report's fit say so. The solve runs on the fit in the template's pose (the stored
    ``cst_fit_template_pose``: before, the T-pose fit was refused by the placement's up check
    as tilted 3 degrees from the A-pose Source), the binding made in her T-pose drives her
    own mesh, which meets issue #13's bounds: no vertex deeper than 2 mm inside a
    non-adjacent part or below the ground, >= 95 % of the contacts kept (mapped), part
    volumes within 3 %, no face left folded by the binding."""
    import json

    from test_batch import batch

    settings = build_scene("mpfb")
    posed = posed_source(settings).name
    path = tmp_path / "t_pose.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    out = tmp_path / "fitted.blend"
    run = batch([path, "--source", settings.source.name, "--posed-source", posed,
                 "--target", "t_pose_character", "--frame", "1", "--fit", "--output", out], tmp_path, timeout=900)
    assert "fit: pre-posed from 144 bones of armature 't_pose_rig'" in run.stderr
    assert "fit: fit within 1.5 mm on every part" in run.stderr
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(out.with_suffix(".json").read_text())
    character = report["character"]
    fit_info = character["fit"]
    assert not fit_info["reused"] and fit_info["prepose_bones"] == 144 and fit_info["surface_mm"] <= 1.5
    print({k: v for k, v in character.items() if k != "fit"})
    assert character["max_depth_nonadjacent_mm"] <= 2.0 and character["ground_depth_mm"] <= 2.0
    assert character["volume_error_max_percent"] <= 3.0 and character["folded_faces_left"] == 0
    # judged again from the output .blend: her own mesh in the result's shape key
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    settings = bpy.context.scene.shape_transfer
    settings.posed_source = bpy.data.objects[posed]
    settings.target = bpy.data.objects["t_pose_character"]
    result = bpy.data.objects[report["result_object"]]
    key = result.data.shape_keys.key_blocks[-1]
    shown = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
    key.data.foreach_get("co", shown)
    shown = mesh_io._to_world(shown.reshape(-1, 3).astype(np.float64), result.matrix_world)
    obj = fit_store.find_fit_object(bpy.context.scene, settings.target)
    assert obj is not None and "cst_fit_template_pose" in obj
    assert_bounds(judge_on_character(settings, shown, obj))
    # the solver's Target is the fit in the template's pose: it stands as the A-pose Source does
    from bl_ext.user_default.contact_shape_transfer.core import placement

    stored = fit_store.load_fit(obj, mesh_io.polygons(settings.source))
    fitted = placement.target_alignment(mesh_io.rest_vertices(settings.source), stored.solve_world(settings.target))
    assert fitted.tilt_degrees <= 1.0
