# SPDX-License-Identifier: GPL-3.0-or-later
"""A 250-frame bake of the demo characters completes, saves, reopens and plays back.

The slowest add-on test by far: its time is the solver's per-frame cost
(about 60-110 s on this 2-core machine, depending on its load)."""

import bpy
import numpy as np

from bl_ext.user_default.contact_shape_transfer.operators import mesh_io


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
    source = bpy.context.scene.shape_transfer.source
    shown = {f: mesh_io.posed_vertices(result, frame=f) for f in (1, 2, 125, 250)}
    posed = {f: mesh_io.posed_vertices(source, frame=f) for f in (1, 250)}
    for frame, vertices in shown.items():
        key = result.data.shape_keys.key_blocks[mesh_io.frame_key_name(frame)]
        stored = np.empty(len(vertices) * 3, dtype=np.float32)
        key.data.foreach_get("co", stored)
        assert np.allclose(vertices, stored.reshape(-1, 3), atol=1e-5), frame  # playback shows that frame
        assert abs(vertices[:, 2].min()) < 0.01, frame  # on the ground
    assert np.abs(shown[2] - shown[1]).max() > 1e-3  # consecutive frames move
    # It walks as far as the source does (within 10 %).
    walked = shown[1][:, 1].mean() - shown[250][:, 1].mean()
    source_walked = posed[1][:, 1].mean() - posed[250][:, 1].mean()
    assert source_walked > 5.0 and abs(walked - source_walked) < 0.1 * source_walked
