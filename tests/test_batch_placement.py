# SPDX-License-Identifier: GPL-3.0-or-later
"""The headless batch on scenes whose objects are turned, lying or scaled: the aligned
scene's result, or one clear line and no output."""

import json
import math
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from test_batch import BATCH, batch, demo_blend, result_frames  # noqa: F401 (fixture)

FAST = ["--max-iterations", "2", "--no-metrics", "--quiet", "--frame", "5"]


def _scene(demo_blend, path, name, matrix):
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    obj = bpy.data.objects[name]
    obj.matrix_world = matrix @ obj.matrix_world
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def test_a_turned_target_gives_the_aligned_result_and_says_so(demo_blend, tmp_path):
    turned = _scene(demo_blend, tmp_path / "turned.blend", "child",
                    Matrix.Translation((1.0, 2.0, 0.0)) @ Matrix.Rotation(math.radians(90), 4, 'Z'))
    oblique = _scene(demo_blend, tmp_path / "oblique.blend", "child",
                     Matrix.Translation((-1.0, 0.5, 0.4)) @ Matrix.Rotation(math.radians(37), 4, (0.3, -0.8, 0.5)))
    jobs = {"aligned": demo_blend, "turned": turned, "oblique": oblique}
    # the aligned run with the metrics: its result's check attributes and worst pair are asserted
    fast = {k: [a for a in FAST if k != "aligned" or a != "--no-metrics"] for k in jobs}
    procs = {k: subprocess.Popen([sys.executable, str(BATCH), str(scene), "--source", "average_male",
                                  "--target", "child", *fast[k], "--output", str(tmp_path / f"{k}_out.blend")],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(tmp_path),
                                 env={**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / f"u{k}"),
                                      "XDG_CACHE_HOME": str(tmp_path / f"c{k}")})
             for k, scene in jobs.items()}
    for k, p in procs.items():
        _out, err = p.communicate(timeout=300)
        assert p.returncode == 0, (k, err[-2000:])
    a = result_frames(tmp_path / "aligned_out.blend")[5]
    t = result_frames(tmp_path / "turned_out.blend")[5]
    assert np.linalg.norm(a - t, axis=1).mean() < 0.001   # before: the turned child came out distorted
    o = result_frames(tmp_path / "oblique_out.blend")[5]
    assert np.linalg.norm(a - o, axis=1).mean() < 0.001   # before: 1.8-4.3 mm (the fit's residual tilt)
    # the batch's result carries the add-on's check attributes and its report the worst pair
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "aligned_out.blend"), load_ui=False)
    from bl_ext.user_default.contact_shape_transfer.operators import mesh_io

    result = next(o for o in bpy.data.objects if o.get(mesh_io.SETUP_PROPERTY))
    for name in (mesh_io.INSIDE_ATTRIBUTE, mesh_io.CONTACT_ATTRIBUTE):
        assert len(result.data.attributes[name].data) == len(result.data.vertices)
    assert result.data.color_attributes.get(mesh_io.CHECK_COLOURS) is not None
    inside = np.empty(len(result.data.vertices), dtype=np.float32)
    result.data.attributes[mesh_io.INSIDE_ATTRIBUTE].data.foreach_get("value", inside)
    summary = json.loads((tmp_path / "aligned_out.json").read_text())["summary"]
    worst = summary["worst_pair"]
    if worst is None:
        assert inside.max() == 0.0
    else:
        assert worst["frame"] == 5 and worst["depth_mm"] == pytest.approx(inside.max(), abs=0.05)
        assert {"inner", "outer", "vertices"} <= set(worst) and worst["vertices"] > 0
    assert json.loads((tmp_path / "aligned_out.json").read_text())["placement"] == []
    lines = json.loads((tmp_path / "turned_out.json").read_text())["placement"]
    assert len(lines) == 1 and lines[0].startswith("Target 'child' turned 90° about Z"), lines


def test_a_lying_source_or_a_target_in_centimetres_is_one_clear_line(demo_blend, tmp_path):
    lying = _scene(demo_blend, tmp_path / "lying.blend", "average_male_rig",
                   Matrix.Rotation(math.radians(90), 4, 'X'))
    small = _scene(demo_blend, tmp_path / "small.blend", "child", Matrix.Scale(0.01, 4))
    tilted = _scene(demo_blend, tmp_path / "tilted.blend", "average_male_rig",
                    Matrix.Rotation(math.radians(30), 4, 'Y'))
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    rig = bpy.data.objects["average_male_rig"]
    rig.keyframe_insert("scale", frame=2)
    rig.scale = (0.01, 0.01, 0.01)
    rig.keyframe_insert("scale", frame=3)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scaled_later.blend"))
    for scene, extra, words in (
            (tilted, [], ["source 'average_male' is tilted 30.0° off Z by its object transform"]),
            (tmp_path / "scaled_later.blend", ["--frames", "1:3"], ["posed source 'average_male' at frame 3 is"]),
            (lying, [], ["source 'average_male' does not stand upright", "along -Y"]),
            (small, [], ["target 'child' is 0.0131 m tall: object scale 0.01?", "outside 1/3-3"]),
            (small, ["--max-height-ratio", "0.5"], ["--max-height-ratio", "max_height_ratio", "allowed: [1, inf]"])):
        out = tmp_path / "out.blend"
        fast = FAST[:-2] if "--frames" in extra else FAST
        run = batch([scene, "--source", "average_male", "--target", "child", *fast, *extra, "--output", out],
                    tmp_path)
        lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
        assert run.returncode in (1, 2) and len(lines) == 1 and lines[0].startswith("batch: error:"), run.stderr
        assert all(w in lines[0] for w in words), lines[0]
        assert "Traceback" not in run.stderr and not out.exists()
