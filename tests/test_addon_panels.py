# SPDX-License-Identifier: GPL-3.0-or-later
"""The sidebar panels drawn headless on a real layout (popover; never end it: it
segfaults), with assertions on what the user reads and no unknown properties."""

from types import SimpleNamespace

import bpy
import pytest

from test_addon_demo import demo_blend, open_demo  # noqa: F401 (fixture)
from test_addon_mesh_io import mesh_object, tube

PANELS = ("CST_PT_main", "CST_PT_segmentation", "CST_PT_contacts", "CST_PT_settings",
          "CST_PT_run", "CST_PT_report")


def _draw(name):
    popup = bpy.context.window_manager.popover_begin__internal(ui_units_x=16)
    getattr(bpy.types, name).draw(SimpleNamespace(layout=popup.layout), bpy.context)
    return popup.layout.introspect()


def _strings(tree):
    out = []
    if isinstance(tree, dict):
        for key in ("draw_string", "rna", "operator", "tip"):
            if tree.get(key):
                out.append(str(tree[key]))
        for value in tree.values():
            if isinstance(value, (list, dict)):
                out += _strings(value)
    elif isinstance(tree, list):
        for value in tree:
            out += _strings(value)
    return out


def _shown(capfd, *names):
    shown = {name: _strings(_draw(name)) for name in names}
    errors = capfd.readouterr().err
    assert "property not found" not in errors and "Traceback" not in errors, errors
    return shown


def _has(strings, fragment):
    return any(fragment in s for s in strings)


def test_panels_before_anything_is_picked(capfd):
    shown = _shown(capfd, "CST_PT_main", "CST_PT_segmentation", "CST_PT_contacts", "CST_PT_run")
    assert _has(shown["CST_PT_main"], "Source is not set")
    assert _has(shown["CST_PT_main"], "bpy.ops.shape_transfer.add_demo_characters()")
    assert _has(shown["CST_PT_contacts"], "No contacts listed: the transfer uses the defaults")
    assert _has(shown["CST_PT_run"], "bpy.ops.shape_transfer.transfer_pose()")
    assert not bpy.types.CST_PT_report.poll(bpy.context)


def test_panels_on_the_demo_after_contacts_and_a_transfer(demo_blend, capfd):
    settings = open_demo(demo_blend)
    settings.iterations = 2
    bpy.context.scene.frame_set(10)
    settings.contact_threshold = 3.0
    bpy.ops.shape_transfer.detect_contacts(scope='CURRENT')
    bpy.ops.shape_transfer.validate_segmentation()
    bpy.ops.shape_transfer.transfer_pose()
    capfd.readouterr()
    assert bpy.types.CST_PT_report.poll(bpy.context)
    shown = _shown(capfd, *PANELS)

    main = shown["CST_PT_main"]
    assert _has(main, "average_male") and _has(main, "fat_male") and _has(main, "13380 vertices each")

    seg = shown["CST_PT_segmentation"]
    assert _has(seg, f"17 of {len(settings.parts)} vertex groups are parts")
    assert _has(seg, "hand.L") and _has(seg, "CST_PartItem.use")
    assert _has(seg, "Segmentation valid")
    assert _has(seg, "bpy.ops.shape_transfer.segment_from_armature()")
    assert _has(seg, "bpy.ops.shape_transfer.select_offending_vertices()")

    con = shown["CST_PT_contacts"]
    first = settings.contacts[0]
    assert _has(con, "Detected on 'average_male', frame 10")
    assert _has(con, first.name) and _has(con, f"{first.pair_count} pairs") and _has(con, "CST_ContactItem.keep")
    kept = sum(1 for item in settings.contacts if item.keep)
    assert _has(con, f"{kept} of {len(settings.contacts)} groups kept")
    assert _has(con, "scope='RANGE'") and _has(con, "which='KEPT'")
    # Ground contacts start ticked and say so: "Ground", not "Shape" (which starts unticked).
    ground = [i for i in settings.contacts if i.part_b == "ground"]
    assert ground and all(i.keep for i in ground) and any(i.driver == 'SHAPE' for i in ground)
    assert con.count("Ground") == len(ground)
    assert con.count("Shape") == sum(1 for i in settings.contacts if i.part_b != "ground" and i.driver == 'SHAPE')
    settings.contacts_index = list(settings.contacts).index(ground[0])
    assert _has(_shown(capfd, "CST_PT_contacts")["CST_PT_contacts"], "touches the ground (kept by default)")

    options = shown["CST_PT_settings"]
    for prop in ("weight_shape", "weight_volume", "weight_repulsion", "weight_attraction",
                 "weight_ground_repulsion", "weight_ground_attraction", "contact_threshold",
                 "ground_height", "minimizer", "iterations", "tolerance", "filter_strength", "use_scene_range"):
        assert _has(options, f"CST_SceneSettings.{prop}"), prop
    assert _has(options, "push vertices out of other body parts")  # tooltips say what each does

    report = shown["CST_PT_report"]
    assert _has(report, "Result: fat_male from average_male frame 10") and _has(report, "Penetration: ")
    assert _has(report, "Contacts kept: ") and _has(report, "Volume error: max ")
    assert _has(report, "blue: shape") and _has(report, "bpy.ops.shape_transfer.open_energy_plot()")
    assert _has(report, "Worst pair: ") and _has(report, "bpy.ops.shape_transfer.show_problems(")
    assert _has(report, "red: inside another part (full at 10 mm)")
    run = shown["CST_PT_run"]
    assert _has(run, "Current frame 10 → a new result object")


def test_run_panel_shows_progress_while_running_and_problems_when_inputs_differ(capfd):
    settings = bpy.context.scene.shape_transfer
    settings.source = mesh_object("Thin", *tube())
    settings.posed_source = settings.source
    settings.target = mesh_object("Heavy", *tube(rings=4))
    settings.running, settings.progress, settings.status = True, 0.25, "Solving frame 3 of 12 (3)"
    shown = _shown(capfd, "CST_PT_run", "CST_PT_main")
    assert _has(shown["CST_PT_run"], "Solving frame 3 of 12 (3)")
    assert _has(shown["CST_PT_run"], "Esc cancels (solved frames are kept)")
    assert _has(shown["CST_PT_main"], "Source 'Thin' has 48") and _has(shown["CST_PT_main"], "Target 'Heavy' has 32")
    settings.running = False
    settings.use_scene_range = False
    settings.frame_start, settings.frame_end = 9, 3
    shown = _shown(capfd, "CST_PT_run")
    assert _has(shown["CST_PT_run"], "Empty frame range: End 3 is before Start 9")


@pytest.mark.parametrize("name", PANELS)
def test_panel_classes_are_in_the_sidebar_tab(name):
    cls = getattr(bpy.types, name)
    assert cls.bl_space_type == 'VIEW_3D' and cls.bl_region_type == 'UI' and cls.bl_category == "Shape Transfer"
