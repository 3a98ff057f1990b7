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
    jobs = {"aligned": demo_blend, "turned": turned}
    procs = {k: subprocess.Popen([sys.executable, str(BATCH), str(scene), "--source", "average_male",
                                  "--target", "child", *FAST, "--output", str(tmp_path / f"{k}_out.blend")],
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
    assert json.loads((tmp_path / "aligned_out.json").read_text())["placement"] == []
    lines = json.loads((tmp_path / "turned_out.json").read_text())["placement"]
    assert len(lines) == 1 and lines[0].startswith("Target 'child' turned 90° about Z"), lines


def test_a_lying_source_or_a_target_in_centimetres_is_one_clear_line(demo_blend, tmp_path):
    lying = _scene(demo_blend, tmp_path / "lying.blend", "average_male_rig",
                   Matrix.Rotation(math.radians(90), 4, 'X'))
    small = _scene(demo_blend, tmp_path / "small.blend", "child", Matrix.Scale(0.01, 4))
    for scene, extra, words in (
            (lying, [], ["source 'average_male' does not stand upright", "along -Y"]),
            (small, [], ["target 'child' is 0.0131 m tall: object scale 0.01?", "outside 1/3-3"]),
            (small, ["--max-height-ratio", "0.5"], ["--max-height-ratio", "max_height_ratio", "allowed: [1, inf]"])):
        out = tmp_path / "out.blend"
        run = batch([scene, "--source", "average_male", "--target", "child", *FAST, *extra, "--output", out],
                    tmp_path)
        lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
        assert run.returncode in (1, 2) and len(lines) == 1 and lines[0].startswith("batch: error:"), run.stderr
        assert all(w in lines[0] for w in words), lines[0]
        assert "Traceback" not in run.stderr and not out.exists()
