# SPDX-License-Identifier: GPL-3.0-or-later
"""The Open Job Description job bundle of `batch.py --write-job openjd` (farm/openjd.py):
checked by the real `openjd` CLI (openjd-cli, a test dependency in the Makefile's PINS) and
run end to end with `openjd run` on a short range of the demo walk with the bpy module's
Python; the merged result is compared with a single run of the same frames."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml
from openjd.model import (StepParameterSpaceIterator, create_job, decode_job_template,
                          preprocess_job_parameters)

from test_batch import BATCH, ROOT, batch, demo_blend, result_frames, run_tool  # noqa: F401

OPENJD = pathlib.Path(sys.executable).with_name("openjd")
FRAMES = (1, 8)
COMMON = ["--source", "average_male", "--target", "fat_male", "--max-iterations", 3, "--no-metrics",
          "--drop", "*:ground"]
# 8 frames at most 5 a chunk -> 2 balanced chunks of 4 (not 5 + 3); overlap 4 frames each side.
CHUNK_SIZE, OVERLAP = 5, 4
MERGE_MEAN_M = 0.0005  # the bound: merged farm result vs one run, mean per frame
# Measured (5.0.1, max 3 iterations): worst frame mean 0.18 mm, max 1.1 mm; with 3 chunks of
# 3/3/2 and overlap 2: 1.0 mm mean (too little overlap for the filter and the stitching).


def openjd(*args, cwd, env=None, timeout=600):
    return subprocess.run([str(OPENJD), *map(str, args)], capture_output=True, text=True, cwd=str(cwd),
                          timeout=timeout, env=env)


def parameter_values(bundle):
    """parameter_values.yaml (Deadline Cloud's list form) as the {name: value} openjd run takes."""
    doc = yaml.safe_load((bundle / "parameter_values.yaml").read_text())
    return {p["name"]: p["value"] for p in doc["parameterValues"]}


def job_of(bundle, values=None):
    template = decode_job_template(template=yaml.safe_load((bundle / "template.yaml").read_text()),
                                   supported_extensions=["TASK_CHUNKING"])
    values = preprocess_job_parameters(job_template=template, job_parameter_values=values or parameter_values(bundle),
                                       job_template_dir=bundle, current_working_dir=bundle)
    return create_job(job_template=template, job_parameter_values=values)


def openjd_tasks(bundle, values=None):
    """Every task of the job as {step, frames, args}: the batch arguments after '--' of the
    step's command with the job's parameters and the chunk's frames filled in (the
    Flamenco job type is compared against this)."""
    values = values or parameter_values(bundle)
    job = job_of(bundle, values)
    doc = yaml.safe_load((bundle / "template.yaml").read_text())
    out = []
    for step, raw in zip(job.steps, doc["steps"]):
        args = raw["script"]["actions"]["onRun"]["args"]
        args = args[args.index("--") + 1:]
        spaces = list(StepParameterSpaceIterator(space=step.parameterSpace)) if step.parameterSpace else [{}]
        for space in spaces:
            frames = {k: v.value for k, v in space.items()}.get("Frames")
            subst = {f"{{{{Param.{k}}}}}": str(v) for k, v in values.items()}
            subst["{{Task.Param.Frames}}"] = str(frames)
            filled = []
            for a in args:
                for k, v in subst.items():
                    a = a.replace(k, v)
                filled.append(a)
            out.append({"step": step.name, "frames": frames, "args": filled,
                        "depends_on": [d.dependsOn for d in (step.dependencies or [])]})
    return out


def write_job(scene, bundle, out, tmp_path, runner="python", extra=()):
    run = batch([scene, *COMMON, "--frames", f"{FRAMES[0]}-{FRAMES[1]}", "--overlap", OVERLAP,
                 "--chunk-size", CHUNK_SIZE, "--runner", runner, *extra, "--write-job", "openjd", bundle,
                 "--output", out], tmp_path)
    assert run.returncode == 0, run.stderr
    return run


def test_openjd_cli_is_installed():
    assert OPENJD.exists(), f"{OPENJD}: install the Makefile's PINS (openjd-cli) into this venv"


def test_bundle_passes_openjd_check_with_balanced_chunks_and_a_manifest(demo_blend, tmp_path):
    bundle, out = tmp_path / "bundle", tmp_path / "out" / "fat.blend"
    run = write_job(demo_blend, bundle, out, tmp_path)
    assert "2 chunk(s) of 4" in run.stderr
    assert not out.parent.exists()  # writing a job runs nothing
    check = openjd("check", bundle / "template.yaml", cwd=tmp_path)
    assert check.returncode == 0 and "passes validation" in check.stdout, check.stdout + check.stderr
    values = parameter_values(bundle)
    assert values["SceneFile"] == str(demo_blend.resolve()) and values["OutputDir"] == str(out.parent)
    assert pathlib.Path(values["BatchScript"]) == BATCH and values["Runner"] == "python"
    assert values["PythonExecutable"] == sys.executable
    summary = openjd("summary", bundle / "template.yaml", "-p", json.dumps(values), cwd=tmp_path)
    # openjd counts frames as tasks: 8 frames in the Transfer step's chunks, 1 merge
    assert summary.returncode == 0 and "Total tasks: 9" in summary.stdout, summary.stdout + summary.stderr
    tasks = openjd_tasks(bundle)
    transfer = [t for t in tasks if t["step"] == "Transfer"]
    assert [t["frames"] for t in transfer] == ["1-4", "5-8"]  # as OpenJD itself cuts the range
    for t in transfer:
        a = t["args"]
        assert a[a.index("--frames") + 1] == t["frames"] and a[a.index("--overlap") + 1] == str(OVERLAP)
        assert a[a.index("--chunk") + 1] == f"{out.parent}/chunks/fat_{t['frames']}.npz"
        assert a[:len(COMMON)] == [str(x) for x in COMMON]  # the options every chunk shares
    merge = [t for t in tasks if t["step"] == "Merge"]
    assert len(merge) == 1 and merge[0]["depends_on"] == ["Transfer"]
    m = merge[0]["args"]
    assert m[m.index("--target") + 1] == "fat_male" and m[m.index("--frames") + 1] == "1-8"
    assert "{{Task.File.Manifest}}" in m  # the job's own list, never a glob
    doc = yaml.safe_load((bundle / "template.yaml").read_text())
    manifest = next(f for f in doc["steps"][1]["script"]["embeddedFiles"] if f["name"] == "Manifest")
    assert manifest["data"].split() == [f"{{{{Param.OutputDir}}}}/chunks/fat_{t['frames']}.npz" for t in transfer]


def test_write_job_refuses_what_it_cannot_plan(demo_blend, tmp_path):
    for extra, words in (([ "--write-job", "deadline", tmp_path / "b"], "unknown format 'deadline'"),
                         (["--write-job", "openjd", tmp_path / "b", "--chunk", tmp_path / "c.npz"], "drop --merge"),
                         (["--write-job", "openjd", tmp_path / "b", "--chunk-size", 0], "--chunk-size must be"),
                         (["--write-job", "openjd", tmp_path / "b", "--chunk-size", 3, "--frames", "1-10"],
                          "leave a chunk of one frame")):
        run = batch([demo_blend, *COMMON, "--frames", "1:8", *extra, "--output", tmp_path / "r.blend"], tmp_path)
        assert run.returncode == 2 and words in run.stderr and "Traceback" not in run.stderr, run.stderr
        assert not (tmp_path / "b").exists()
    run = batch([demo_blend, "--source", "average_male", "--target", "nobody", "--write-job", "openjd",
                 tmp_path / "b", "--output", tmp_path / "r.blend"], tmp_path)
    assert run.returncode == 1 and "no object named 'nobody'" in run.stderr and not (tmp_path / "b").exists()


def test_blender_runner_command(demo_blend, tmp_path):
    """Runner blender: the task runs `<BlenderExecutable> --background <scene> --python-exit-code 1
    --python <batch.py> -- <arguments>`. No Blender binary here: a stand-in executable records
    the words it was given (the command line is what is tested, not Blender)."""
    bundle, out = tmp_path / "bundle", tmp_path / "out" / "fat.blend"
    write_job(demo_blend, bundle, out, tmp_path, runner="blender")
    record = tmp_path / "argv.txt"
    fake = tmp_path / "blender-stand-in"
    fake.write_text(f"#!/bin/sh\nprintf '%s\\n' \"$@\" > '{record}'\n")
    fake.chmod(0o755)
    values = {**parameter_values(bundle), "BlenderExecutable": str(fake)}
    assert values["Runner"] == "blender"
    run = openjd("run", bundle / "template.yaml", "--step", "Transfer", "--tasks", json.dumps([{"Frames": "5-8"}]),
                 "-p", json.dumps(values), cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    argv = record.read_text().splitlines()
    task = next(t for t in openjd_tasks(bundle, values) if t["frames"] == "5-8")
    assert argv == ["--background", str(demo_blend.resolve()), "--python-exit-code", "1", "--python",
                    str(BATCH), "--", *task["args"]]
    assert (out.parent / "chunks").is_dir()  # the script makes the chunk folder


def test_openjd_run_end_to_end_equals_a_single_run(demo_blend, tmp_path):
    bundle, out = tmp_path / "bundle", tmp_path / "out" / "fat.blend"
    write_job(demo_blend, bundle, out, tmp_path)
    (tmp_path / "out" / "chunks").mkdir(parents=True)
    stale = tmp_path / "out" / "chunks" / "fat_1-2.npz"  # an earlier run's chunk: never picked up
    shutil.copy(ROOT / "blender_manifest.toml", stale)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "u" / "r"), "XDG_CACHE_HOME": str(tmp_path / "u" / "c")}
    single = subprocess.Popen([sys.executable, str(BATCH), str(demo_blend), *map(str, COMMON), "--frames",
                               f"{FRAMES[0]}:{FRAMES[1]}", "--overlap", str(OVERLAP), "--quiet", "--output",
                               str(tmp_path / "single.blend")], cwd=str(tmp_path), env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = openjd("run", bundle / "template.yaml", "--step", "Merge", "--run-dependencies",
                 "-p", json.dumps(parameter_values(bundle)),
                 cwd=tmp_path, env=env)
    _o, err = single.communicate(timeout=600)
    assert single.returncode == 0, err[-2000:]
    assert run.returncode == 0 and "Session ended successfully" in run.stdout, run.stdout[-4000:]
    assert sorted(p.name for p in (tmp_path / "out" / "chunks").glob("*.npz")) == \
        ["fat_1-2.npz", "fat_1-4.npz", "fat_5-8.npz"]
    report = json.loads((tmp_path / "out" / "fat.json").read_text())
    assert [c["file"] for c in report["chunks"]] == ["fat_1-4.npz", "fat_5-8.npz"]
    assert report["fingerprint"]["overlap"] == OVERLAP and report["fingerprint"]["mode"] == "animation"
    merged, one = result_frames(out), result_frames(tmp_path / "single.blend")
    assert sorted(merged) == sorted(one) == list(range(FRAMES[0], FRAMES[1] + 1))
    means = {f: float(np.linalg.norm(merged[f] - one[f], axis=1).mean()) for f in one}
    assert max(means.values()) <= MERGE_MEAN_M, {f: round(m * 1000, 3) for f, m in means.items()}


def test_write_job_with_a_motion_clip_plans_the_clips_frames(demo_blend, tmp_path):
    """--motion is loaded when the job is written (its range is the job's) and passed on to
    every chunk task as an absolute path."""
    clip = ROOT / "data" / "mocap" / "cmu_12_01_walk.bvh"
    run = batch([demo_blend, "--source", "average_male", "--target", "fat_male", "--motion",
                 os.path.relpath(clip, tmp_path), "--overlap", 4, "--chunk-size", 40, "--runner", "python",
                 "--write-job", "openjd", tmp_path / "b", "--output", tmp_path / "out" / "r.blend"], tmp_path)
    assert run.returncode == 0, run.stderr
    transfer = [t for t in openjd_tasks(tmp_path / "b") if t["step"] == "Transfer"]
    assert [t["frames"] for t in transfer] == ["1-35", "36-70", "71-105"]  # the clip's 105 frames
    args = transfer[0]["args"]
    assert args[args.index("--motion") + 1] == str(clip)
