# SPDX-License-Identifier: GPL-3.0-or-later
"""A 250-frame bake of the demo characters completes, saves, reopens and plays back.

The slowest add-on test by far: its time is the solver's per-frame cost
(measured ~0.5 s a frame on this machine with the in-progress core, ~130 s)."""

import bpy
import numpy as np

from bl_ext.user_default.contact_shape_transfer.operators import mesh_io
from test_addon_transfer import needs_animation


@needs_animation
def test_bake_250_frames_saves_reopens_and_plays_back(tmp_path):
    bpy.ops.shape_transfer.add_demo_characters(frames=250)
    settings = bpy.context.scene.shape_transfer
    settings.iterations = 2
    settings.warm_iterations = 1
    assert bpy.ops.shape_transfer.bake_animation() == {'FINISHED'}
    result = settings.report_result
    assert mesh_io.shape_key_frames(result) == list(range(1, 251))
    name = result.name
    path = str(tmp_path / "bake.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    result = bpy.data.objects[name]  # references die with the old file
    first, later = mesh_io.posed_vertices(result, frame=1), mesh_io.posed_vertices(result, frame=200)
    assert first[:, 1].mean() - later[:, 1].mean() > 2.0  # it walks
    source = bpy.context.scene.shape_transfer.source
    for frame in (1, 125, 250):
        shown = mesh_io.posed_vertices(result, frame=frame)
        posed = mesh_io.posed_vertices(source, frame=frame)
        assert np.linalg.norm(shown - posed, axis=1).mean() < 0.05, frame  # the source's pose at that frame
        assert abs(shown[:, 2].min() - posed[:, 2].min()) < 0.01, frame  # standing on the same ground
