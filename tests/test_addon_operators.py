# SPDX-License-Identifier: GPL-3.0-or-later
"""Segmentation and contact operators from a headless context, and bad input that is
reported (naming objects and counts) without changing the scene."""

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.operators import contacts, mesh_io, transfer
from test_addon_demo import demo_blend, open_demo, scene_census  # noqa: F401 (fixture)
from test_addon_mesh_io import mesh_object, skinned_tube, tube


def _selected(obj):
    if obj.mode == 'EDIT':
        obj.update_from_editmode()
    select = np.zeros(len(obj.data.vertices), dtype=bool)
    obj.data.vertices.foreach_get("select", select)
    return np.flatnonzero(select)


# --- segmentation ----------------------------------------------------------------------------

def test_detect_parts_prefers_non_bone_groups_and_guesses_the_root():
    obj, _rig = skinned_tube(bone_names=("lower", "upper"))
    obj.vertex_groups.new(name="Pelvis").add(list(range(0, 24)), 1.0, 'REPLACE')
    obj.vertex_groups.new(name="Torso").add(list(range(24, 48)), 1.0, 'REPLACE')
    settings = bpy.context.scene.shape_transfer
    settings.source = obj
    assert bpy.ops.shape_transfer.detect_parts() == {'FINISHED'}
    used = {item.name: item.use for item in settings.parts}
    assert used == {"lower": False, "upper": False, "Pelvis": True, "Torso": True}
    assert settings.root_part == "Pelvis"
    assert {item.name: item.vertex_count for item in settings.parts}["Torso"] == 24


def test_segment_from_armature_writes_parts_and_never_overwrites_bone_weights():
    # MakeHuman bone names; "head" is both a bone and a part name.
    obj, _rig = skinned_tube(bone_names=("spine05", "head"))
    head_weights = mesh_io.parts_from_vertex_groups(obj, ["head"])["head"]
    settings = bpy.context.scene.shape_transfer
    settings.source = obj
    settings.segmentation_preset = 'MPFB'
    assert bpy.ops.shape_transfer.segment_from_armature() == {'FINISHED'}
    parts = {item.name for item in settings.parts if item.use}
    assert parts == {"hips", "head_part"} and settings.root_part == "hips"
    assert np.array_equal(mesh_io.parts_from_vertex_groups(obj, ["head"])["head"], head_weights)
    assert np.array_equal(mesh_io.parts_from_vertex_groups(obj, ["head_part"])["head_part"], head_weights)
    assert bpy.ops.shape_transfer.validate_segmentation() == {'FINISHED'}
    assert settings.validation_ok and settings.validation == ""


def test_validation_lists_problems_and_selects_the_offending_vertices():
    vertices, faces = tube()
    obj = mesh_object("Body", vertices, faces)
    obj.vertex_groups.new(name="hips").add(list(range(0, 24)), 1.0, 'REPLACE')
    obj.vertex_groups.new(name="chest").add(list(range(22, 40)), 1.0, 'REPLACE')
    settings = bpy.context.scene.shape_transfer
    settings.source = obj
    bpy.ops.shape_transfer.detect_parts()
    assert settings.root_part == "hips"
    bpy.ops.shape_transfer.validate_segmentation()
    lines = settings.validation.split("\n")
    assert "8 of 48 vertices are in no part" in lines
    assert "2 vertices are in more than one part" in lines
    assert not settings.validation_ok

    assert bpy.ops.shape_transfer.select_offending_vertices() == {'FINISHED'}
    assert bpy.context.mode == 'EDIT_MESH' and bpy.context.view_layer.objects.active == obj
    assert _selected(obj).tolist() == [22, 23] + list(range(40, 48))
    bpy.ops.object.mode_set(mode='OBJECT')

    # Fixed: the top ring joins the chest, the overlap goes; an open tube is reported.
    obj.vertex_groups["chest"].add(list(range(40, 48)), 1.0, 'REPLACE')
    obj.vertex_groups["chest"].remove([22, 23])
    settings.parts[0].use = settings.parts[0].use  # any edit clears the stale validation
    assert settings.validation == ""
    bpy.ops.shape_transfer.validate_segmentation()
    assert settings.validation_ok, settings.validation

    open_tube = mesh_object("Open", *tube(caps=False))
    open_tube.vertex_groups.new(name="hips").add(list(range(0, 24)), 1.0, 'REPLACE')
    open_tube.vertex_groups.new(name="chest").add(list(range(24, 48)), 1.0, 'REPLACE')
    settings.source = open_tube
    bpy.ops.shape_transfer.detect_parts()
    bpy.ops.shape_transfer.validate_segmentation()
    assert "open part surfaces" in settings.validation and "hips 8" in settings.validation
    bpy.ops.shape_transfer.select_offending_vertices()
    assert _selected(open_tube).tolist() == list(range(0, 8)) + list(range(40, 48))
    bpy.ops.object.mode_set(mode='OBJECT')


def test_segmentation_polls_say_why_they_are_disabled():
    assert not bpy.ops.shape_transfer.detect_parts.poll()
    bpy.context.scene.shape_transfer.source = mesh_object("Plain", *tube())
    assert bpy.ops.shape_transfer.detect_parts.poll()
    assert not bpy.ops.shape_transfer.segment_from_armature.poll()  # no armature to read
    bpy.context.scene.shape_transfer.source = None
    assert not bpy.ops.shape_transfer.transfer_pose.poll()
    assert not bpy.ops.shape_transfer.show_contacts.poll()
    assert not bpy.ops.shape_transfer.open_energy_plot.poll()


# --- contacts ---------------------------------------------------------------------------------

def _hand_on_hips_frame(settings):
    """Move the demo's left hand bone so the hand touches the hips: a pose-driven contact."""
    source = settings.source
    rig = mesh_io.armature_of(source)
    rest = mesh_io.rest_vertices(source)
    hand = np.asarray(mesh_io.parts_from_vertex_groups(source, ["hand.L"])["hand.L"])
    return rig, rest, hand


def test_detect_contacts_lists_groups_with_keep_toggles_that_survive_save_and_reopen(demo_blend, tmp_path):
    settings = open_demo(demo_blend)
    scene = bpy.context.scene
    scene.frame_set(10)
    settings.contact_threshold = 3.0  # 3 % of the height: arms and trunk touch in the walk
    assert bpy.ops.shape_transfer.detect_contacts(scope='CURRENT') == {'FINISHED'}
    items = list(settings.contacts)
    assert items and settings.contacts_scope == "'average_male', frame 10"
    ground = [i for i in items if i.part_b == "ground"]
    body = [i for i in items if i.part_b != "ground"]
    assert ground and all(i.keep for i in ground)
    assert body, [i.name for i in items]
    for item in items:
        pairs = contacts.decode_pairs(item.pairs)
        assert len(pairs) == item.pair_count and item.frame_start == item.frame_end == 10
        assert item.name == f"{item.part_a} – {item.part_b}"
        assert item.keep == (item.driver == 'POSE' or item.part_b == "ground")
    # The user's choices: keep every shape-driven group, then drop the first body contact.
    for item in settings.contacts:
        if item.driver == 'SHAPE':
            item.keep = True
    dropped = body[0].name + body[0].driver
    body[0].keep = False
    choices = {i.name + i.driver: i.keep for i in settings.contacts}
    path = str(tmp_path / "contacts.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    settings = bpy.context.scene.shape_transfer
    assert {i.name + i.driver: i.keep for i in settings.contacts} == choices

    # The stored choices reach the next transfer's groups; a new detection keeps them too.
    from bl_ext.user_default.contact_shape_transfer import core
    from bl_ext.user_default.contact_shape_transfer.operators.common import gather_inputs
    from bl_ext.user_default.contact_shape_transfer.operators.solver import core_settings

    inputs = gather_inputs(settings)
    groups = core.detect_contacts(inputs.source_rest, mesh_io.posed_vertices(settings.source, frame=10),
                                  inputs.polygons, inputs.parts, inputs.root, core_settings(settings))
    contacts.apply_choices(groups, settings.contacts)
    by_name = {f"{g.parts[0]} – {g.parts[1]}" + ('POSE' if g.pose_driven else 'SHAPE'): g.keep for g in groups}
    assert by_name == choices
    bpy.ops.shape_transfer.detect_contacts(scope='CURRENT')
    assert {i.name + i.driver: i.keep for i in settings.contacts} == choices
    assert not {i.name + i.driver: i.keep for i in settings.contacts}[dropped]


def test_detect_contacts_over_the_frame_range_and_show_contacts(demo_blend):
    settings = open_demo(demo_blend)
    settings.use_scene_range = False
    settings.frame_start, settings.frame_end = 1, 6
    assert bpy.ops.shape_transfer.detect_contacts(scope='RANGE') == {'FINISHED'}
    assert settings.contacts_scope == "'average_male', frames 1-6"
    feet = {i.part_a: i for i in settings.contacts if i.part_b == "ground"}
    assert set(feet) >= {"foot.L", "foot.R"} or len(feet) >= 1
    assert all(1 <= i.frame_start <= i.frame_end <= 6 for i in settings.contacts)
    assert bpy.context.scene.frame_current == 1  # restored

    settings.contacts_index = 0
    expected = np.unique(contacts.decode_pairs(settings.contacts[0].pairs))
    expected = expected[expected >= 0]
    assert bpy.ops.shape_transfer.show_contacts(which='ACTIVE') == {'FINISHED'}
    assert bpy.context.mode == 'EDIT_MESH'
    assert np.array_equal(_selected(settings.posed_source), expected)
    bpy.ops.object.mode_set(mode='OBJECT')


class DetectStandIn(transfer.TransferDriver):
    """The detect operator's modal driver on a plain object (``report`` recorded)."""

    def __init__(self, frames):
        self.frames, self.reports = frames, []

    def make_job(self, context):
        return contacts.DetectJob(context, self.frames)

    finish = contacts.CST_OT_detect_contacts.finish

    def report(self, level, message):
        self.reports.append((set(level).pop(), message))


def _tick(driver, event_type='TIMER'):
    from types import SimpleNamespace

    return driver.modal_step(bpy.context, SimpleNamespace(type=event_type, value='PRESS'))


def _run_modal(driver, until=None):
    job = driver.job
    seen = []
    for _ in range(4000):
        state = _tick(driver)
        seen.append((bpy.context.scene.shape_transfer.status, bpy.context.scene.shape_transfer.progress))
        if state != {'RUNNING_MODAL'} or (until is not None and until(job)):
            return state, seen
        if job._thread is not None:
            job._thread.join(0.02)
    raise AssertionError("the modal driver never finished")


def test_detect_over_the_frame_range_runs_modally_with_progress_and_esc_leaves_the_list(demo_blend, monkeypatch):
    # one frame read per tick: how many frames fit in the tick's time budget depends on the
    # machine (an idle one read all 48 in two ticks, and the progress had nothing to show)
    monkeypatch.setattr(transfer, "TICK_BUDGET", 0.0)
    settings = open_demo(demo_blend)
    bpy.ops.shape_transfer.detect_contacts(scope='CURRENT')
    listed = [(i.name, i.driver, i.keep, i.pairs) for i in settings.contacts]
    bpy.context.scene.frame_set(7)
    frames = list(range(1, 49))
    driver = DetectStandIn(frames)
    driver.start_job(bpy.context)
    assert settings.running and not bpy.ops.shape_transfer.transfer_pose.poll()
    state, seen = _run_modal(driver, until=lambda job: job.detected >= 3)
    assert state == {'RUNNING_MODAL'}
    statuses = [s for s, _p in seen]
    reading = [s for s in statuses if s.startswith("Reading frame ")]
    assert len(reading) >= 2 and all(s.endswith(" of 48") for s in reading)
    assert any(s.startswith("Detecting contacts: frame ") and s.endswith(" of 48") for s in statuses)
    progress = [p for _s, p in seen]
    assert progress == sorted(progress) and progress[-1] > 0.5  # reading, then detecting
    assert bpy.context.scene.frame_current == 7  # the playhead is back once the frames are read
    assert _tick(driver, 'ESC') == {'RUNNING_MODAL'}
    assert settings.status.startswith("Cancelling")
    state, _seen = _run_modal(driver)
    assert state == {'CANCELLED'} and driver.job.detected < 48
    level, message = driver.reports[-1]
    assert level == 'WARNING' and message.endswith("of 48 frames: the contact list is unchanged")
    assert [(i.name, i.driver, i.keep, i.pairs) for i in settings.contacts] == listed
    assert not settings.running and bpy.context.scene.frame_current == 7

    # Uncancelled, the same driver stores the range's groups.
    driver = DetectStandIn(list(range(1, 7)))
    driver.start_job(bpy.context)
    state, seen = _run_modal(driver)
    assert state == {'FINISHED'} and settings.contacts_scope == "'average_male', frames 1-6"
    assert driver.reports[-1][0] == 'INFO' and " on frames 1-6 (" in driver.reports[-1][1]
    assert len(settings.contacts) and all(1 <= i.frame_start <= i.frame_end <= 6 for i in settings.contacts)


def test_the_detect_buttons_have_their_own_tooltips():
    op = contacts.CST_OT_detect_contacts
    texts = {scope: op.description(bpy.context, _Props(scope)) for scope in ('CURRENT', 'RANGE')}
    assert texts['CURRENT'] != texts['RANGE'] and "current frame" in texts['CURRENT']
    assert "frame range" in texts['RANGE'] and "Esc" in texts['RANGE']


class _Props:
    def __init__(self, scope):
        self.scope = scope


# --- bad input ------------------------------------------------------------------------------

def _run_expecting_error(operator, *fragments):
    before = scene_census()
    with pytest.raises(RuntimeError) as error:
        operator()
    for fragment in fragments:
        assert fragment in str(error.value), str(error.value)
    assert scene_census() == before
    return str(error.value)


def test_mismatched_vertex_counts_name_objects_and_counts(demo_blend):
    settings = open_demo(demo_blend)
    small = mesh_object("Small", *tube())
    settings.target = small
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose,
                         "Source 'average_male' has 13380", "Target 'Small' has 48")
    _run_expecting_error(bpy.ops.shape_transfer.detect_contacts, "Target 'Small' has 48")


def test_negative_scale_missing_and_overlapping_groups_are_reported(demo_blend):
    settings = open_demo(demo_blend)
    settings.target.scale.x = -1.0
    bpy.context.view_layer.update()
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Target 'fat_male' has a negative scale")
    settings.target.scale.x = 1.0
    bpy.context.view_layer.update()

    settings.parts["hand.L"].use = False
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose,
                         "segmentation of Source 'average_male'", "of 13380 vertices are in no part")
    settings.parts["hand.L"].use = True
    settings.source.vertex_groups["chest"].add([0, 1, 2], 1.0, 'REPLACE')  # 0-2 belong to another part
    before = scene_census()
    with pytest.raises(RuntimeError, match="3 vertices are in more than one part"):
        bpy.ops.shape_transfer.transfer_pose()
    assert scene_census() == before
    settings.source.vertex_groups["chest"].remove([0, 1, 2])

    settings.root_part = "tail"
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "root part 'tail' is not one of the 17")


def test_different_polygons_with_equal_counts_are_refused():
    vertices, faces = tube()
    a = mesh_object("A", vertices, faces)
    flipped = [tuple(reversed(f)) for f in faces]
    b = mesh_object("B", vertices, flipped)
    settings = bpy.context.scene.shape_transfer
    settings.source = settings.posed_source = a
    settings.target = b
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Target 'B' and Source 'A'", "different faces",
                         "face 0 of Source 'A' (vertices 0, 1, 9, 8) is flipped in Target 'B'")


def _segmented_tubes(target_faces=None):
    """Source 'A' = Posed Source, Target 'B': closed 48-vertex tubes, two parts."""
    vertices, faces = tube()
    a = mesh_object("A", vertices, faces)
    a.vertex_groups.new(name="hips").add(list(range(0, 24)), 1.0, 'REPLACE')
    a.vertex_groups.new(name="chest").add(list(range(24, 48)), 1.0, 'REPLACE')
    b = mesh_object("B", vertices * [1.2, 1.2, 1.0], faces if target_faces is None else target_faces)
    settings = bpy.context.scene.shape_transfer
    settings.source = settings.posed_source = a
    settings.target = b
    assert bpy.ops.shape_transfer.detect_parts() == {'FINISHED'}
    return settings, faces


def test_check_inputs_compares_the_faces_not_only_the_counts(capfd):
    _vertices, faces = tube()
    # The same faces in another order, each loop starting at another corner: the same mesh.
    shuffled = [tuple(f[1:]) + tuple(f[:1]) for f in faces[::-1]]
    settings, _ = _segmented_tubes(shuffled)
    capfd.readouterr()
    assert bpy.ops.shape_transfer.check_inputs() == {'FINISHED'}
    out = capfd.readouterr().out
    assert "Inputs match: 48 vertices and 42 faces each" in out and "another order" in out, out
    # One face rewired (same counts): refused, naming the first differing face of each.
    rewired = list(faces)
    rewired[3] = (3, 4, 12, 13)
    other = mesh_object("C", tube()[0], rewired)
    settings.target = other
    message = _run_expecting_error(bpy.ops.shape_transfer.check_inputs, "Target 'C' and Source 'A'",
                                   "face 3 of Source 'A' (vertices 3, 4, 12, 11) is not in Target 'C'",
                                   "face 3 of Target 'C' (vertices 3, 4, 12, 13) is not in Source 'A'")
    assert "Inputs match" not in message
    # the transfer refuses it too, with the same words
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "face 3 of Source 'A'")


def test_an_infinite_coordinate_is_named_with_the_object_and_vertex():
    settings, _ = _segmented_tubes()
    settings.target.data.vertices[5].co.z = float("inf")  # Blender stores it as 3.4e38
    for operator in (bpy.ops.shape_transfer.check_inputs, bpy.ops.shape_transfer.transfer_pose,
                     bpy.ops.shape_transfer.detect_contacts):
        _run_expecting_error(operator, "'B'", "vertex 5", "3.40282e+38", "3.4e38")


@pytest.mark.parametrize("prop, value, words", [
    ("contact_threshold", 60.0, "Settings › Contact Threshold: 60 % is not allowed; allowed: (0, 25] %"),
    ("resting_contacts", 150.0, "Settings › Resting Contacts: 150 % is not allowed; allowed: [0, 100] %"),
    ("ground_height", 20000.0, "Settings › Ground Height: 20000 m is not allowed; allowed: [-10000, 10000] m"),
    ("iterations", 200000, "Settings › Iterations: 200000 is not allowed; allowed: an integer in [1, 100000]"),
    ("tolerance", 2.0, "Settings › Tolerance: 2 is not allowed; allowed: [0, 1]"),
    ("weight_shape", 1e7, "Settings › Shape: 1e+07 is not allowed"),
])
def test_a_panel_setting_out_of_range_is_reported_in_the_panels_words(prop, value, words):
    settings, _ = _segmented_tubes()
    setattr(settings, prop, value)
    assert getattr(settings, prop) == pytest.approx(value)  # the property itself takes it
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, words)
    _run_expecting_error(bpy.ops.shape_transfer.detect_contacts, words)


def test_an_empty_frame_range_is_reported(demo_blend):
    from bl_ext.user_default.contact_shape_transfer.operators.solver import frame_range

    settings = open_demo(demo_blend)
    settings.use_scene_range = False
    settings.frame_start, settings.frame_end = 20, 10
    with pytest.raises(mesh_io.MeshInputError, match="empty frame range: the bake's End 10 is before its Start 20"):
        frame_range(bpy.context.scene, settings)
    _run_expecting_error(lambda: bpy.ops.shape_transfer.detect_contacts(scope='RANGE'), "End 10 is before its Start 20")


def test_segment_from_armature_on_the_demo_rewrites_the_same_parts(demo_blend):
    settings = open_demo(demo_blend)
    before = mesh_io.parts_from_vertex_groups(settings.source, [i.name for i in settings.parts if i.use])
    settings.segmentation_preset = 'AUTO'
    assert bpy.ops.shape_transfer.segment_from_armature() == {'FINISHED'}
    after = mesh_io.parts_from_vertex_groups(settings.source, [i.name for i in settings.parts if i.use])
    assert sorted(after) == sorted(before) and all(np.array_equal(after[p], before[p]) for p in before)
    assert settings.root_part == "hips"
    assert bpy.ops.shape_transfer.validate_segmentation() == {'FINISHED'} and settings.validation_ok


def test_a_non_mesh_object_forced_into_a_picker_is_reported(demo_blend):
    settings = open_demo(demo_blend)
    empty = bpy.data.objects.new("Locator", None)
    bpy.context.scene.collection.objects.link(empty)
    settings.target = empty  # Python assignment skips the picker's mesh-only filter
    _run_expecting_error(bpy.ops.shape_transfer.transfer_pose, "Target 'Locator' is an empty, not a mesh")
