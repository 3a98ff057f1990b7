# SPDX-License-Identifier: GPL-3.0-or-later
"""The demo scene builder (tools/demo.py) and the headless batch (batch.py), each run
in a subprocess with this venv's Python and its own temporary Blender user folders."""

import json
import os
import pathlib
import re
import subprocess
import sys

import bpy
import numpy as np
import pytest

from bl_ext.user_default.contact_shape_transfer.core import body_data
from bl_ext.user_default.contact_shape_transfer.operators import mesh_io

ROOT = pathlib.Path(__file__).resolve().parent.parent
DEMO_FRAMES = 13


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


BATCH = ROOT / "batch.py"
FAST = ["--max-iterations", "3"]  # solver quality is tested elsewhere; here the plumbing


def batch(args, tmp_path, timeout=300):
    return run_tool([BATCH, *args], tmp_path, timeout)


def test_help_lists_inputs_settings_and_outputs(tmp_path):
    run = batch(["--help"], tmp_path)
    assert run.returncode == 0, run.stderr
    for option in ("--source", "--import-target", "--segmentation", "--frames", "--overlap",
                   "--keep", "--drop", "--gamma-shape", "--minimizer", "--output", "--alembic",
                   "--merge", "--quiet"):
        assert option in run.stdout, option


@pytest.mark.parametrize("args, code, words", [
    (["--source", "nobody", "--target", "fat_male"], 1, ["no object named 'nobody'"]),
    (["--source", "average_male", "--target", "average_male_rig"], 1, ["armature, not a mesh"]),
    (["--source", "average_male", "--target", "child", "--frames", "5:2"], 2, ["empty range"]),
    (["--source", "average_male", "--target", "child", "--parts", "hips,belly"], 1,
     ["parts:", "vertices are in no part"]),
    (["--source", "average_male", "--target", "child", "--gamma-shape", "-1"], 2, ["gamma_shape"]),
    (["--source", "average_male", "--target", "child", "--keep", "hand.L"], 2, ["part pair"]),
    (["--source", "average_male", "--target", "child", "--bogus"], 2, ["unrecognized arguments"]),
    (["--source", "average_male", "--target", "child", "--alembic", "missing_dir/r.abc"], 2,
     ["output folder", "does not exist"]),
    (["--source", "average_male", "--target", "child", "--motion", "missing.bvh"], 1,
     ["--motion: no file 'missing.bvh'"]),
    # every setting and option is checked at the door (exit 2, before any frame is read)
    (["--source", "average_male", "--target", "child", "--max-iterations", "-1"], 2,
     ["--max-iterations", "-1", "[1, 100000]"]),
    (["--source", "average_male", "--target", "child", "--contact-threshold", "-1"], 2,
     ["--contact-threshold", "(0, 10]"]),
    (["--source", "average_male", "--target", "child", "--ground-height", "nan"], 2,
     ["--ground-height", "not finite"]),
    (["--source", "average_male", "--target", "child", "--tolerance", "inf"], 2, ["--tolerance", "not finite"]),
    (["--source", "average_male", "--target", "child", "--frames", "1:4", "--warm-iterations", "0"], 2,
     ["--warm-iterations", "= 0", "[1, 100000]"]),
    (["--source", "average_male", "--target", "child", "--frames", "1:4", "--filter-strength", "2"], 2,
     ["--filter-strength", "[0, 1]"]),
    (["--source", "average_male", "--target", "child", "--frames", "1:4", "--filter-target", "both"], 2,
     ["--filter-target", "'result' or 'correction'"]),
    (["--source", "nobody", "--target", "child", "--overlap", "2"], 2, ["--overlap needs a --frames range"]),
    # rule names: a typo or a wildcard matching nothing is refused with the valid names
    (["--source", "average_male", "--target", "child", "--drop", "belly:hand.r"], 2,
     ["--drop belly:hand.r", "no part matches part 'hand.r'", "did you mean 'hand.R'", "the parts are hips,",
      "ground"]),
    (["--source", "average_male", "--target", "child", "--keep", "arm*:belly"], 2,
     ["no part matches pattern 'arm*'"]),
    (["--source", "average_male", "--target", "child", "--root", "pelvis"], 2,
     ["--root pelvis: not one of the 17 parts (hips, belly,"]),
    (["--source", "nobody", "--target", "child", "--segmentation", "mpfb2"], 2,
     ["--segmentation mpfb2: unknown preset", "AUTO, MPFB, MIXAMO, SMPL, GENERIC"]),
])
def test_bad_input_is_one_clear_line_and_no_output(demo_blend, tmp_path, args, code, words):
    out = tmp_path / "result.blend"
    run = batch([demo_blend, *args, "--output", out], tmp_path)
    assert run.returncode == code, run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("batch: error:"), run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    for w in words:
        assert w in lines[0]
    assert not list(tmp_path.glob("*.blend")) and not list(tmp_path.glob("*.json"))


def test_motion_loads_a_bvh_clip_onto_the_source_before_solving(demo_blend, tmp_path):
    out = tmp_path / "result.blend"
    clip = ROOT / "data" / "mocap" / "cmu_12_01_walk.bvh"
    run = batch([demo_blend, "--source", "average_male", "--target", "child", "--motion", clip,
                 "--frame", 60, *FAST, "--no-metrics", "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "motion 'cmu_12_01_walk' on 'average_male_rig': frames 1..105, 27 of 31 joints mapped" in run.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    rig = bpy.data.objects["average_male_rig"]
    assert rig.animation_data.action.name == "average_male_rig cmu_12_01_walk"
    assert (bpy.context.scene.frame_start, bpy.context.scene.frame_end) == (1, 105)


def test_outputs_that_would_overwrite_the_input_or_cannot_be_written_are_refused(demo_blend, tmp_path):
    before = demo_blend.read_bytes()
    common = [demo_blend, "--source", "average_male", "--target", "child"]
    (tmp_path / "folder.blend").mkdir()
    cases = [
        (["--output", demo_blend], "is the input scene"),
        (["--output", demo_blend.parent / "." / demo_blend.name], "is the input scene"),
        (["--output", tmp_path / "r.blend", "--report", demo_blend], "is the input scene"),
        (["--output", tmp_path / "folder.blend"], "is an existing folder"),
        (["--output", tmp_path], "is an existing folder"),
        (["--output", tmp_path / "r.blend", "--report", tmp_path / "r.blend"], "are the same file"),
    ]
    if pathlib.Path("/proc").is_dir():  # a folder nobody can create files in (even root)
        cases.append((["--output", "/proc/r.blend"], "is not writable"))
    for args, words in cases:
        run = batch([*common, *args], tmp_path)
        lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
        assert run.returncode == 2 and len(lines) == 1 and words in lines[0], (args, run.stderr)
    assert demo_blend.read_bytes() == before
    assert not list(tmp_path.glob("*.json")) and not list(tmp_path.glob("r.blend"))


def test_a_huge_coordinate_is_named_with_object_and_vertex(demo_blend, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    bpy.data.objects["child"].data.vertices[12].co.x = float("inf")  # Blender stores 3.4e38
    scene = tmp_path / "inf.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene), copy=True)
    run = batch([scene, "--source", "average_male", "--target", "child", "--quiet", "--output", tmp_path / "r.blend"],
                tmp_path)
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert run.returncode == 1 and len(lines) == 1 and lines[0].startswith("batch: error: 'child'"), run.stderr
    assert "vertex 12" in lines[0] and "3.40282e+38" in lines[0] and "Traceback" not in run.stderr
    assert not (tmp_path / "r.blend").exists()


def test_a_target_with_other_faces_is_refused_naming_the_face(demo_blend, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    child = bpy.data.objects["child"]
    faces = mesh_io.polygons(child)
    flipped = faces.copy()
    flipped[7] = flipped[7][::-1]
    mesh = bpy.data.meshes.new("rewired")
    mesh.from_pydata(mesh_io.rest_vertices(child).tolist(), [], flipped.tolist())
    bpy.context.scene.collection.objects.link(bpy.data.objects.new("rewired", mesh))
    scene = tmp_path / "rewired.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene), copy=True)
    run = batch([scene, "--source", "average_male", "--target", "rewired", "--quiet",
                 "--output", tmp_path / "r.blend"], tmp_path)
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert run.returncode == 1 and len(lines) == 1, run.stderr
    assert "face 7 of source 'average_male'" in lines[0] and "is flipped in target 'rewired'" in lines[0]
    assert not (tmp_path / "r.blend").exists()


def test_missing_scene_file_fails_cleanly(tmp_path):
    run = batch([tmp_path / "missing.blend", "--source", "a", "--target", "b", "--output",
                 tmp_path / "r.blend"], tmp_path)
    assert run.returncode == 1 and "does not exist" in run.stderr and "Traceback" not in run.stderr


def test_pose_with_imported_target_writes_blend_report_and_alembic(demo_blend, tmp_path):
    # The target comes from an OBJ file (Blender's own exporter and importer).
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    child = bpy.data.objects["child"]
    for o in bpy.context.view_layer.objects:
        o.select_set(o == child)
    bpy.ops.wm.obj_export(filepath=str(tmp_path / "child.obj"), export_selected_objects=True,
                          export_materials=False, export_uv=False, export_normals=False,
                          apply_modifiers=False)
    out = tmp_path / "result.blend"
    run = batch([demo_blend, "--source", "average_male", "--import-target", tmp_path / "child.obj",
                 "--frame", 3, "--drop", "*:ground", "--segmentation", "auto", *FAST, "--output", out,
                 "--alembic", tmp_path / "result.abc"], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "frame 3 (1/1)" in run.stderr
    report = json.loads((tmp_path / "result.json").read_text())
    assert report["versions"]["blender"] == bpy.app.version_string
    assert report["settings"]["max_iterations"] == 3
    assert report["frames"]["written"] == [3, 3]
    # Parts from the rig's skin weights (MakeHuman preset) = the shipped segmentation.
    assert report["inputs"]["segmentation"] == "MPFB"
    topology = body_data.load_topology()
    assert report["inputs"]["parts"] == {k: len(v) for k, v in topology.parts.items()}
    assert all(not c["keep"] for c in report["contacts"] if c["parts"][1] == "ground")
    # kept contact groups the result does not keep are listed, never dropped silently
    unmet = report["summary"]["unmet_contacts"]
    assert isinstance(unmet, list) and all(u["kept_percent"] < 95.0 and "frame" in u for u in unmet)
    assert all("unmet_contacts" in e["metrics"] for e in report["per_frame"])
    frame = report["per_frame"][0]
    assert frame["iterations"] >= 1 and "total" in frame["energies_final"]
    assert frame["metrics"]["volume_error_max_percent"] is not None
    assert (tmp_path / "result.abc").stat().st_size > 10000
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]

    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    result = bpy.data.objects[report["result_object"]]
    keys = result.data.shape_keys.key_blocks
    assert [k.name for k in keys] == ["Basis", mesh_io.frame_key_name(3)]
    imported_child = [o for o in bpy.data.objects if o.name.startswith("child") and o is not result
                      and o.name != "child"]
    assert imported_child, [o.name for o in bpy.data.objects]
    got = np.empty(len(keys[1].data) * 3, dtype=np.float32)
    keys[1].data.foreach_get("co", got)
    got = got.reshape(-1, 3)
    posed = mesh_io.posed_vertices(bpy.data.objects["average_male"], frame=3)
    assert np.abs(got - posed).max() > 0.01  # the child's shape, not the source's
    # The child's volume (27 L), not the source's (63 L): the imported target was used.
    polys = body_data.load_topology().polygons
    assert abs(mesh_volume(got, polys) / mesh_volume(body_data.load_body("child").rest, polys) - 1) < 0.05


def mesh_volume(vertices, quads):
    v = np.asarray(vertices, dtype=np.float64)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def result_frames(path):
    """{frame: (n, 3) coordinates} of the result object saved in a batch output."""
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    result = next(o for o in bpy.data.objects if mesh_io.SETUP_PROPERTY in o)
    out = {}
    for frame in mesh_io.shape_key_frames(result):
        block = result.data.shape_keys.key_blocks[mesh_io.frame_key_name(frame)]
        co = np.empty(len(block.data) * 3, dtype=np.float32)
        block.data.foreach_get("co", co)
        out[frame] = co.reshape(-1, 3)
    return out


# Two chunks with the documented overlap, merged, equal one run within these (docs/batch.md).
# Frames solved independently (--per-frame) would merge exactly; a warm-started, filtered
# animation carries history, so after stitching (horizontal alignment on the leading
# overlap, cross-fade on the trailing one) the mean vertex distance per frame stays within
# 2.5 mm and the largest within 25 mm (measured over 16 frames, chunks of 8: mean 1.5 mm,
# max 18.5 mm with --overlap 4; 2.3 / 24 mm with --overlap 2), and the boundary adds no jump.
MERGE_EXACT_M = 1e-6
MERGE_MEAN_M = 0.0025
MERGE_MAX_M = 0.025
OVERLAP = 3


def test_two_chunks_merged_equal_one_run(demo_blend, tmp_path):
    common = [demo_blend, "--source", "average_male", "--target", "fat_male", "--max-iterations", 3,
              "--no-metrics", "--quiet"]
    # b starts cold at frame 4 (7 - OVERLAP), three frames after the single run did.
    jobs = {
        "single": [*common, "--frames", "1:10", "--output", tmp_path / "single.blend"],
        "a": [*common, "--frames", "1:6", "--overlap", OVERLAP, "--chunk", tmp_path / "a.npz",
              "--output", tmp_path / "a.blend"],
        "b": [*common, "--frames", "7:10", "--overlap", OVERLAP, "--chunk", tmp_path / "b.npz",
              "--output", tmp_path / "b.blend"],
    }
    env_dir = tmp_path
    procs = {k: subprocess.Popen([sys.executable, str(BATCH), *map(str, v)], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True, cwd=str(env_dir),
                                 env={**os.environ, "BLENDER_USER_RESOURCES": str(env_dir / f"u{k}"),
                                      "XDG_CACHE_HOME": str(env_dir / f"c{k}")})
             for k, v in jobs.items()}
    for k, p in procs.items():
        _out, err = p.communicate(timeout=300)
        assert p.returncode == 0, (k, err[-2000:])
        assert "frame" not in err  # --quiet
    chunk_a = json.loads((tmp_path / "a.json").read_text())
    assert chunk_a["frames"] == {"written": [1, 6], "solved": [1, 9], "overlap": OVERLAP}
    run = batch([demo_blend, "--merge", tmp_path / "b.npz", tmp_path / "a.npz", "--target", "fat_male",
                 "--output", tmp_path / "merged.blend"], tmp_path)
    assert run.returncode == 0, run.stderr
    merged, single = result_frames(tmp_path / "merged.blend"), result_frames(tmp_path / "single.blend")
    assert sorted(merged) == sorted(single) == list(range(1, 11))
    dist = {f: np.linalg.norm(merged[f] - single[f], axis=1) for f in single}
    if json.loads((tmp_path / "single.json").read_text())["mode"] == "per-frame":
        assert max(float(d.max()) for d in dist.values()) <= MERGE_EXACT_M
    else:
        assert max(float(d.mean()) for d in dist.values()) <= MERGE_MEAN_M
        assert max(float(d.max()) for d in dist.values()) <= MERGE_MAX_M
        step = lambda fr, f: float(np.linalg.norm(fr[f] - fr[f - 1], axis=1).max())  # noqa: E731
        assert step(merged, 7) <= 1.25 * max(step(single, f) for f in range(2, 11))
    report = json.loads((tmp_path / "merged.json").read_text())
    assert [c["frames"] for c in report["chunks"]] == [[1, 6], [7, 10]]
    assert [b["frame"] for b in report["boundaries"]] == [7]
    assert report["boundaries"][0]["aligned_on"] == OVERLAP
    assert report["boundaries"][0]["cross_faded"] == OVERLAP
    # Overlapping written frames are refused.
    run = batch([demo_blend, "--merge", tmp_path / "a.npz", tmp_path / "a.npz", "--target", "fat_male",
                 "--output", tmp_path / "bad.blend"], tmp_path)
    assert run.returncode == 2 and "both write frames" in run.stderr and not (tmp_path / "bad.blend").exists()


def test_demo_main_job_small(tmp_path):
    """tools/demo.py end to end on two walk frames: batch jobs, table, .blend, contact sheet."""
    out = tmp_path / "out" / "demo.blend"
    run = run_tool([ROOT / "tools" / "demo.py", "--frames", 2, "--output", out], tmp_path, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "skeletal copy" in run.stdout and "walk_to_fat_male" in run.stdout
    report = json.loads((tmp_path / "out" / "demo_report.json").read_text())
    assert set(report["summary"]) >= {"walk_to_fat_male", "walk_to_child", "cmu_walk_to_fat_male"}
    for name, job in report["summary"].items():
        assert set(job) == {"skeletal copy", "ours"}
        assert job["ours"]["frames"] == (2 if "walk" in name else 1)
    sheet = tmp_path / "out" / "demo_contact_sheet.png"
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and sheet.stat().st_size > 20000
    image = bpy.data.images.load(str(sheet))
    assert tuple(image.size) == (1500, 3 * 520)   # rows: walk frame 1, hand on belly, the CMU clip
    bpy.data.images.remove(image)
    bpy.ops.wm.open_mainfile(filepath=str(out), load_ui=False)
    assert "CMU walk" in run.stdout or "cmu_walk" in run.stdout
    for name in ("walk_to_fat_male", "walk_to_child", "cmu_walk_to_fat_male"):   # with the CMU clip
        objs = bpy.data.collections[name].objects
        assert len(objs) == 2 and all(len(o.data.shape_keys.key_blocks) == 3 for o in objs)


def test_fbx_and_gltf_imports_with_parts_from_another_object(demo_blend, tmp_path):
    """Source from FBX, posed source from glTF (Blender's exporters write them here), parts
    from the scene's target: the imported meshes carry no vertex groups."""
    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    scene = bpy.context.scene
    source = bpy.data.objects["average_male"]
    posed = bpy.data.meshes.new("posed")
    posed.from_pydata(mesh_io.posed_vertices(source, frame=2).tolist(), [],
                      body_data.load_topology().polygons.tolist())
    posed.shade_smooth()  # flat faces would make glTF split every vertex (a clear error then)
    posed_obj = bpy.data.objects.new("posed", posed)
    scene.collection.objects.link(posed_obj)
    rest = bpy.data.objects.new("rest", source.data.copy())
    scene.collection.objects.link(rest)
    for obj, path, export in ((rest, "source.fbx", lambda p: bpy.ops.export_scene.fbx(
            filepath=p, use_selection=True, add_leaf_bones=False)),
            (posed_obj, "posed.glb", lambda p: bpy.ops.export_scene.gltf(
                filepath=p, use_selection=True, export_format='GLB'))):
        for o in bpy.context.view_layer.objects:
            o.select_set(o == obj)
        export(str(tmp_path / path))
    run = batch([demo_blend, "--import-source", tmp_path / "source.fbx", "--import-posed-source",
                 tmp_path / "posed.glb", "--target", "fat_male", "--parts-from", "fat_male",
                 "--max-iterations", 1, "--no-metrics", "--output", tmp_path / "r.blend"], tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["inputs"]["segmentation"] == "vertex groups of 'fat_male'"
    assert report["inputs"]["posed_source"] != report["inputs"]["source"]


# --- merges that know their chunks (farm/chunks.py) ---------------------------------------

def run_parallel(jobs, tmp_path, timeout=300, width=2):
    """Run batch jobs {name: args} two at a time; return {name: CompletedProcess-like}."""
    done, names = {}, list(jobs)
    for i in range(0, len(names), width):
        procs = {k: subprocess.Popen([sys.executable, str(BATCH), *map(str, jobs[k])], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, cwd=str(tmp_path),
                                     env={**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / f"u{k}"),
                                          "XDG_CACHE_HOME": str(tmp_path / f"c{k}")})
                 for k in names[i:i + width]}
        for k, p in procs.items():
            out, err = p.communicate(timeout=timeout)
            done[k] = subprocess.CompletedProcess(p.args, p.returncode, out, err)
    return done


@pytest.fixture(scope="module")
def chunk_files(demo_blend, tmp_path_factory):
    """Small chunks of the demo walk: a 1-3 and b 4-6 belong together; the others do not."""
    tmp = tmp_path_factory.mktemp("chunks")
    common = [demo_blend, "--source", "average_male", "--max-iterations", 1, "--no-metrics", "--quiet",
              "--overlap", 1]
    spec = {"a": ("fat_male", "1:3", []), "b": ("fat_male", "4-6", []),  # b as OpenJD writes it
            "child": ("child", "4:6", []), "settings": ("fat_male", "4:6", ["--gamma-shape", 2.0]),
            "gap": ("fat_male", "5:6", [])}
    jobs = {k: [*common, "--target", t, "--frames", f, *extra, "--chunk", tmp / f"{k}.npz",
                "--output", tmp / f"{k}.blend"] for k, (t, f, extra) in spec.items()}
    for k, run in run_parallel(jobs, tmp).items():
        assert run.returncode == 0, (k, run.stderr[-2000:])
    return tmp


def test_chunk_records_its_fingerprint(chunk_files):
    with np.load(chunk_files / "b.npz") as z:
        fp = json.loads(str(z["fingerprint"]))
        assert list(z["frames"]) == [4, 5, 6] and list(z["solved"]) == [3, 4, 5, 6, 7]
    assert fp["frames"] == {"written": [4, 6], "solved": [3, 7]} and fp["overlap"] == 1
    assert (fp["source"], fp["posed_source"], fp["target"]) == ("average_male", "average_male", "fat_male")
    assert fp["vertices"] == len(body_data.load_body("fat_male").rest)
    assert fp["settings"]["max_iterations"] == 1 and fp["scene_frames"] == [1, DEMO_FRAMES]
    assert set(fp["parts"]) == set(body_data.load_topology().part_names)
    assert len(fp["topology"]) == 16 and len(fp["target_rest"]) == 16 and fp["extension"]
    with np.load(chunk_files / "child.npz") as z:
        other = json.loads(str(z["fingerprint"]))
    assert other["topology"] == fp["topology"] and other["target_rest"] != fp["target_rest"]


def test_a_chunk_stores_the_frames_its_result_shows(chunk_files):
    """--chunk's frames are converted and written a block at a time (core.frame_store.save_npz):
    they are exactly the float32 shape keys of the chunk's own result, inside its solved frames."""
    report = json.loads((chunk_files / "b.json").read_text())
    bpy.ops.wm.open_mainfile(filepath=str(chunk_files / "b.blend"), load_ui=False)
    result = bpy.data.objects[report["result_object"]]
    with np.load(chunk_files / "b.npz") as z:
        vertices, solved_vertices = z["vertices"], z["solved_vertices"]
        frames, solved = [int(f) for f in z["frames"]], [int(f) for f in z["solved"]]
    n = len(result.data.vertices)
    assert vertices.dtype == solved_vertices.dtype == np.float32
    assert vertices.shape == (len(frames), n, 3) and solved_vertices.shape == (len(solved), n, 3)
    for i, frame in enumerate(frames):
        co = np.empty(n * 3, dtype=np.float32)
        result.data.shape_keys.key_blocks[mesh_io.frame_key_name(frame)].data.foreach_get("co", co)
        assert np.array_equal(co.reshape(-1, 3), vertices[i]), frame
    first = solved.index(frames[0])
    assert np.array_equal(solved_vertices[first:first + len(frames)], vertices)


@pytest.mark.parametrize("files, target, extra, words", [
    (["a", "child"], "fat_male", [], ["differ in 'target'", "child.npz", "a.npz"]),
    (["a", "b"], "child", [], ["merge's target 'child'", "'fat_male'", "'target' differs", "a.npz, b.npz"]),
    (["child", "a"], "child", [], ["differ in 'target'"]),
    (["a", "settings"], "fat_male", [], ["differ in 'settings'", "settings.npz"]),
    (["a", "gap"], "fat_male", [], ["leave frames 4..4 out", "a.npz", "gap.npz"]),
    (["a", "b", "gap"], "fat_male", [], ["both write frames 5..6", "b.npz", "gap.npz"]),
    (["a", "b"], "fat_male", ["--frames", "1-7"], ["cover frames 1..6", "1..7"]),
    (["a", "old"], "fat_male", [], ["old.npz", "format 1", "re-run"]),
])
def test_merge_refuses_chunks_that_do_not_belong(demo_blend, chunk_files, tmp_path, files, target, extra, words):
    if "old" in files:  # a chunk written before fingerprints (format 1)
        with np.load(chunk_files / "b.npz") as z:
            data = {k: z[k] for k in z.files if k != "fingerprint"}
        data["format"] = np.asarray(1)
        np.savez_compressed(tmp_path / "old.npz", **data)
    paths = [tmp_path / "old.npz" if f == "old" else chunk_files / f"{f}.npz" for f in files]
    out = tmp_path / "merged.blend"
    run = batch([demo_blend, "--merge", *paths, "--target", target, *extra, "--output", out], tmp_path)
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert run.returncode == 2 and len(lines) == 1 and lines[0].startswith("batch: error:"), run.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists() and not list(tmp_path.glob("*.json")) and not list(tmp_path.glob(".*partial*"))


def test_merge_from_a_manifest_with_an_openjd_range(demo_blend, chunk_files, tmp_path):
    manifest = tmp_path / "manifest.txt"
    # Relative lines are relative to the manifest; the order does not matter.
    manifest.write_text(f"# chunks of one job\n{chunk_files / 'b.npz'}\n\n{os.path.relpath(chunk_files / 'a.npz', tmp_path)}\n")
    out = tmp_path / "merged.blend"
    run = batch([demo_blend, "--merge-manifest", manifest, "--target", "fat_male", "--frames", "1-6",
                 "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr
    report = json.loads((tmp_path / "merged.json").read_text())
    assert [c["frames"] for c in report["chunks"]] == [[1, 3], [4, 6]]
    assert report["fingerprint"]["target"] == "fat_male"
    merged = result_frames(out)
    assert sorted(merged) == list(range(1, 7))
    with np.load(chunk_files / "b.npz") as z:  # past the cross-fade: the later chunk, shifted
        d = merged[6] - z["vertices"][2]
    np.testing.assert_allclose(d.mean(axis=0) * 1000.0, report["boundaries"][0]["shift_mm"], atol=1e-3)
    assert np.ptp(d, axis=0).max() < 1e-5


def test_a_range_logs_each_frame_with_the_time_left(demo_blend, tmp_path):
    out = tmp_path / "range.blend"
    run = batch([demo_blend, "--source", "average_male", "--target", "child", "--frames", "1:3", *FAST,
                 "--no-metrics", "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("batch: frame")]
    assert len(lines) == 3, lines
    for k, line in enumerate(lines[:2]):
        assert re.fullmatch(rf"batch: frame {k + 1} \({k + 1}/3\) \d+\.\d\d s, about \d+ s left", line), line
    assert re.fullmatch(r"batch: frame 3 \(3/3\) \d+\.\d\d s", lines[2]), lines[2]   # nothing left
    report = json.loads((tmp_path / "range.json").read_text())
    assert report["mode"] == "animation" and report["frames"]["written"] == [1, 3]


def test_rigged_source_and_target_pivot_on_their_joints_unless_told_not_to(demo_blend, tmp_path):
    from test_addon_rigs import _rig_the_target

    bpy.ops.wm.open_mainfile(filepath=str(demo_blend), load_ui=False)
    settings = bpy.context.scene.shape_transfer
    settings.target = bpy.data.objects["fat_male"]
    rig = _rig_the_target(settings)
    scene = tmp_path / "rigged.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene))
    lines = {}
    for flag in ("--rigs", "--no-rigs"):
        out = tmp_path / f"{flag[2:]}.blend"
        run = batch([scene, "--source", "average_male", "--target", "fat_male", "--frame", 4, *FAST,
                     flag, "--output", out], tmp_path)
        assert run.returncode == 0, run.stderr[-3000:]
        lines[flag] = json.loads(out.with_suffix(".json").read_text())["rig"]
    assert lines["--rigs"] == ("limbs turn about 16 joints of armatures 'average_male_rig' (Source 'average_male') "
                               f"and '{rig.name}' (Target 'fat_male')")
    assert lines["--no-rigs"] == "limbs turn about their parts' seams (the rigs' joints are turned off)"
