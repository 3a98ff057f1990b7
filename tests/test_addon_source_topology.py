# SPDX-License-Identifier: GPL-3.0-or-later
"""A Source of another topology through the operators and the batch (issue #13, item 5;
docs/topology.md "A Source of another topology in Blender"): Fit Template › Source (the
Target's mesh fitted onto the Source, stored, reused, one undo step), Transfer Pose and
Bake Animation driving the fitted template with the Posed Source, the result judged by the
#13 bounds and against the same transfer from the original-topology source.

The Source is the demo's average male through Blender's Subdivision modifier (Catmull-Clark
level 1, 53,514 vertices: vertex i < 13,380 is the hm08 vertex i, smoothed, which gives the
true correspondence), animated by the demo's rig through its subdivided skin weights; the
Posed Source the same subdivision of the hand-on-belly pose (a shape); the Target (the
template) the demo's fat male. The fit is made once per module.
"""

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import metrics
from bl_ext.user_default.contact_shape_transfer.operators import fit_store, mesh_io, source_topology
from bl_ext.user_default.contact_shape_transfer.operators.demo_characters import body_mesh
from test_addon_demo import scene_census
from test_addon_topology import mesh_state, same_state

POSE = "hand_on_belly"
SOURCE = "remeshed_source"
POSED = "remeshed_source hand_on_belly"
TARGET = "fat_male"


def subdivided(obj, name, rig=None):
    """A new object of ``obj``'s mesh through a Subdivision modifier (level 1), applied: the
    vertex groups (parts and skin weights) interpolated by Blender. ``rig``: an Armature
    modifier onto it (the Source animated by its own armature)."""
    modifier = obj.modifiers.new("remesh", 'SUBSURF')
    modifier.levels = 1
    moved = [m for m in obj.modifiers if m.type == 'ARMATURE']
    for m in moved:
        m.show_viewport = False
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = bpy.data.meshes.new_from_object(obj.evaluated_get(depsgraph), preserve_all_data_layers=True,
                                           depsgraph=depsgraph)
    obj.modifiers.remove(modifier)
    for m in moved:
        m.show_viewport = True
    mesh.name = name
    out = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(out)
    if rig is not None:
        out.modifiers.new("Armature", 'ARMATURE').object = rig
    return out


def build_scene():
    """The demo (average male walking, fat male, child), a posed copy of the average male,
    the subdivided Source (rigged) and its subdivided hand-on-belly pose."""
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    topology = bd.load_topology()
    average = bd.load_body("average_male")
    posed = body_mesh(f"average_male {POSE}", topology, bd.skin(topology, average, bd.load_pose("average_male", POSE)),
                      bpy.context.scene.collection)
    source = subdivided(settings.source, SOURCE, rig=bpy.data.objects["average_male_rig"])
    subdivided(posed, POSED)
    settings.source, settings.posed_source = source, bpy.data.objects[POSED]
    settings.target = bpy.data.objects[TARGET]
    bpy.context.view_layer.update()
    return settings


def states(settings):
    return {role: mesh_state(getattr(settings, role)) for role in ("source", "posed_source", "target")}


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """Fit Template › Source once, called as a button does (an undo step): (the .blend saved
    right after it, the states before it, what undo and redo showed)."""
    settings = build_scene()
    before = states(settings)
    bpy.ops.ed.undo_push(message="scene built")
    census = scene_census()
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True, role='SOURCE') == {'FINISHED'}
    path = tmp_path_factory.mktemp("source_topology") / "fitted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    undo = {"fitted": scene_census(), "before": census}
    assert bpy.ops.ed.undo() == {'FINISHED'}
    undo["undone"] = scene_census()
    undo["undone_fit"] = source_topology.fit_object(bpy.context.scene.shape_transfer)
    assert bpy.ops.ed.redo() == {'FINISHED'}
    obj = source_topology.fit_object(bpy.context.scene.shape_transfer)
    undo["redone"] = scene_census()
    undo["redone_fit"] = None if obj is None else obj.name
    return str(path), before, undo


def open_file(path):
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    return bpy.context.scene.shape_transfer


def test_subdivided_source_keeps_the_parts_and_follows_its_rig():
    settings = build_scene()
    source = settings.source
    assert len(source.data.vertices) == 53514 and {i.name for i in settings.parts} <= set(
        g.name for g in source.vertex_groups)
    bpy.context.scene.frame_set(5)
    assert np.abs(mesh_io.posed_vertices(source) - mesh_io.rest_vertices(source)).max() > 0.01


def test_without_a_fit_the_panel_offers_the_source_fit_and_the_transfer_refuses(capfd):
    from test_addon_panels import _has, _shown

    settings = build_scene()
    from bl_ext.user_default.contact_shape_transfer.operators.common import input_problems

    problems = input_problems(settings)
    assert len(problems) == 1 and "Fit Template › Source" in problems[0] and f"Source '{SOURCE}' has 53514" in problems[0]
    with pytest.raises(RuntimeError, match="press Fit Template"):
        bpy.ops.shape_transfer.transfer_pose()
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, "Or the Source has another topology (53514 vertices):")
    assert _has(main, "bpy.ops.shape_transfer.fit_template(role='SOURCE')")


def test_the_source_fit_is_stored_on_its_own_object_and_changes_nothing_of_the_user(fitted):
    path, before, undo = fitted
    settings = open_file(path)
    for role, state in before.items():
        assert same_state(state, mesh_state(getattr(settings, role))), role
    obj = source_topology.fit_object(settings)
    assert obj is not None and obj.parent == settings.source and obj.hide_viewport
    assert obj.get(fit_store.ROLE_PROPERTY) == 'SOURCE' and obj.name == f"{SOURCE} source template fit"
    assert fit_store.find_fit_object(bpy.context.scene, settings.source) is None   # not a Target's fit
    assert len(obj.data.vertices) == len(settings.target.data.vertices)
    summary = fit_store.fit_summary(obj)
    print("source fit:", summary["text"], f"surface {summary['surface_mm']:.2f} mm,",
          f"{summary['seconds']:.1f} s (CPU {summary['cpu_seconds']:.1f} s)")
    assert summary["surface_mm"] <= 1.5 and summary["rest_drive_mm"] < 1e-6
    # the true correspondence of the subdivision: template vertex i belongs at Source vertex i
    fit = source_topology.load(obj, settings.source)
    error = np.linalg.norm(fit.template_world() - mesh_io.rest_vertices(settings.source)[:13380], axis=1) * 1000
    print(f"correspondence error: mean {error.mean():.1f} mm, p95 {np.percentile(error, 95):.1f} mm")
    assert error.mean() <= 15.0
    assert bpy.ops.shape_transfer.show_fit_error(role='SOURCE') == {'FINISHED'} and not obj.hide_viewport
    assert bpy.ops.shape_transfer.show_fit_error(role='SOURCE', show=False) == {'FINISHED'} and obj.hide_viewport
    # one undo step
    assert undo["fitted"] != undo["before"] and undo["undone"] == undo["before"] and undo["undone_fit"] is None
    assert undo["redone"] == undo["fitted"] and undo["redone_fit"] == obj.name


def test_the_fit_is_reused_and_a_changed_source_needs_a_new_one(fitted):
    settings = open_file(fitted[0])
    obj = source_topology.fit_object(settings)
    stored = (obj.name, obj["cst_fit"], obj["cst_fit_report"], obj["cst_fit_template"].to_list())
    assert source_topology.SourceFitJob(bpy.context).reused
    assert bpy.ops.shape_transfer.fit_template(role='SOURCE') == {'FINISHED'}
    obj = source_topology.fit_object(settings)
    assert (obj.name, obj["cst_fit"], obj["cst_fit_report"], obj["cst_fit_template"].to_list()) == stored
    # another body of the template's topology as Target keeps the fit (its faces and parts are the key)
    settings.target = bpy.data.objects["child"]
    assert source_topology.SourceFitJob(bpy.context).reused
    # a Posed Source of another topology than the Source's is refused, naming both and the counts
    settings.posed_source = bpy.data.objects["average_male"]
    with pytest.raises(RuntimeError, match=f"vertex counts differ: Source '{SOURCE}' has 53514, "
                                           "Posed Source 'average_male' has 13380"):
        bpy.ops.shape_transfer.transfer_pose()
    settings.posed_source = bpy.data.objects[POSED]
    settings.source.data.vertices[0].co.z += 0.01
    with pytest.raises(RuntimeError, match=f"the mesh of Source '{SOURCE}' changed since its template fit"):
        bpy.ops.shape_transfer.transfer_pose()
    assert not source_topology.SourceFitJob(bpy.context).reused


def _result(settings):
    obj = settings.report_result
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.shape_keys.key_blocks[mesh_io.frame_key_name(bpy.context.scene.frame_current)].data.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def test_transfer_from_the_fitted_source_meets_the_bounds(fitted, capfd):
    from test_addon_panels import _has, _shown

    path, before, _undo = fitted
    settings = open_file(path)
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, f"Source '{SOURCE}' has another topology: 53514 vertices, template 13380")
    assert _has(main, "Fit Source Again") and not _has(main, "press Fit Template")
    assert bpy.ops.shape_transfer.detect_contacts() == {'FINISHED'}
    assert len(settings.contacts)
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    shown = _result(settings)
    lines = settings.report_lines.split("\n")
    print("\n".join(lines))
    assert any(line.startswith(f"Source: 53514 vertices of '{SOURCE}' carried through its template fit")
               for line in lines)
    assert any(line.startswith(("Source fit: fit within", "Source fit: fit off")) for line in lines)
    for role, state in before.items():
        assert same_state(state, mesh_state(getattr(settings, role))), role
    # Show Contacts selects, on the Posed Source, the vertices the template's contacts are bound to
    # (Edit Mode: after the state check, its round trip drops an unused 'sharp_face' attribute)
    assert bpy.ops.shape_transfer.show_contacts() == {'FINISHED'}
    selected = np.empty(len(settings.posed_source.data.vertices), dtype=bool)
    bpy.ops.object.mode_set(mode='OBJECT')
    settings.posed_source.data.vertices.foreach_get("select", selected)
    assert 0 < selected.sum() < len(selected)

    # judged independently on the result (the Target's topology): the #13 bounds
    target, source = settings.target, settings.source
    parts = mesh_io.parts_from_vertex_groups(target, [i.name for i in settings.parts if i.use])
    polygons = mesh_io.polygons(target)
    fit = source_topology.load(source_topology.fit_object(settings), source)
    template, driven = fit.template_world(), fit.drive(mesh_io.posed_vertices(settings.posed_source))
    groups = core.detect_contacts(template, driven, polygons, parts, settings.root_part)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    target_rest = mesh_io.rest_vertices(target)
    ev = metrics.Evaluator(target_rest, polygons, parts, settings.root_part)
    row = ev(shown, contact_pairs=pairs, threshold=core.Settings().threshold(np.ptp(target_rest[:, 2])))
    print(f"from the fitted source: deepest {row['max_depth_nonadjacent_mm']:.2f} mm, ground "
          f"{row['ground_depth_mm']:.2f} mm, kept {row['contacts_kept_percent']:.1f} % of {len(pairs)} pairs, "
          f"volume {row['volume_error_max_percent']:.2f} %")
    assert row["max_depth_nonadjacent_mm"] <= 2.0 and row["ground_depth_mm"] <= 2.0
    assert len(pairs) > 50 and row["contacts_kept_percent"] >= 95.0
    assert row["volume_error_max_percent"] <= 3.0

    # the same transfer from the original-topology source (the demo's average male)
    settings.source, settings.posed_source = bpy.data.objects["average_male"], bpy.data.objects[f"average_male {POSE}"]
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    reference = _result(settings)
    distance = np.linalg.norm(shown - reference, axis=1) * 1000
    # the solver's inputs against the original topology's (vertex i is hm08 vertex i in both)
    rest_in = np.linalg.norm(template - mesh_io.rest_vertices(settings.source), axis=1) * 1000
    posed_in = np.linalg.norm(driven - mesh_io.rest_vertices(settings.posed_source), axis=1) * 1000
    print(f"inputs vs the original topology's: rest mean {rest_in.mean():.1f} mm, posed mean {posed_in.mean():.1f} mm")
    print(f"fitted source vs original-topology source: mean {distance.mean():.1f} mm, "
          f"p95 {np.percentile(distance, 95):.1f} mm, max {distance.max():.1f} mm")
    assert distance.mean() <= 20.0


def test_bake_animation_from_the_source_driven_by_its_armature(fitted):
    settings = open_file(fitted[0])
    settings.posed_source = settings.source   # the demo's walk, through its armature
    settings.iterations, settings.use_scene_range = 3, False
    settings.frame_start, settings.frame_end = 1, 3
    assert bpy.ops.shape_transfer.bake_animation() == {'FINISHED'}
    result = settings.report_result
    assert result.name == f"{TARGET} from {SOURCE} animation"
    keys = result.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis", "frame 0001", "frame 0002", "frame 0003"]
    frames = []
    for name in ("frame 0001", "frame 0003"):
        co = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
        keys[name].data.foreach_get("co", co)
        frames.append(co.reshape(-1, 3))
    assert np.abs(frames[1] - frames[0]).max() > 0.01   # the walk moves the result
    assert any(line.startswith("Source: ") for line in settings.report_lines.split("\n"))


def test_batch_fit_source(fitted, tmp_path):
    import json

    from test_batch import batch

    path = fitted[0]
    common = ["--source", SOURCE, "--posed-source", POSED, "--target", TARGET, "--frame", "1",
              "--max-iterations", "3"]
    run = batch([path, *common, "--output", tmp_path / "refused.blend"], tmp_path)
    assert run.returncode == 1 and "vertex counts differ" in run.stderr and "Traceback" not in run.stderr
    out = tmp_path / "fitted.blend"
    run = batch([path, *common, "--fit-source", "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"template fit of source '{SOURCE}': reused" in run.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["source_fit"]["reused"] and report["source_fit"]["source_vertices"] == 53514
    assert report["inputs"]["vertices"] == 53514 and len(report["per_frame"]) == 1
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    result = bpy.data.objects[report["result_object"]]
    assert len(result.data.vertices) == len(bpy.data.objects[TARGET].data.vertices)
    assert fit_store.find_fit_object(bpy.context.scene, bpy.data.objects[SOURCE], 'SOURCE') is not None


def test_batch_merges_fit_source_chunks(fitted, tmp_path):
    """``--merge`` of ``--fit-source`` chunks (their frames are in the Target's topology, the
    template's): two chunks of the walk (the Source driven by its armature) from the scene
    holding the fit, merged into one result; ``--fit`` on their merge is refused (they were not
    solved through a target's fit)."""
    import json

    from test_batch import batch

    path = fitted[0]
    chunks = []
    for lo, hi in ((1, 2), (3, 4)):
        chunk = tmp_path / f"chunk{lo}.npz"
        run = batch([path, "--source", SOURCE, "--target", TARGET, "--fit-source", "--frames", f"{lo}-{hi}",
                     "--overlap", "1", "--max-iterations", "2", "--chunk", chunk,
                     "--output", tmp_path / f"chunk{lo}.blend"], tmp_path)
        assert run.returncode == 0, run.stderr[-2000:]
        chunks.append(chunk)
    data = np.load(chunks[0])
    assert json.loads(str(data["fingerprint"]))["fits"]["source"] is not None
    merged = tmp_path / "merged.blend"
    run = batch([path, "--target", TARGET, "--merge", *chunks, "--output", merged], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(merged.with_suffix(".json").read_text())
    assert report["summary"]["frames"] == 4 and report["frames"]["written"] == [1, 4]
    run = batch([path, "--target", TARGET, "--fit", "--merge", *chunks, "--output", tmp_path / "x.blend"], tmp_path)
    assert run.returncode == 2 and "were not solved through a template fit of the target: drop --fit" in run.stderr


def test_a_t_pose_source_is_fitted_with_a_pre_pose_from_its_shape():
    """The Source's fit gets the pre-pose a Target's fit gets (``source_topology.source_prepose``):
    the Source is the decimated fat female skinned into her T-pose, without an armature (her
    joints estimated from her shape), the template (the Target) the demo's average male with
    its MakeHuman rig, the Posed Source her hand-on-belly pose. The fit meets the surface
    bound; the solver's Source is the fit in the template's A-pose (``solve_world``); the
    transfer onto the average male meets the #13 bounds."""
    from test_addon_fit_prepose import t_pose_character
    from test_addon_topology import ngon_object

    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    vertices, polygons, _heads, truth = t_pose_character()
    topology, remeshed = bd.load_topology(), bd.load_remeshed("fat_female_decimate")
    source = ngon_object("t_pose_source", vertices, polygons)
    posed = ngon_object(f"t_pose_source {POSE}", bd.skin_remeshed(topology, remeshed, bd.load_pose("fat_female", POSE)),
                        polygons)
    settings.source, settings.posed_source = source, posed
    settings.target = bpy.data.objects["average_male"]
    bpy.context.view_layer.update()
    before = states(settings)
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True, role='SOURCE') == {'FINISHED'}
    obj = source_topology.fit_object(settings)
    summary = fit_store.fit_summary(obj)
    fit = source_topology.load(obj, source)
    # the true correspondence: the template and her hm08 mesh share the topology (vertex i is vertex i)
    error = np.linalg.norm(fit.template_world() - truth, axis=1) * 1000
    unposed = np.linalg.norm(fit.solve_world() - bd.load_body("fat_female").rest, axis=1) * 1000
    print(f"T-pose source fit: {summary['prepose']}; surface {summary['surface_mm']:.2f} mm; correspondence "
          f"mean {error.mean():.1f} mm (p95 {np.percentile(error, 95):.1f}); the solver's source vs her A-pose "
          f"mean {unposed.mean():.1f} mm; {summary['seconds']:.0f} s")
    assert summary["prepose_from"] == "shape" and "pre-posed from its shape" in summary["prepose"]
    assert summary["surface_mm"] <= 1.5 and error.mean() <= 25.0
    assert fit.solve_local is not None and unposed.mean() <= 40.0
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    lines = settings.report_lines.split("\n")
    assert any("pre-posed from its shape" in line and "solved in the template's pose" in line for line in lines)
    for role, state in before.items():
        assert same_state(state, mesh_state(getattr(settings, role))), role
    target = settings.target
    parts = mesh_io.parts_from_vertex_groups(target, [i.name for i in settings.parts if i.use])
    target_polygons = mesh_io.polygons(target)
    groups = core.detect_contacts(fit.solve_world(), fit.drive(mesh_io.posed_vertices(posed)), target_polygons,
                                  parts, settings.root_part)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    target_rest = mesh_io.rest_vertices(target)
    row = metrics.Evaluator(target_rest, target_polygons, parts, settings.root_part)(
        _result(settings), contact_pairs=pairs, threshold=core.Settings().threshold(np.ptp(target_rest[:, 2])))
    print(f"from the T-pose source: deepest {row['max_depth_nonadjacent_mm']:.2f} mm, ground "
          f"{row['ground_depth_mm']:.2f} mm, kept {row['contacts_kept_percent']:.1f} % of {len(pairs)} pairs, "
          f"volume {row['volume_error_max_percent']:.2f} %")
    assert row["max_depth_nonadjacent_mm"] <= 2.0 and row["ground_depth_mm"] <= 2.0
    assert len(pairs) > 50 and row["contacts_kept_percent"] >= 95.0
    assert row["volume_error_max_percent"] <= 3.0
