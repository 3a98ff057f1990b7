# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo scene builder (tools/demo.py) and the headless batch (batch.py), each run
in a subprocess with this venv's Python and its own temporary Blender user folders."""

import os
import pathlib
import subprocess
import sys

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.core import body_data
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io

ROOT = pathlib.Path(__file__).resolve().parent.parent
DEMO_FRAMES = 6


def run_tool(args, tmp_path, timeout=300):
    """Run a repository script with this Python, isolated from the user's Blender folders."""
    env = dict(os.environ)
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user" / "resources")
    env["XDG_CACHE_HOME"] = str(tmp_path / "user" / "cache")
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=str(tmp_path))


@pytest.fixture(scope="module")
def demo_blend(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    out = tmp / "scene.blend"
    run = run_tool([ROOT / "tools" / "demo.py", "--scene-only", "--frames", DEMO_FRAMES,
                    "--output", out], tmp)
    assert run.returncode == 0, run.stderr[-2000:]
    assert out.exists() and "scene built" in run.stdout
    return out


def test_demo_scene_plays_the_walk_like_the_fixture_skinning(demo_blend):
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    topology = body_data.load_topology()
    body = body_data.load_body("average_male")
    walk = body_data.load_pose("average_male", "walk")
    source = bpy.data.objects["average_male"]
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, DEMO_FRAMES)
    # Parts are vertex groups with the project's names; bones never share a part's name.
    parts = mesh_io.parts_from_vertex_groups(source, list(topology.part_names))
    for name in topology.part_names:
        assert np.array_equal(parts[name], topology.parts[name]), name
    rig = bpy.data.objects["average_male_rig"]
    assert not set(rig.data.bones.keys()) & set(topology.part_names)
    np.testing.assert_allclose(mesh_io.rest_vertices(source), body.rest, atol=1e-6)
    # Blender's armature deformation of the keyed action = the fixtures' linear blend skinning.
    for k in (0, DEMO_FRAMES - 1):
        posed = mesh_io.posed_vertices(source, frame=k + 1)
        reference = body_data.skin(topology, body, walk, frames=[k])
        assert np.abs(posed - reference).max() < 1e-4, k  # float32 coordinates
        assert np.abs(posed - body.rest).max() > 0.01  # it really moves
    for name in ("fat_male", "child"):
        target = bpy.data.objects[name]
        rest = body_data.load_body(name).rest
        offset = np.array(target.matrix_world.translation)
        np.testing.assert_allclose(mesh_io.rest_vertices(target) - offset, rest, atol=1e-6)
