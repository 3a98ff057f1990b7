# SPDX-License-Identifier: GPL-3.0-or-later
"""Transfer Pose with a rigged Source and a rigged Target: their joints are the limbs' pivots
(core.pivots, operators/common.rig_pivots), said in the report; off by the setting."""

import bpy
import numpy as np

from bl_ext.user_default.contact_shape_transfer.core import body_data
from bl_ext.user_default.contact_shape_transfer.operators import demo_characters, mesh_io
from test_addon_demo import demo_blend, open_demo  # noqa: F401 (fixture)


def _rig_the_target(settings, weights=True):
    """An MPFB armature at the Target's joints (as the demo's Source has), skinned to it."""
    target = settings.target
    topology = body_data.load_topology()
    rig, names = demo_characters._rig(f"{target.name}_rig", topology, body_data.load_body(target.name),
                                      target.users_collection[0], bpy.context)
    rig.matrix_world = target.matrix_world       # the demo's Target stands 1 m aside
    if weights:
        demo_characters._skin(target, topology, names).object = rig
    else:
        target.parent = rig
    return rig


def _transfer(settings):
    settings.iterations = 2
    assert bpy.ops.shape_transfer.transfer_pose() == {'FINISHED'}
    obj = settings.report_result
    return mesh_io.posed_vertices(obj), settings.report_lines.split("\n")


def test_the_rigs_turn_the_limbs_and_the_report_says_so(demo_blend):
    settings = open_demo(demo_blend)
    bpy.context.scene.frame_set(12)
    _, lines = _transfer(settings)
    assert "Rig: Target 'fat_male' has no armature: limbs turn about their parts' seams" in lines
    rest = mesh_io.rest_vertices(settings.target)
    rig = _rig_the_target(settings)
    shown, lines = _transfer(settings)
    assert ("Rig: Limbs turn about 16 joints of armatures 'average_male_rig' (Source 'average_male') and "
            f"'{rig.name}' (Target 'fat_male')") in lines, lines
    assert np.array_equal(mesh_io.rest_vertices(settings.target), rest)    # the Target is read only
    settings.use_rigs = False
    off, lines = _transfer(settings)
    assert "Rig: Limbs turn about their parts' seams (the rigs' joints are turned off)" in lines
    # the joints moved the limbs: the walk's frame differs by more than the solver's noise
    assert np.linalg.norm(shown - off, axis=1).max() > 0.002


def test_an_armature_that_weights_nothing_or_stands_elsewhere_is_not_used(demo_blend):
    settings = open_demo(demo_blend)
    rig = _rig_the_target(settings, weights=False)
    _, lines = _transfer(settings)
    assert any(line.startswith(f"Rig: Armature '{rig.name}' weights none of Target 'fat_male''s vertices")
               for line in lines), lines
    settings = open_demo(demo_blend)
    rig = _rig_the_target(settings)
    rig.location.y += 1.0
    _, lines = _transfer(settings)
    line = next(line for line in lines if line.startswith("Rig: "))
    assert line.startswith(f"Rig: None of the joints of Target 'fat_male''s armature '{rig.name}' lies near")
    assert "mm from its seam with" in line and "14 more" in line and "is the armature where the mesh is?" in line
    assert line.endswith(": limbs turn about their parts' seams")
