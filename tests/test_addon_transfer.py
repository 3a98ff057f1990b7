# SPDX-License-Identifier: GPL-3.0-or-later
"""Transfer Pose and Bake Animation on the demo characters: the synchronous driver,
the modal driver stepped by hand, cancel, undo, the report box and the energy plot."""

from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.operators import energy_plot, mesh_io, solver, transfer
from test_addon_demo import demo_blend, open_demo, scene_census  # noqa: F401 (fixture)

# A few iterations keep the tests quick; quality is the benchmark's job.
FAST_ITERATIONS = 2


def _quick(settings):
    settings.iterations = FAST_ITERATIONS
    return settings


def test_transfer_pose_writes_a_result_report_and_plot_and_rebake_replaces(demo_blend):
    settings = _quick(open_demo(demo_blend))
    scene = bpy.context.scene
    scene.frame_set(12)
    target_rest = mesh_io.rest_vertices(settings.target)
    posed = mesh_io.posed_vertices(settings.source)
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    result = settings.report_result
    assert result is not None and result.name == "fat_male from average_male frame 12"
    assert result.get(mesh_io.SETUP_PROPERTY) == "POSE:average_male|average_male|fat_male@12"
    keys = result.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis", "frame 0012"] and keys["frame 0012"].value == 1.0
    shown = mesh_io.posed_vertices(result)
    # The result took the pose: near the posed source, not the target's rest, and not the source itself.
    assert np.linalg.norm(shown - posed, axis=1).mean() < np.linalg.norm(target_rest - posed, axis=1).mean()
    assert np.abs(shown - posed).max() > 0.005
    assert np.allclose(mesh_io.rest_vertices(settings.target), target_rest)  # target untouched
    lines = settings.report_lines.split("\n")
    assert lines[0] == "Result: fat_male from average_male frame 12"
    assert lines[1].startswith("Time: ") and "for frame 12" in lines[1]
    assert lines[2].startswith("Penetration: ") and lines[4].startswith("Volume error: max ")
    plot = settings.report_plot
    assert plot is not None and tuple(plot.size) == (512, 256) and plot.packed_file is not None
    assert list(plot["cst_terms"]) == list(core.energy.TERMS) + ["total"]

    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.images))
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.images)) == counts
    scene.frame_set(13)
    bpy.ops.shape_transfer.transfer_pose()
    assert len(bpy.data.objects) == counts[0] + 1  # another frame is another setup


def test_undo_after_a_transfer_restores_the_scene(demo_blend):
    settings = _quick(open_demo(demo_blend))
    bpy.ops.ed.undo_push(message="settings")
    before = scene_census()
    # Called as a button does: EXEC with undo (Python calls skip the undo push by default).
    assert bpy.ops.shape_transfer.transfer_pose('EXEC_DEFAULT', True) == {'FINISHED'}
    assert scene_census() != before
    assert bpy.ops.ed.undo() == {'FINISHED'}
    assert scene_census() == before
    settings = bpy.context.scene.shape_transfer
    assert settings.report_result is None and settings.report_lines == ""
    assert bpy.ops.ed.redo() == {'FINISHED'}
    assert "fat_male from average_male frame 1" in bpy.data.objects


class StandIn(transfer.TransferDriver):
    """The operator's modal driver on a plain object: ``report`` is recorded."""

    def __init__(self, kind, frames):
        self.kind, self.frames, self.reports = kind, frames, []

    def make_job(self, context):
        return solver.TransferJob(context, self.kind, self.frames)

    def report(self, level, message):
        self.reports.append((set(level).pop(), message))


def _tick(driver, event_type='TIMER'):
    return driver.modal_step(bpy.context, SimpleNamespace(type=event_type, value='PRESS'))


def test_modal_driver_stepped_by_hand_shows_progress_and_finishes(demo_blend):
    settings = _quick(open_demo(demo_blend))
    driver = StandIn('POSE', [5])
    driver.start_job(bpy.context)
    assert settings.running and not bpy.ops.shape_transfer.transfer_pose.poll()
    seen = []
    for _ in range(2000):
        state = _tick(driver)
        seen.append((settings.status, round(settings.progress, 3)))
        if state != {'RUNNING_MODAL'}:
            break
        assert _tick(driver, 'MOUSEMOVE') == {'PASS_THROUGH'}  # the UI stays usable
        if driver.job._thread is not None:
            driver.job._thread.join(0.05)  # a timer would fire meanwhile
    assert state == {'FINISHED'}, driver.reports
    statuses = [s for s, _p in seen]
    assert any(s.startswith("Solving frame 1 of 1 (5)") for s in statuses) and "Writing the result" in statuses
    progress = [p for _s, p in seen[:-1]]
    assert progress == sorted(progress) and 0 < progress[0] < 1
    assert not settings.running and settings.status == ""
    assert driver.reports[-1][0] == 'INFO' and "fat_male from average_male frame 5" in driver.reports[-1][1]
    assert "fat_male from average_male frame 5" in bpy.data.objects


def test_a_single_pose_shows_its_iterations_and_esc_stops_within_it(demo_blend):
    settings = open_demo(demo_blend)
    settings.iterations, settings.tolerance = 40, 0.0  # long enough to press Esc in the middle
    bpy.context.scene.frame_set(5)
    before = scene_census()
    driver = StandIn('POSE', [5])
    driver.start_job(bpy.context)
    job = driver.job
    seen = []
    for _ in range(4000):
        assert _tick(driver) == {'RUNNING_MODAL'}
        seen.append((settings.status, settings.progress))
        if job.iteration >= 3:
            break
        if job._thread is not None:
            job._thread.join(0.05)
    assert any(s.startswith("Solving frame 1 of 1 (5), iteration ") and s.endswith(" of 40") for s, _p in seen)
    solving = [p for s, p in seen if ", iteration " in s]
    assert solving == sorted(solving) and solving[-1] > solving[0]  # the bar moves within the pose
    assert _tick(driver, 'ESC') == {'RUNNING_MODAL'}
    assert settings.status == "Cancelling after the current iteration…"
    for _ in range(4000):
        state = _tick(driver)
        if state != {'RUNNING_MODAL'}:
            break
        if job._thread is not None:
            job._thread.join(0.05)
    assert state == {'CANCELLED'}
    assert job.iteration < 40 and not job.solved  # stopped inside the pose, nothing half-written
    assert driver.reports == [('WARNING', "Cancelled before any frame was solved: nothing changed")]
    assert scene_census() == before and not settings.running


def test_esc_before_any_solved_frame_changes_nothing(demo_blend):
    settings = _quick(open_demo(demo_blend))
    before = scene_census()
    driver = StandIn('ANIMATION', [1, 2, 3])
    driver.start_job(bpy.context)
    assert _tick(driver, 'ESC') == {'RUNNING_MODAL'}
    assert settings.status.startswith("Cancelling")
    assert _tick(driver) == {'CANCELLED'}
    assert driver.reports == [('WARNING', "Cancelled before any frame was solved: nothing changed")]
    assert not settings.running
    after = scene_census()
    assert after == before


def test_esc_while_solving_keeps_the_frames_done(demo_blend):
    settings = _quick(open_demo(demo_blend))
    driver = StandIn('ANIMATION', [1, 2, 3, 4])
    driver.start_job(bpy.context)
    job = driver.job
    while job.phase == 'READ':
        assert _tick(driver) == {'RUNNING_MODAL'}
    assert _tick(driver) == {'RUNNING_MODAL'}  # the worker thread starts
    while job.frames_solved < 1:
        job._thread.join(0.05)
    assert _tick(driver, 'ESC') == {'RUNNING_MODAL'}
    state = {'RUNNING_MODAL'}
    for _ in range(2000):
        state = _tick(driver)
        if state != {'RUNNING_MODAL'}:
            break
        if job._thread is not None:
            job._thread.join(0.05)
    assert state == {'FINISHED'}
    kept = len(job.solved)
    assert 1 <= kept < 4
    level, message = driver.reports[-1]
    assert level == 'WARNING' and message.startswith(f"Cancelled: kept {kept} of 4 frames in 'fat_male from average_male animation'")
    result = bpy.data.objects["fat_male from average_male animation"]
    assert mesh_io.shape_key_frames(result) == [1, 2, 3, 4][:kept]
    assert f"Cancelled: kept {kept} of 4 frames" in settings.report_lines


def test_energy_plot_draws_every_term_survives_save_and_opens_in_an_image_editor(tmp_path):
    energies = {"shape": [1.0, 0.5, 0.2, 0.1], "volume": [1e-3, 1e-4, 1e-5, 1e-6],
                "repulsion": [0.0, 0.0, 0.0, 0.0], "total": [1.1, 0.6, 0.25, 0.12]}
    image = energy_plot.write_plot(energies)
    pixels = np.empty(512 * 256 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    rgb = pixels.reshape(256, 512, 4)[..., :3]
    colours = energy_plot.term_colours(energies)
    for term in ("shape", "volume", "total"):
        assert np.all(np.isclose(rgb, colours[term], atol=0.006), axis=-1).sum() > 100, term
    assert not np.all(np.isclose(rgb, colours["repulsion"], atol=0.006), axis=-1).any()  # zeros: no line
    # The shape line falls from left to right (log scale, row 0 at the bottom).
    rows, cols = np.nonzero(np.all(np.isclose(rgb, colours["shape"], atol=0.006), axis=-1))
    assert rows[cols < 50].mean() > rows[cols > 460].mean()

    bpy.context.scene.shape_transfer.report_plot = image
    path = str(tmp_path / "plot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    image = bpy.context.scene.shape_transfer.report_plot
    again = np.empty_like(pixels)
    image.pixels.foreach_get(again)
    assert np.allclose(again, pixels, atol=1 / 255)

    area = bpy.context.window.screen.areas[0]
    area.type = 'IMAGE_EDITOR'
    with bpy.context.temp_override(window=bpy.context.window, screen=bpy.context.window.screen):
        assert bpy.ops.shape_transfer.open_energy_plot() == {'FINISHED'}
    assert area.spaces.active.image == image


def test_bake_animation_keys_each_frame_and_reports_the_motion(demo_blend):
    settings = _quick(open_demo(demo_blend))
    settings.warm_iterations = 1
    settings.use_scene_range = False
    settings.frame_start, settings.frame_end = 3, 8
    posed = {f: mesh_io.posed_vertices(settings.source, frame=f) for f in (3, 8)}
    bpy.context.scene.frame_set(20)
    assert bpy.ops.shape_transfer.bake_animation() == {'FINISHED'}
    assert bpy.context.scene.frame_current == 20  # the playhead is where the user left it
    result = settings.report_result
    assert result.name == "fat_male from average_male animation" and mesh_io.shape_key_frames(result) == list(range(3, 9))
    for frame in (3, 8):
        bpy.context.scene.frame_set(frame)
        values = {k.name: k.value for k in result.data.shape_keys.key_blocks[1:]}
        assert [n for n, v in values.items() if v == 1.0] == [mesh_io.frame_key_name(frame)]
        shown = mesh_io.posed_vertices(result)
        assert np.linalg.norm(shown - posed[frame], axis=1).mean() < 0.05  # it follows the walk
    lines = settings.report_lines.split("\n")
    assert "for 6 frames (3-8)" in lines[1] and any(l.startswith("Foot skating: ") for l in lines)
    # The check attributes: the worst over the evaluated frames (the first, the last and between).
    inside = np.empty(len(result.data.vertices), dtype=np.float32)
    result.data.attributes[mesh_io.INSIDE_ATTRIBUTE].data.foreach_get("value", inside)
    inp = solver.gather_inputs(settings)
    layout = core.part_layout(inp.polygons, inp.parts, inp.root)
    per_frame = []
    for frame in (3, 8):
        key = result.data.shape_keys.key_blocks[mesh_io.frame_key_name(frame)]
        co = np.empty(len(inside) * 3, dtype=np.float32)
        key.data.foreach_get("co", co)
        per_frame.append(core.metrics.penetration(layout, co.reshape(-1, 3).astype(np.float64))["vertex_depth_m"])
    assert np.all(inside >= np.max(per_frame, axis=0) * 1000.0 - 0.01)
    assert settings.report_plot["cst_frame"] == 3


def test_the_stored_keep_choices_reach_the_solver(demo_blend):
    settings = _quick(open_demo(demo_blend))
    bpy.context.scene.frame_set(10)
    settings.contact_threshold = 3.0
    bpy.ops.shape_transfer.detect_contacts(scope='CURRENT')
    body = [item for item in settings.contacts if item.part_b != "ground"]
    assert body
    for item in body:
        item.keep = item.driver == 'SHAPE'  # the opposite of the default
    job = solver.TransferJob(bpy.context, 'POSE', [10])
    job.run()
    used = {(g.parts[0], g.parts[1], 'POSE' if g.pose_driven else 'SHAPE'): g.keep for g in job.results[0].contacts}
    for item in settings.contacts:
        assert used[(item.part_a, item.part_b, item.driver)] == item.keep


def _attribute(mesh, name, dtype=np.float32):
    values = np.empty(len(mesh.vertices), dtype=dtype)
    mesh.attributes[name].data.foreach_get("value", values)
    return values


def _hand_in_the_belly(settings):
    """A posed source whose right hand sits inside its belly (the forearm stretched)."""
    source = settings.source
    posed = source.copy()
    posed.data = source.data.copy()
    posed.name = posed.data.name = "hand in belly"
    posed.modifiers.clear()
    posed.parent = None
    bpy.context.scene.collection.objects.link(posed)
    rest = mesh_io.rest_vertices(source)
    parts = mesh_io.parts_from_vertex_groups(source, ["hand.R", "belly"])
    hand, belly = parts["hand.R"], parts["belly"]
    moved = rest.copy()
    moved[hand] += rest[belly].mean(axis=0) - rest[hand].mean(axis=0)
    local = (moved - np.array(source.matrix_world)[:3, 3]) @ np.linalg.inv(np.array(source.matrix_world)[:3, :3]).T
    posed.data.vertices.foreach_set("co", local.astype(np.float32).ravel())
    posed.data.update()
    settings.posed_source = posed
    return posed


def test_the_result_shows_where_the_report_counts_and_show_problems_colours_it(demo_blend):
    settings = _quick(open_demo(demo_blend))
    _hand_in_the_belly(settings)
    settings.minimizer, settings.iterations = 'paper', 1  # one step of the paper's minimizer and
    settings.weight_repulsion = 0.0                      # no repulsion: the hand stays inside
    settings.contact_threshold = 3.0
    bpy.ops.shape_transfer.detect_contacts(scope='CURRENT')
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    result = settings.report_result
    mesh = result.data
    inside = _attribute(mesh, mesh_io.INSIDE_ATTRIBUTE)
    contact = _attribute(mesh, mesh_io.CONTACT_ATTRIBUTE, np.int32)
    # The same numbers as the report: the vertices inside another part, where they are.
    key = mesh.shape_keys.key_blocks[mesh_io.frame_key_name(bpy.context.scene.frame_current)]
    shown = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    key.data.foreach_get("co", shown)
    inp = solver.gather_inputs(settings)
    layout = core.part_layout(inp.polygons, inp.parts, inp.root)
    pen = core.metrics.penetration(layout, shown.reshape(-1, 3).astype(np.float64))
    assert pen["count"] > 0
    assert np.allclose(inside, pen["vertex_depth_m"] * 1000.0, atol=0.01)
    lines = settings.report_lines.split("\n")
    assert f"Penetration: {pen['percent']:.2f} % of vertices" in lines[2]
    inner, outer = pen["worst_pair"].split(">")
    assert f"Worst pair: {inner} inside {outer}, " in settings.report_lines
    assert set(np.unique(contact)) <= {-1, 0, 1} and (contact != 0).any()  # the kept pairs' vertices
    colours = np.empty(len(mesh.vertices) * 4, dtype=np.float32)
    mesh.color_attributes[mesh_io.CHECK_COLOURS].data.foreach_get("color", colours)
    colours = colours.reshape(-1, 4)
    assert np.allclose(colours, mesh_io.check_colours(inside, contact), atol=1e-6)
    assert np.allclose(colours[np.argmax(inside), :3], mesh_io.CHECK_INSIDE, atol=0.2)  # the deepest is red

    # One click: the 3D View shows those colours; the second button goes back.
    area = bpy.context.window.screen.areas[0]
    area.type = 'VIEW_3D'
    with bpy.context.temp_override(window=bpy.context.window, screen=bpy.context.window.screen):
        assert bpy.ops.shape_transfer.show_problems() == {'FINISHED'}
        shading = area.spaces.active.shading
        assert (shading.type, shading.color_type) == ('SOLID', 'VERTEX')
        assert mesh.color_attributes.active_color.name == mesh_io.CHECK_COLOURS
        assert bpy.context.view_layer.objects.active == result
        assert bpy.ops.shape_transfer.show_problems(show=False) == {'FINISHED'}
        assert area.spaces.active.shading.color_type == 'MATERIAL'


def test_show_problems_explains_when_there_is_nothing_to_show():
    assert not bpy.ops.shape_transfer.show_problems.poll()
