# SPDX-License-Identifier: GPL-3.0-or-later
"""A Source AND a Target both of other topologies through the operators and the batch (issue
#13, item 5; docs/topology.md "A Source and a Target both of other topologies"): Add Template
Body (the shipped average body, rigged, the parts as vertex groups) is the Template, Fit
Template › Source fits it onto the Source, Fit Template › Target onto the Target; Transfer
Pose solves template -> template and drives the Target's own mesh, judged there by the #13
bounds; save and reopen keeps both fits; the batch does the same with --fit --fit-source.

The Source is the demo's average male through Subdivision level 1 (53,514 vertices, rigged
by the demo's armature), the Posed Source the same subdivision of its hand-on-belly pose,
the Target the fat female through Decimate (6,691 vertices, ``tests/data``) with a UV map,
two materials and a Subdivision modifier. The fits are made once per module.
"""

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import binding as bn
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import metrics
from bl_ext.user_default.contact_shape_transfer.core.parts import part_layout
from bl_ext.user_default.contact_shape_transfer.operators import fit_store, mesh_io, source_topology
from bl_ext.user_default.contact_shape_transfer.operators.demo_characters import body_mesh
from test_addon_source_topology import subdivided
from test_addon_topology import dress, mesh_state, ngon_object, same_state

POSE = "hand_on_belly"
SOURCE = "remeshed_source"
POSED = "remeshed_source hand_on_belly"
TARGET = "remeshed_target"
CHARACTER = "fat_female_decimate"


def build_scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    topology = bd.load_topology()
    average = bd.load_body("average_male")
    posed = body_mesh(f"average_male {POSE}", topology, bd.skin(topology, average, bd.load_pose("average_male", POSE)),
                      bpy.context.scene.collection)
    source = subdivided(settings.source, SOURCE, rig=bpy.data.objects["average_male_rig"])
    subdivided(posed, POSED)
    remeshed = bd.load_remeshed(CHARACTER)
    target = ngon_object(TARGET, remeshed.vertices, remeshed.polygons, location=(3.0, 0.5, 0.0))
    dress(target)
    settings.source, settings.posed_source, settings.target = source, bpy.data.objects[POSED], target
    bpy.context.view_layer.update()
    return settings


def states(settings):
    return {role: mesh_state(getattr(settings, role)) for role in ("source", "posed_source", "target")}


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """The panel and the refusal before the fits, Add Template Body, both fits as buttons do;
    (the .blend saved after them, the states before, what was shown before)."""
    settings = build_scene()
    before = states(settings)
    seen = {}
    assert bpy.ops.shape_transfer.add_template_body() == {'FINISHED'}
    template = settings.template
    assert template is not None and template.name == source_topology.TEMPLATE_NAME
    assert source_topology.template_of(settings) == template
    from bl_ext.user_default.contact_shape_transfer.operators.common import input_problems

    seen["problems"] = input_problems(settings)
    try:
        bpy.ops.shape_transfer.transfer_pose()
    except RuntimeError as error:
        seen["refusal"] = str(error)
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True, role='SOURCE') == {'FINISHED'}
    seen["after_source"] = input_problems(settings)
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True, role='TARGET') == {'FINISHED'}
    path = tmp_path_factory.mktemp("both_topology") / "fitted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    return str(path), before, seen


def open_file(path):
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    return bpy.context.scene.shape_transfer


def test_without_the_fits_the_panel_asks_for_both_and_the_transfer_refuses(fitted, capfd):
    from test_addon_panels import _has, _shown

    _path, _before, seen = fitted
    want = (f"Source '{SOURCE}' (53514 vertices) and Target '{TARGET}' (6691) both have other topologies than "
            f"the Template '{source_topology.TEMPLATE_NAME}' (13380): press Fit Template › Source and "
            "Fit Template › Target")
    assert len(seen["problems"]) == 1 and seen["problems"][0].startswith(want)
    assert want in seen.get("refusal", "")
    assert len(seen["after_source"]) == 1 and "press Fit Template › Target to fit" in seen["after_source"][0]
    # a fresh scene with the Template picked and no fit: the panel's box offers both fits
    settings = build_scene()
    assert bpy.ops.shape_transfer.add_template_body() == {'FINISHED'}
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, "Source and Target both have other topologies: 53514 and 6691 vertices")
    assert _has(main, f"Source '{SOURCE}': not fitted yet") and _has(main, f"Target '{TARGET}': not fitted yet")
    assert _has(main, "bpy.ops.shape_transfer.fit_template(role='SOURCE')")
    assert settings.template.vertex_groups.get("hips") is not None


def test_both_fits_are_stored_and_reused_after_reopening(fitted, capfd):
    from test_addon_panels import _has, _shown

    path, before, _seen = fitted
    settings = open_file(path)
    for role, state in before.items():
        assert same_state(state, mesh_state(getattr(settings, role))), role
    template = settings.template
    sobj, tobj = source_topology.fit_object(settings), fit_store.find_fit_object(bpy.context.scene, settings.target)
    assert sobj is not None and tobj is not None and sobj.parent == settings.source and tobj.parent == settings.target
    assert len(sobj.data.vertices) == len(tobj.data.vertices) == len(template.data.vertices) == 13380
    for name, obj in (("source", sobj), ("target", tobj)):
        summary = fit_store.fit_summary(obj)
        with capfd.disabled():
            print(f"{name} fit: {summary['text']}; surface {summary['surface_mm']:.2f} mm; "
                  f"{summary.get('prepose', '')}; {summary['seconds']:.1f} s (CPU {summary['cpu_seconds']:.1f} s)")
        assert summary["surface_mm"] <= 1.5
    # the Source's fit is pre-posed from the Template's and the Source's armatures (both MakeHuman's)
    assert fit_store.fit_summary(sobj)["prepose_from"] == "armature"
    # the subdivision's true correspondence: template vertex i belongs at Source vertex i
    sfit = source_topology.load(sobj, settings.source)
    error = np.linalg.norm(sfit.template_world() - mesh_io.rest_vertices(settings.source)[:13380], axis=1) * 1000
    with capfd.disabled():
        print(f"source correspondence error: mean {error.mean():.1f} mm, p95 {np.percentile(error, 95):.1f} mm")
    assert error.mean() <= 15.0
    # reused, not fitted again (the fingerprints match after reopening)
    assert source_topology.SourceFitJob(bpy.context).reused
    assert source_topology.TemplateTargetFitJob(bpy.context).reused
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, "Source fit: fit within") and _has(main, "Target fit: fit within")
    assert _has(main, "Fit Source Again") and _has(main, "Fit Target Again")
    assert bpy.ops.shape_transfer.check_inputs() == {'FINISHED'}


def judge(settings, shown):
    """Issue #13's bounds on the Target's own mesh ``shown`` (m, 3, world), its parts carried
    through its fit: deepest vertex inside a non-adjacent part and below the ground (mm), the
    kept share of the Source's pose-driven pairs (detected on the driven template) mapped to
    the points of the Target's surface where the Target fit's vertices sit, the largest part
    volume error (%) against its rest."""
    source, target, template = settings.source, settings.target, settings.template
    polygons_t = mesh_io.polygons(template)
    sfit = source_topology.load(source_topology.fit_object(settings), source)
    tfit = fit_store.load_fit(fit_store.find_fit_object(bpy.context.scene, target), polygons_t)
    rest, polygons = mesh_io.rest_vertices(target), mesh_io.polygons(target)
    parts = bn.parts_of(tfit.binding, tfit.part_names)
    pen = metrics.penetration(part_layout(polygons, parts, settings.root_part), shown)
    volumes = metrics.Evaluator(rest, polygons, parts, settings.root_part)(shown)["volume_error_max_percent"]
    t_parts = mesh_io.parts_from_vertex_groups(template, [i.name for i in settings.parts if i.use])
    groups = core.detect_contacts(sfit.solve_world(), sfit.drive(mesh_io.posed_vertices(settings.posed_source)),
                                  polygons_t, t_parts, settings.root_part)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    points = bn.surface_points(tfit.template_world(target), rest, polygons)
    threshold = core.Settings().threshold(np.ptp(tfit.solve_world(target)[:, 2]))
    kept = metrics.contacts(points.evaluate(shown), pairs, threshold)["kept_percent"]
    out = {"depth_mm": pen["max_depth_nonadjacent_mm"], "ground_mm": pen["ground_depth_mm"], "kept": kept,
           "pairs": len(pairs), "volume_percent": volumes}
    print("on the Target's own mesh:", out)
    return out


def assert_bounds(judged):
    assert judged["depth_mm"] <= 2.0 and judged["ground_mm"] <= 2.0
    assert judged["pairs"] > 50 and judged["kept"] >= 95.0
    assert judged["volume_percent"] <= 3.0


def _result(settings):
    obj = settings.report_result
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.shape_keys.key_blocks[mesh_io.frame_key_name(bpy.context.scene.frame_current)].data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def test_transfer_pose_drives_the_targets_own_mesh_within_the_bounds(fitted):
    path, before, _seen = fitted
    settings = open_file(path)
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    result = settings.report_result
    lines = settings.report_lines.split("\n")
    print("\n".join(lines))
    assert len(result.data.vertices) == 6691 and result.data.uv_layers.get("UVMap") is not None
    assert [m.name for m in result.data.materials] == ["skin", "cloth"]
    assert any(line.startswith(f"Source: 53514 vertices of '{SOURCE}' carried through its template fit")
               for line in lines)
    assert any(line.startswith(f"Character: 6691 vertices of '{TARGET}' driven through its template fit")
               for line in lines)
    for role, state in before.items():
        assert same_state(state, mesh_state(getattr(settings, role))), role
    assert_bounds(judge(settings, _result(settings)))


def test_batch_fit_and_fit_source_with_the_template(fitted, tmp_path):
    import json

    from test_batch import batch

    path = fitted[0]
    common = ["--source", SOURCE, "--posed-source", POSED, "--target", TARGET, "--frame", "1"]
    run = batch([path, *common, "--fit", "--template", "nobody", "--output", tmp_path / "x.blend"], tmp_path)
    assert run.returncode == 2 and "--template is for a source and a target both of other topologies" in run.stderr
    run = batch([path, *common, "--fit", "--fit-source", "--template", "nobody", "--output", tmp_path / "x.blend"],
                tmp_path)
    assert run.returncode == 1 and "--template: no mesh object named 'nobody'" in run.stderr
    run = batch([path, *common, "--fit", "--fit-source", "--template", "fat_male", "--target", "child",
                 "--output", tmp_path / "x.blend"], tmp_path)
    assert run.returncode == 1 and "target 'child' has the template 'fat_male''s 13380 vertices" in run.stderr
    out = tmp_path / "both.blend"
    run = batch([path, *common, "--fit", "--fit-source", "--output", out], tmp_path)   # the scene's Template
    assert run.returncode == 0, run.stderr[-3000:]
    assert f"template fit of source '{SOURCE}': reused" in run.stderr
    assert f"template fit of '{TARGET}': reused" in run.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["template"] == {"object": source_topology.TEMPLATE_NAME, "vertices": 13380}
    assert report["source_fit"]["reused"] and report["character"]["fit"]["reused"]
    character = report["character"]
    print("batch, on the Target's own mesh:", {k: character[k] for k in (
        "max_depth_nonadjacent_mm", "ground_depth_mm", "volume_error_max_percent", "folded_faces_left")})
    assert character["vertices"] == 6691 and character["max_depth_nonadjacent_mm"] <= 2.0
    assert character["ground_depth_mm"] <= 2.0 and character["volume_error_max_percent"] <= 3.0
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    result = bpy.data.objects[report["result_object"]]
    assert len(result.data.vertices) == 6691
    assert_bounds(judge(bpy.context.scene.shape_transfer, _batch_result(result)))


def _batch_result(obj):
    """The batch's result: its one frame's shape key (local; the metrics do not depend on
    where the result stands beside the Target)."""
    keys = obj.data.shape_keys.key_blocks
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    keys[-1].data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)
