# SPDX-License-Identifier: GPL-3.0-or-later
"""The panel's settings start at the core's defaults and reach the core unchanged."""

import bpy

from bl_ext.user_default.contact_shape_transfer import core
from bl_ext.user_default.contact_shape_transfer.operators.solver import core_settings


def test_scene_settings_default_to_core_settings():
    ours = core_settings(bpy.context.scene.shape_transfer)
    theirs = core.Settings()
    for field in ("minimizer", "gamma_shape", "gamma_volume", "gamma_repulsion", "gamma_attraction",
                  "gamma_ground_repulsion", "gamma_ground_attraction", "epsilon", "threshold_ratio",
                  "resting_contact_ratio", "ground_height", "max_iterations", "tolerance",
                  "max_height_ratio"):
        assert getattr(ours, field) == getattr(theirs, field), field


def test_edited_settings_are_converted_to_core_units():
    settings = bpy.context.scene.shape_transfer
    settings.contact_threshold = 2.5  # percent of the height
    settings.resting_contacts = 5.0
    settings.iterations = 7
    settings.minimizer = 'paper'
    settings.weight_attraction = 3.0
    ours = core_settings(settings)
    assert abs(ours.threshold_ratio - 0.025) < 1e-7
    assert abs(ours.resting_contact_ratio - 0.05) < 1e-7
    assert ours.max_iterations == 7 and ours.iterations() == 7
    assert ours.minimizer == "paper" and ours.gamma_attraction == 3.0
    settings.iterations = 0
    assert core_settings(settings).iterations() == core.Settings(minimizer="paper").iterations()


def test_every_setting_has_a_tooltip(package):
    props = package.properties.CST_SceneSettings.bl_rna.properties
    missing = [p.identifier for p in props
               if p.identifier not in {"rna_type", "name"} and not p.description]
    assert not missing, missing


def test_a_file_saved_while_running_opens_ready(tmp_path):
    settings = bpy.context.scene.shape_transfer
    settings.running, settings.status = True, "Solving frame 2 of 9 (2)"
    path = str(tmp_path / "running.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    settings = bpy.context.scene.shape_transfer
    assert not settings.running and settings.status == ""


def test_bake_settings_default_to_transfer_animation_defaults():
    import inspect

    from bl_ext.user_default.contact_shape_transfer import core

    defaults = inspect.signature(core.transfer_animation).parameters
    settings = bpy.context.scene.shape_transfer
    assert abs(settings.filter_strength - defaults["filter_strength"].default) < 1e-6
    assert settings.warm_iterations == defaults["warm_iterations"].default
