# SPDX-License-Identifier: GPL-3.0-or-later
"""A Target of another topology through the operators (issue #13, docs/topology.md):
Fit Template (stored in the .blend, reused after reopening, Esc, undo), Show Fit Error,
Transfer Pose onto the character's own mesh (UVs, materials, modifiers kept; judged on
its own mesh), the Source and the character unchanged.

The character is the child through Subdivision + Decimate (17,660 vertices, triangles and
quads, ``tests/data``) with a UV map,
two materials and a Subdivision modifier added here; the Source the demo's average male,
the Posed Source a copy of it in the hand-on-belly pose. The fit is made once per module.
"""

from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.core import binding as bn
from bl_ext.user_default.contact_shape_transfer.core import body_data as bd
from bl_ext.user_default.contact_shape_transfer.core import metrics
from bl_ext.user_default.contact_shape_transfer.core import template_fit as tf
from bl_ext.user_default.contact_shape_transfer.core.mesh import triangulate
from bl_ext.user_default.contact_shape_transfer.core.parts import part_layout
from bl_ext.user_default.contact_shape_transfer.operators import fit, fit_store, mesh_io, transfer
from bl_ext.user_default.contact_shape_transfer.operators.demo_characters import body_mesh
from test_addon_demo import scene_census

CHARACTER = "child_subdiv_decimate"
POSE = "hand_on_belly"


def ngon_object(name, vertices, polygons, location=(0.0, 0.0, 0.0)):
    """A mesh object of any topology (n-gons), linked to the scene."""
    sizes = np.array([len(p) for p in polygons], dtype=np.int64)
    corners = np.concatenate([np.asarray(p, dtype=np.int64) for p in polygons])
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(len(corners))
    mesh.loops.foreach_set("vertex_index", corners.astype(np.int32))
    mesh.polygons.add(len(sizes))
    mesh.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32))
    mesh.update(calc_edges=True)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    bpy.context.scene.collection.objects.link(obj)
    return obj


def dress(obj):
    """A UV map (front projection), two materials (upper body 'cloth') and a Subdivision modifier."""
    mesh = obj.data
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", co[corners][:, [0, 2]].ravel())
    for name in ("skin", "cloth"):
        mesh.materials.append(bpy.data.materials.get(name) or bpy.data.materials.new(name))
    centres = np.empty(len(mesh.polygons) * 3, dtype=np.float32)
    mesh.polygons.foreach_get("center", centres)
    mesh.polygons.foreach_set("material_index", (centres.reshape(-1, 3)[:, 2] > 1.0).astype(np.int32))
    obj.modifiers.new("Subdivision", 'SUBSURF').levels = 1


def mesh_state(obj):
    """Everything of a mesh object the add-on must not change."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    materials = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("material_index", materials)
    uvs = {}
    for layer in mesh.uv_layers:
        data = np.empty(len(mesh.loops) * 2, dtype=np.float32)
        layer.data.foreach_get("uv", data)
        uvs[layer.name] = data
    return {"co": co, "corners": corners, "material_index": materials, "uvs": uvs,
            "materials": [m.name for m in mesh.materials], "matrix": np.array(obj.matrix_world),
            "modifiers": [(m.name, m.type) for m in obj.modifiers],
            "groups": [g.name for g in obj.vertex_groups], "keys": mesh.shape_keys is not None,
            "attributes": sorted(a.name for a in mesh.attributes)}


def same_state(a, b):
    for key in a:
        if key == "uvs":
            assert a[key].keys() == b[key].keys()
            assert all(np.array_equal(a[key][k], b[key][k]) for k in a[key])
        elif isinstance(a[key], np.ndarray):
            assert np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key
    return True


def build_scene():
    """The demo characters, a posed copy of the Source and the dressed remeshed character."""
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.shape_transfer.add_demo_characters() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    topology = bd.load_topology()
    source = bd.load_body("average_male")
    posed = bd.skin(topology, source, bd.load_pose("average_male", POSE))
    posed_obj = body_mesh(f"average_male {POSE}", topology, posed, bpy.context.scene.collection, x=-1.0)
    remeshed = bd.load_remeshed(CHARACTER)
    character = ngon_object("remeshed_character", remeshed.vertices, remeshed.polygons, location=(3.0, 0.5, 0.0))
    dress(character)
    settings.posed_source = posed_obj
    settings.target = character
    bpy.context.view_layer.update()
    return settings


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """The fit made once by the operator, called as a button does (with an undo step):
    (path of the .blend saved right after it, states before it, what undo and redo showed)."""
    settings = build_scene()
    before = {"source": mesh_state(settings.source), "character": mesh_state(settings.target)}
    bpy.ops.ed.undo_push(message="scene built")
    census = scene_census()
    assert bpy.ops.shape_transfer.fit_template('EXEC_DEFAULT', True) == {'FINISHED'}
    path = tmp_path_factory.mktemp("topology") / "fitted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    undo = {"fitted": scene_census()}
    assert bpy.ops.ed.undo() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    undo["undone"] = scene_census()
    undo["undone_fit"] = fit_store.find_fit_object(bpy.context.scene, settings.target)
    undo["before"] = census
    assert bpy.ops.ed.redo() == {'FINISHED'}
    settings = bpy.context.scene.shape_transfer
    obj = fit_store.find_fit_object(bpy.context.scene, settings.target)
    undo["redone"] = scene_census()
    undo["redone_fit"] = None if obj is None else (obj.name, len(obj["cst_fit_template"]))
    return str(path), before, undo


def open_file(path):
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    return bpy.context.scene.shape_transfer


def test_without_a_fit_the_panel_and_transfer_say_to_fit_the_template():
    settings = build_scene()
    from bl_ext.user_default.contact_shape_transfer.operators.common import input_problems

    problems = input_problems(settings)
    count = len(bd.load_remeshed(CHARACTER).vertices)
    assert len(problems) == 1 and f"Target 'remeshed_character' has {count}" in problems[0]
    assert "another topology, press Fit Template" in problems[0]
    with pytest.raises(RuntimeError, match="press Fit Template"):
        bpy.ops.shape_transfer.transfer_pose()
    assert bpy.ops.shape_transfer.fit_template.poll()
    assert not bpy.ops.shape_transfer.show_fit_error.poll()


def test_fit_template_is_stored_meets_its_bounds_and_changes_nothing_of_the_user(fitted):
    path, before, _undo = fitted
    settings = open_file(path)
    character = settings.target
    assert same_state(before["character"], mesh_state(character))
    assert same_state(before["source"], mesh_state(settings.source))
    obj = fit_store.find_fit_object(bpy.context.scene, character)
    assert obj is not None and obj.parent == character and obj.hide_viewport
    assert len(obj.data.vertices) == len(settings.source.data.vertices)
    summary = fit_store.fit_summary(obj)
    print("fit:", summary["text"], f"{summary['seconds']:.1f} s (CPU {summary['cpu_seconds']:.1f} s)")
    # measured again here, from what the .blend holds: the surface bound (1.5 mm mean both ways)
    template = mesh_io._to_world(np.array(obj["cst_fit_template"].to_list(), dtype=np.float64).reshape(-1, 3),
                                 character.matrix_world)
    rest = mesh_io.rest_vertices(character)
    d = tf.fit_distance(template, triangulate(mesh_io.polygons(settings.source)), rest,
                        triangulate(mesh_io.polygons(character)))
    assert d["mean_mm"] <= 1.5 and d["character_to_template_mm"] <= 1.5 and d["template_to_character_mm"] <= 1.5
    assert summary["mean_template_mm"] == pytest.approx(d["template_to_character_mm"], rel=1e-3)
    # per-vertex error and its colours on the fit object
    error = np.empty(len(obj.data.vertices), dtype=np.float32)
    obj.data.attributes[fit_store.ERROR_ATTRIBUTE].data.foreach_get("value", error)
    assert error.mean() == pytest.approx(d["template_to_character_mm"], rel=1e-3)
    assert obj.data.color_attributes.get(fit_store.ERROR_COLOURS) is not None
    assert set(summary["parts"]) == {item.name for item in settings.parts if item.use}
    assert bpy.ops.shape_transfer.show_fit_error() == {'FINISHED'} and not obj.hide_viewport
    assert bpy.ops.shape_transfer.show_fit_error(show=False) == {'FINISHED'} and obj.hide_viewport


def test_fit_template_is_one_undo_step(fitted):
    undo = fitted[2]
    assert undo["fitted"] != undo["before"] and undo["undone"] == undo["before"]
    assert undo["undone_fit"] is None
    assert undo["redone"] == undo["fitted"] and undo["redone_fit"] == ("remeshed_character template fit", 3 * 13380)


def test_reopened_fit_is_reused_without_fitting_again(fitted):
    settings = open_file(fitted[0])
    obj = fit_store.find_fit_object(bpy.context.scene, settings.target)
    stored = (obj.name, obj["cst_fit"], obj["cst_fit_report"], obj["cst_fit_template"].to_list())
    job = fit.FitJob(bpy.context)
    assert job.reused and job.phase == 'DONE'
    assert bpy.ops.shape_transfer.fit_template() == {'FINISHED'}
    obj = fit_store.find_fit_object(bpy.context.scene, settings.target)
    assert (obj.name, obj["cst_fit"], obj["cst_fit_report"], obj["cst_fit_template"].to_list()) == stored
    assert len([o for o in bpy.data.objects if o.get("cst_fit")]) == 1


def test_transfer_onto_the_fitted_character_keeps_its_mesh_and_meets_the_bounds(fitted):
    path, before, _undo = fitted
    settings = open_file(path)
    character, scene = settings.target, bpy.context.scene
    assert bpy.ops.shape_transfer.check_inputs() == {'FINISHED'}
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    result = settings.report_result
    assert result is not None and result != character
    assert same_state(before["character"], mesh_state(character))
    # the character's own mesh: vertices, faces, UVs, materials, modifiers
    state, own = mesh_state(result), before["character"]
    assert len(result.data.vertices) == len(character.data.vertices)
    assert np.array_equal(state["corners"], own["corners"])
    assert np.array_equal(state["material_index"], own["material_index"]) and state["materials"] == own["materials"]
    assert state["uvs"].keys() == own["uvs"].keys() and np.array_equal(state["uvs"]["UVMap"], own["uvs"]["UVMap"])
    assert state["modifiers"] == [("Subdivision", 'SUBSURF')] and result.modifiers["Subdivision"].levels == 1
    keys = result.data.shape_keys.key_blocks
    frame = scene.frame_current
    shown = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
    keys[mesh_io.frame_key_name(frame)].data.foreach_get("co", shown)
    shown = shown.reshape(-1, 3).astype(np.float64)
    lines = settings.report_lines.split("\n")
    print("\n".join(lines))
    assert any(line.startswith(f"Character: {len(own['co']) // 3} vertices of 'remeshed_character'")
               and "far vert" in line for line in lines)
    contacts_line = [line for line in lines if line.startswith("Contacts kept: ")]
    # issue #13's measure first (mapped: the pairs at the points of her surface where the
    # template's vertices sit), then the template's own share, each named
    assert len(contacts_line) == 1 and " on 'remeshed_character' itself (each pair at the points of its surface " \
        "where the template's vertices sit); " in contacts_line[0] and contacts_line[0].endswith(" on the template")
    reported = float(contacts_line[0][len("Contacts kept: "):].split(" % of ")[0])
    assert any(line.startswith("Fit: fit within") or line.startswith("Fit: fit off") for line in lines)
    # no face left folded by the binding (issue #13): the faces it folded, if any, were untangled
    settled = [line for line in lines if line.startswith("Settled on the character's own surface")]
    assert len(settled) == 1 and "folded by the binding" in settled[0] and " left" not in settled[0]

    # judged independently on the character's own mesh (labels carried through the stored binding)
    obj = fit_store.find_fit_object(scene, character)
    source = settings.source
    stored = fit_store.load_fit(obj, mesh_io.polygons(source))
    layout = part_layout(mesh_io.polygons(character), bn.parts_of(stored.binding, stored.part_names),
                         settings.root_part)
    pen = metrics.penetration(layout, shown)
    print(f"on the character: deepest {pen['max_depth_nonadjacent_mm']:.2f} mm, ground {pen['ground_depth_mm']:.2f}")
    assert pen["max_depth_nonadjacent_mm"] <= 2.0 and pen["ground_depth_mm"] <= 2.0
    # the source's pose-driven contacts, mapped to the nearest character vertex of each template vertex
    from scipy.spatial import cKDTree

    parts = mesh_io.parts_from_vertex_groups(source, [i.name for i in settings.parts if i.use])
    groups = core.detect_contacts(mesh_io.rest_vertices(source), mesh_io.posed_vertices(settings.posed_source),
                                  mesh_io.polygons(source), parts, settings.root_part)
    pairs = np.concatenate([np.asarray(g.pairs).reshape(-1, 2) for g in groups if g.pose_driven and not g.is_ground])
    template = stored.template_world(character)
    near = cKDTree(mesh_io.rest_vertices(character)).query(template)[1]
    threshold = core.Settings().threshold(np.ptp(template[:, 2]))
    kept = metrics.surface_contacts(layout, shown, near[pairs], threshold)["kept_percent"]
    print(f"surface contacts kept on the character: {kept:.1f} % of {len(pairs)} pairs")
    assert len(pairs) > 50 and kept >= 95.0
    # the mapped measure (issue #13's): what the report states
    points = bn.surface_points(template, mesh_io.rest_vertices(character), mesh_io.polygons(character))
    moved = points.evaluate(shown)
    mapped = float(np.mean(np.linalg.norm(moved[pairs[:, 0]] - moved[pairs[:, 1]], axis=1) <= threshold) * 100.0)
    print(f"mapped contacts kept on the character: {mapped:.1f} % (reported {reported:.1f} %)")
    assert mapped >= 95.0 and reported == pytest.approx(mapped, abs=0.051)
    # the result's check colours are the character's
    assert result.data.color_attributes.get(mesh_io.CHECK_COLOURS) is not None


def test_a_changed_character_or_source_needs_a_new_fit(fitted):
    settings = open_file(fitted[0])
    character = settings.target
    from bl_ext.user_default.contact_shape_transfer.operators.common import gather_inputs

    placed = gather_inputs(settings).target_rest
    character.location.x += 1.0  # moving it keeps the fit (stored in its local space)
    bpy.context.view_layer.update()
    inputs = gather_inputs(settings)
    assert inputs.fit is not None and np.allclose(inputs.target_rest - placed, [1.0, 0.0, 0.0], atol=1e-6)
    z = character.data.vertices[0].co.z
    character.data.vertices[0].co.z = z + 0.01  # an edit of its mesh does not
    with pytest.raises(RuntimeError, match="mesh of 'remeshed_character' changed since its template fit"):
        bpy.ops.shape_transfer.transfer_pose()
    assert not fit.FitJob(bpy.context).reused
    character.data.vertices[0].co.z = z
    assert fit.FitJob(bpy.context).reused
    settings.source.data.vertices[0].co.z += 0.01
    with pytest.raises(RuntimeError, match="Source's rest mesh or its parts changed"):
        bpy.ops.shape_transfer.transfer_pose()


class StandIn(transfer.TransferDriver):
    """The Fit Template operator's modal driver on a plain object (``report`` recorded)."""

    def __init__(self):
        self.reports = []

    def make_job(self, context):
        return fit.FitJob(context)

    def finish(self, context, job):
        return fit.CST_OT_fit_template.finish(self, context, job)

    def report(self, level, message):
        self.reports.append((set(level).pop(), message))


def _tick(driver, event_type='TIMER'):
    return driver.modal_step(bpy.context, SimpleNamespace(type=event_type, value='PRESS'))


def test_esc_during_the_fit_stores_nothing_and_leaves_a_consistent_scene():
    settings = build_scene()
    before = scene_census()
    states = (mesh_state(settings.source), mesh_state(settings.target))
    driver = StandIn()
    driver.start_job(bpy.context)
    job = driver.job
    seen = []
    for _ in range(20000):
        assert _tick(driver) == {'RUNNING_MODAL'}
        seen.append(settings.status)
        if job.done >= 2:  # two ICP iterations of the fit done
            break
        if job._thread is not None:
            job._thread.join(0.05)
    assert settings.running and any(s.startswith("Fitting the template onto 'remeshed_character'") for s in seen)
    assert _tick(driver, 'ESC') == {'RUNNING_MODAL'}
    assert settings.status == fit.FitJob.cancel_status
    for _ in range(20000):
        state = _tick(driver)
        if state != {'RUNNING_MODAL'}:
            break
        if job._thread is not None:
            job._thread.join(0.05)
    assert state == {'CANCELLED'} and driver.reports[-1] == ('WARNING', "Fit cancelled: nothing was stored")
    assert not settings.running and settings.status == ""
    assert scene_census() == before
    assert fit_store.find_fit_object(bpy.context.scene, settings.target) is None
    assert same_state(states[0], mesh_state(settings.source)) and same_state(states[1], mesh_state(settings.target))


def test_batch_fit_reuses_the_stored_fit_and_writes_on_the_character(fitted, tmp_path):
    import json

    from test_batch import batch

    path = fitted[0]
    common = ["--source", "average_male", "--posed-source", f"average_male {POSE}",
              "--target", "remeshed_character", "--frame", "1", "--max-iterations", "3"]
    run = batch([path, *common, "--output", tmp_path / "refused.blend"], tmp_path)
    assert run.returncode == 1 and "give --fit" in run.stderr and "Traceback" not in run.stderr
    out = tmp_path / "fitted.blend"
    run = batch([path, *common, "--fit", "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "template fit of 'remeshed_character': reused" in run.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    character = report["character"]
    assert character["vertices"] == len(bd.load_remeshed(CHARACTER).vertices) and character["fit"]["reused"]
    assert character["max_depth_nonadjacent_mm"] is not None
    # the faces the binding folded are repaired in the batch too (core.settle through StoredFit.drive)
    assert character["folded_faces_left"] == 0 and character["folded_faces"] >= 0
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    result = bpy.data.objects[report["result_object"]]
    assert len(result.data.vertices) == character["vertices"] and result.data.uv_layers.get("UVMap") is not None
    # the fit travels with the output .blend
    assert fit_store.find_fit_object(bpy.context.scene, bpy.data.objects["remeshed_character"]) is not None


def test_batch_merges_fitted_target_chunks(fitted, tmp_path):
    """``--merge`` of ``--fit`` chunks (a farm's chunks of a fitted character): two chunks of the
    walk from the scene holding the fit, each recording the fit it was solved through; the
    merge stitches their solved templates and drives them onto the character's own mesh
    through the scene's fit. Frame 1 (before any seam) is the first chunk's own. A scene
    without the fit is refused, and so is writing a farm job from it."""
    import json

    from test_batch import batch

    path = fitted[0]
    common = ["--source", "average_male", "--target", "remeshed_character", "--fit", "--max-iterations", "2"]
    chunks = []
    for lo, hi in ((1, 2), (3, 4)):
        chunk = tmp_path / f"chunk{lo}.npz"
        run = batch([path, *common, "--frames", f"{lo}-{hi}", "--overlap", "1", "--chunk", chunk,
                     "--output", tmp_path / f"chunk{lo}.blend"], tmp_path)
        assert run.returncode == 0, run.stderr[-2000:]
        chunks.append(chunk)
    fits = json.loads(str(np.load(chunks[0])["fingerprint"]))["fits"]
    assert fits["target"] is not None and fits["template"] == "average_male" and fits["source"] is None
    merged = tmp_path / "merged.blend"
    run = batch([path, "--target", "remeshed_character", "--merge", *chunks, "--output", merged], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(merged.with_suffix(".json").read_text())
    n = len(bd.load_remeshed(CHARACTER).vertices)
    assert report["summary"]["frames"] == 4 and report["frames"]["written"] == [1, 4]
    assert report["character"]["vertices"] == n and report["character"]["folded_faces_left"] == 0
    assert report["character"]["max_depth_nonadjacent_mm"] is not None

    def keys_of(blend, name):
        bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False)
        result = bpy.data.objects[name]
        assert len(result.data.vertices) == n
        out = {}
        for key in result.data.shape_keys.key_blocks[1:]:
            co = np.empty(n * 3, dtype=np.float32)
            key.data.foreach_get("co", co)
            out[key.name] = co.reshape(-1, 3)
        return out

    merged_keys = keys_of(merged, report["result_object"])
    first = json.loads(tmp_path.joinpath("chunk1.json").read_text())["result_object"]
    first_keys = keys_of(tmp_path / "chunk1.blend", first)
    assert sorted(merged_keys) == ["frame 0001", "frame 0002", "frame 0003", "frame 0004"]
    assert np.abs(merged_keys["frame 0001"] - first_keys["frame 0001"]).max() < 1e-5
    assert np.abs(merged_keys["frame 0004"] - merged_keys["frame 0001"]).max() > 0.01   # it walks
    # the same chunks from a scene without the fit: refused, naming the character
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    bpy.data.objects.remove(fit_store.find_fit_object(bpy.context.scene, bpy.data.objects["remeshed_character"]))
    bare = tmp_path / "no_fit.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(bare), copy=True)
    run = batch([bare, "--target", "remeshed_character", "--merge", *chunks, "--output", tmp_path / "x.blend"],
                tmp_path)
    assert run.returncode == 2 and "the scene holds none" in run.stderr and "remeshed_character" in run.stderr
    assert "Traceback" not in run.stderr and not (tmp_path / "x.blend").exists()
    run = batch([bare, *common, "--frames", "1-4", "--write-job", "openjd", tmp_path / "job",
                 "--output", tmp_path / "x.blend"], tmp_path)
    assert run.returncode == 2 and "holds no template fit of 'remeshed_character'" in run.stderr
    run = batch([path, *common, "--frames", "1-4", "--write-job", "openjd", tmp_path / "job",
                 "--output", tmp_path / "x.blend"], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]


def test_the_panel_offers_the_fit_then_shows_its_report(fitted, capfd):
    from test_addon_panels import _has, _shown

    settings = build_scene()
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, "Target 'remeshed_character' has another topology: ")
    assert _has(main, "bpy.ops.shape_transfer.fit_template()") and _has(main, "press Fit Template")
    open_file(fitted[0])
    main = _shown(capfd, "CST_PT_main")["CST_PT_main"]
    assert _has(main, "Fit: fit within 1.5 mm on every part")
    assert _has(main, "0 far vertices follow their part rigidly; stored in 'remeshed_character template fit' (hidden)")
    assert _has(main, "bpy.ops.shape_transfer.show_fit_error(") and _has(main, "Fit Again")
    assert not _has(main, "press Fit Template")


def test_bake_animation_onto_the_fitted_character(fitted):
    settings = open_file(fitted[0])
    settings.posed_source = settings.source  # the demo's walk, through its armature
    settings.iterations, settings.use_scene_range = 3, False
    settings.frame_start, settings.frame_end = 1, 3
    assert bpy.ops.shape_transfer.bake_animation() == {'FINISHED'}
    result = settings.report_result
    character = settings.target
    assert result.name == "remeshed_character from average_male animation"
    keys = result.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis", "frame 0001", "frame 0002", "frame 0003"]
    assert len(result.data.vertices) == len(character.data.vertices)
    frames = []
    for name in ("frame 0001", "frame 0003"):
        co = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
        keys[name].data.foreach_get("co", co)
        frames.append(co.reshape(-1, 3))
    assert np.abs(frames[1] - frames[0]).max() > 0.01  # the walk moves the character's own vertices
    lines = settings.report_lines.split("\n")
    assert any(line.startswith("Character: ") for line in lines) and any(line.startswith("Fit: ") for line in lines)


def test_a_bake_onto_the_fitted_character_drives_its_frames_one_at_a_time(fitted):
    """The character's frames are driven as the shape keys are written (the report's five
    sampled frames kept, no (f, m, 3) array held), and the keys are what driving all frames
    at once gives (``StoredFit.drive``), bit for bit."""
    from bl_ext.user_default.contact_shape_transfer.core import frame_store
    from bl_ext.user_default.contact_shape_transfer.operators import solver

    settings = open_file(fitted[0])
    settings.posed_source = settings.source
    settings.iterations = 1
    frames = list(range(1, 8))
    job = solver.TransferJob(bpy.context, 'ANIMATION', frames)
    job.run()
    assert isinstance(job.shown, frame_store.LazyFrames)
    assert job.shown.computed == len(frames) and job.shown.held == 5   # each driven once; 5 of 7 kept
    inp = job.inputs
    whole, deepest, folds, left = inp.fit.drive(inp.target, job.animation.frames, inp.character_rest,
                                                inp.character_polygons, inp.root, job.settings.ground_height,
                                                template_polygons=inp.polygons)
    result = bpy.data.objects[job.result_name]
    keys = result.data.shape_keys.key_blocks
    for i, frame in enumerate(frames):
        co = np.empty(len(result.data.vertices) * 3, dtype=np.float32)
        keys[mesh_io.frame_key_name(frame)].data.foreach_get("co", co)
        assert np.array_equal(co.reshape(-1, 3), whole[i].astype(np.float32)), frame
    assert (job.settled_mm, job.folds, job.folds_left) == (deepest, folds, left)
    assert any(line.startswith("Volume error: max ") and "every frame" in line for line in job.report)
