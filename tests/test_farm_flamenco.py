# SPDX-License-Identifier: GPL-3.0-or-later
"""The Flamenco job type (farm/flamenco_contact_shape_transfer.js), compiled under node.

The Flamenco Manager is not installable here, so compileJob runs against a STAND-IN of
Flamenco's job-authoring API (tests/flamenco/stand_in.js: author.Task, author.Command,
task.addCommand, task.addDependency, job.addTask, path, print) that records the tasks. The
compiled task list is checked against the Open Job Description job of the same batch: the
same chunks, the same batch arguments per chunk, and a merge of exactly those chunk files
that depends on every chunk task. node is required (present on the project's machines)."""

import json
import shutil
import subprocess

import pytest
import yaml

from test_batch import BATCH, ROOT, demo_blend  # noqa: F401
from test_farm_openjd import CHUNK_SIZE, COMMON, FRAMES, OVERLAP, openjd_tasks, write_job

JOB_FILE = ROOT / "farm" / "flamenco_contact_shape_transfer.js"
STAND_IN = ROOT / "tests" / "flamenco" / "stand_in.js"


def compile_job(settings, tmp_path, job_file=JOB_FILE):
    node = shutil.which("node")
    assert node, "node is needed to compile the Flamenco job type (install nodejs)"
    (tmp_path / "settings.json").write_text(json.dumps(settings))
    return subprocess.run([node, str(STAND_IN), str(job_file), str(tmp_path / "settings.json")],
                          capture_output=True, text=True, timeout=60)


def flamenco_settings(scene, out, runner):
    words = [str(w) for w in COMMON]
    i = words.index("--target")
    return {"blendfile": str(scene), "frames": f"{FRAMES[0]}-{FRAMES[1]}", "chunk_size": CHUNK_SIZE,
            "overlap": OVERLAP, "source": words[words.index("--source") + 1], "target": words[i + 1],
            "batch_args": " ".join(words[i + 2:]), "output_dir": str(out.parent), "result_stem": out.stem,
            "batch_script": str(BATCH), "runner": runner, "python_exe": "/opt/bpy/bin/python"}


def batch_words(command, settings):
    """The batch.py arguments of a recorded command, and the command's own words before them."""
    p = command["parameters"]
    if command["name"] == "blender-render":
        args = p["args"]
        return [p["exe"], p["exeArgs"], *p["argsBefore"], p["blendfile"], *args[:args.index("--") + 1]], \
            args[args.index("--") + 1:]
    assert command["name"] == "exec"
    return [p["exe"], *p["args"][:2]], p["args"][2:]


@pytest.mark.parametrize("runner", ["python", "blender"])
def test_flamenco_job_compiles_to_the_openjd_jobs_tasks(demo_blend, tmp_path, runner):
    bundle, out = tmp_path / "bundle", tmp_path / "out" / "fat.blend"
    write_job(demo_blend, bundle, out, tmp_path, runner=runner)
    reference = openjd_tasks(bundle)
    settings = flamenco_settings(demo_blend.resolve(), out, runner)
    run = compile_job(settings, tmp_path)
    assert run.returncode == 0, run.stderr
    compiled = json.loads(run.stdout)
    assert compiled["job_type"]["label"] == "Contact Shape Transfer"
    tasks = compiled["tasks"]

    ref_transfer = [t for t in reference if t["step"] == "Transfer"]
    chunks = [t for t in tasks if t["name"].startswith("transfer-")]
    assert [t["name"] for t in chunks] == [f"transfer-{t['frames']}" for t in ref_transfer]
    for task, ref in zip(chunks, ref_transfer):
        assert task["type"] == ("blender" if runner == "blender" else "misc")
        mkdir, cmd = task["commands"]
        assert mkdir == {"name": "exec", "parameters": {"exe": "mkdir", "args": ["-p", f"{out.parent}/chunks"]},
                         "extra": []}
        head, words = batch_words(cmd, settings)
        assert words == ref["args"]  # the same batch arguments as the OpenJD task of this chunk
        if runner == "blender":  # `{blender} {blenderArgs} scene --python-exit-code 1 --python batch.py --`
            assert head == ["{blender}", "{blenderArgs}", str(demo_blend.resolve()), "--python-exit-code", "1",
                            "--python", str(BATCH), "--"]
            lo, hi = map(int, ref["frames"].split("-"))
            assert cmd["extra"] == [hi - lo + 1]  # frame count, for Flamenco's progress
        else:
            assert head == ["/opt/bpy/bin/python", str(BATCH), str(demo_blend.resolve())]

    merge = [t for t in tasks if t["name"] == "merge"]
    assert len(tasks) == len(chunks) + 1 and len(merge) == 1 and tasks[-1]["name"] == "merge"
    assert merge[0]["dependencies"] == [t["name"] for t in chunks]
    _head, words = batch_words(merge[0]["commands"][0], settings)
    ref_merge = next(t for t in reference if t["step"] == "Merge")["args"]
    doc = yaml.safe_load((bundle / "template.yaml").read_text())
    manifest = next(f for f in doc["steps"][1]["script"]["embeddedFiles"] if f["name"] == "Manifest")["data"]
    files = [line.replace("{{Param.OutputDir}}", str(out.parent)) for line in manifest.split()]
    i = ref_merge.index("--merge-manifest")
    assert words == ref_merge[:i] + ["--merge", *files] + ref_merge[i + 2:]


@pytest.mark.parametrize("change, words", [
    ({"chunk_size": 0}, "chunk_size must be at least 1"),
    ({"frames": "8-1"}, "empty range"),
    ({"frames": "1,3,5"}, "frames must be a range"),
    ({"runner": "cmd"}, "runner must be blender or python"),
])
def test_flamenco_job_refuses_bad_settings(tmp_path, change, words):
    settings = {**flamenco_settings(tmp_path / "scene.blend", tmp_path / "out" / "r.blend", "blender"), **change}
    run = compile_job(settings, tmp_path)
    assert run.returncode != 0 and words in run.stderr, run.stderr


def test_stand_in_fills_defaults_like_the_manager(tmp_path):
    settings = flamenco_settings(tmp_path / "scene.blend", tmp_path / "out" / "r.blend", "blender")
    for key in ("chunk_size", "overlap", "runner", "result_stem", "batch_args"):
        settings.pop(key)
    settings["frames"] = "1-25"
    run = compile_job(settings, tmp_path)
    assert run.returncode == 0, run.stderr
    tasks = json.loads(run.stdout)["tasks"]
    # default chunk_size 10 -> 25 frames in 3 chunks of 9, 9, 7; default overlap 8
    assert [t["name"] for t in tasks] == ["transfer-1-9", "transfer-10-18", "transfer-19-25", "merge"]
    args = tasks[0]["commands"][1]["parameters"]["args"]
    assert args[args.index("--overlap") + 1] == "8" and args[args.index("--output") + 1].endswith("result_1-9.blend")


@pytest.mark.parametrize("old, new, words", [
    ('visible: "hidden"', "visible: false", "visible must be one of"),  # Flamenco 2's boolean form
    ('type: "int32", default: 10', 'type: "int", default: 10', "type int is not one of"),
    ('label: "Contact Shape Transfer",', 'label: "Contact Shape Transfer", description: "x",', "not part of a job type"),
])
def test_stand_in_checks_the_declaration_against_flamencos_schema(tmp_path, old, new, words):
    text = JOB_FILE.read_text()
    assert text.count(old) == 1
    broken = tmp_path / "broken.js"
    broken.write_text(text.replace(old, new))
    settings = flamenco_settings(tmp_path / "scene.blend", tmp_path / "out" / "r.blend", "blender")
    run = compile_job(settings, tmp_path, broken)
    assert run.returncode != 0 and words in run.stderr, run.stderr
