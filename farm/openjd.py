# SPDX-License-Identifier: GPL-3.0-or-later
"""An Open Job Description job bundle for the batch (AWS Deadline Cloud, ``openjd run``).

``write_bundle`` writes ``template.yaml`` (jobtemplate-2023-09 with the TASK_CHUNKING
extension) and ``parameter_values.yaml`` (the values chosen when the job was written;
``deadline bundle submit -p Name=Value`` overrides them). OpenJD allows only relative
defaults for PATH parameters, so the scene, output folder and batch script have their values
only there. Steps:

* **Transfer**: one task per frame chunk, a ``CHUNK[INT]`` task parameter ``Frames`` over the
  job's range (``defaultTaskCount`` = the balanced chunk size, CONTIGUOUS). Each task runs
  the batch on ``--frames {{Task.Param.Frames}}`` (``first-last``) with the job's overlap and
  writes its chunk file to ``{{Param.OutputDir}}/chunks``.
* **Merge**: depends on Transfer; merges the chunk files listed in its embedded manifest
  (the job's own files, by name) into ``{{Param.OutputDir}}/<stem>.blend``.

The job parameter ``Runner`` chooses how each command runs the batch: ``blender``
(``<BlenderExecutable> --background <scene> --python batch.py -- ...``) or ``python`` (the
bpy module: ``<PythonExecutable> batch.py <scene> ...``). The commands are one small bash
script (POSIX workers). Frames, chunk size and overlap are fixed when the job is written,
because the manifest lists the chunk files they produce.

The YAML is written by a small emitter (Blender ships no YAML library): block mappings
and lists, strings double-quoted as JSON (valid YAML), multi-line strings as ``|`` blocks.
"""

from __future__ import annotations

import json
import os
import pathlib

from . import plan

RUN_SCRIPT = """\
#!/usr/bin/env bash
# Contact Shape Transfer: run batch.py with a Blender binary or the bpy module's Python.
# Arguments: RUNNER BLENDER PYTHON BATCH_SCRIPT SCENE OUTPUT_FOLDER -- batch arguments...
set -euo pipefail
runner="$1"; blender="$2"; python="$3"; script="$4"; scene="$5"; folder="$6"; shift 7
mkdir -p "$folder"
case "$runner" in
  blender) exec "$blender" --background "$scene" --python-exit-code 1 --python "$script" -- "$@" ;;
  python) exec "$python" "$script" "$scene" "$@" ;;
  *) echo "Runner must be blender or python, got '$runner'" >&2; exit 2 ;;
esac
"""


def _run_args(folder: str, batch_args) -> list[str]:
    return ["{{Task.File.Run}}", "{{Param.Runner}}", "{{Param.BlenderExecutable}}",
            "{{Param.PythonExecutable}}", "{{Param.BatchScript}}", "{{Param.SceneFile}}", folder,
            "--", *batch_args]


def job(*, name, scene, output_dir, batch_script, runner, blender, python, first, last, max_chunk,
        overlap, transfer_args, merge_args, stem):
    """(template, parameter values, chunks) of the job. ``transfer_args``: batch arguments
    every chunk shares (objects, parts, settings, rules); ``merge_args``: the merge's own
    (target, result name)."""
    size = plan.balanced_size(last - first + 1, max_chunk)
    pieces = plan.chunks(first, last, size)
    chunk_dir = "{{Param.OutputDir}}/chunks"
    chunk = f"{chunk_dir}/{plan.chunk_stem(stem, '{{Task.Param.Frames}}')}"
    run_file = {"name": "Run", "type": "TEXT", "data": RUN_SCRIPT}
    manifest = "".join(line + "\n" for line in plan.manifest_lines(chunk_dir, stem, pieces))
    values = {"SceneFile": str(scene), "OutputDir": str(output_dir), "BatchScript": str(batch_script),
              "Runner": runner, "BlenderExecutable": blender, "PythonExecutable": python}
    template = {
        "specificationVersion": "jobtemplate-2023-09",
        "extensions": ["TASK_CHUNKING"],
        "name": name,
        "description": f"Contact Shape Transfer batch: frames {first}-{last} in {len(pieces)} chunk(s) of "
                       f"{size} with overlap {overlap}, then a merge (docs/farm.md).",
        "parameterDefinitions": [
            {"name": "SceneFile", "type": "PATH", "objectType": "FILE", "dataFlow": "IN",
             "description": "The .blend with the source, posed source and target."},
            {"name": "OutputDir", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "Where the chunks (chunks/) and the merged result go."},
            {"name": "BatchScript", "type": "PATH", "objectType": "FILE", "dataFlow": "NONE",
             "description": "batch.py inside the extension as installed on the workers."},
            {"name": "Runner", "type": "STRING", "allowedValues": ["blender", "python"],
             "description": "blender: a Blender binary with the extension; python: the bpy module's Python.",
             "default": runner},
            {"name": "BlenderExecutable", "type": "STRING", "minLength": 1,
             "description": "The Blender binary (Runner blender).", "default": blender},
            {"name": "PythonExecutable", "type": "STRING", "minLength": 1,
             "description": "A Python with the bpy module and scipy (Runner python).", "default": python},
        ],
        "steps": [
            {"name": "Transfer",
             "parameterSpace": {"taskParameterDefinitions": [
                 {"name": "Frames", "type": "CHUNK[INT]", "range": plan.range_text(first, last),
                  "chunks": {"defaultTaskCount": size, "rangeConstraint": "CONTIGUOUS"}}]},
             "script": {
                 "embeddedFiles": [run_file],
                 "actions": {"onRun": {"command": "bash", "args": _run_args(chunk_dir, [
                     *transfer_args, "--frames", "{{Task.Param.Frames}}", "--overlap", str(overlap),
                     "--chunk", chunk + ".npz", "--output", chunk + ".blend"])}}}},
            {"name": "Merge",
             "dependencies": [{"dependsOn": "Transfer"}],
             "script": {
                 "embeddedFiles": [run_file, {"name": "Manifest", "type": "TEXT", "data": manifest}],
                 "actions": {"onRun": {"command": "bash", "args": _run_args("{{Param.OutputDir}}", [
                     *merge_args, "--merge-manifest", "{{Task.File.Manifest}}",
                     "--frames", plan.range_text(first, last),
                     "--output", f"{{{{Param.OutputDir}}}}/{stem}.blend"])}}}},
        ],
    }
    return template, values, pieces


def write_bundle(folder, template, values) -> list[pathlib.Path]:
    """template.yaml and parameter_values.yaml (Deadline Cloud's bundle layout) in ``folder``."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = [folder / "template.yaml", folder / "parameter_values.yaml"]
    out[0].write_text(to_yaml(template), encoding="utf-8")
    out[1].write_text(to_yaml({"parameterValues": [{"name": k, "value": v} for k, v in values.items()]}),
                      encoding="utf-8")
    return out


def to_yaml(value, indent: int = 0) -> str:
    """Block-style YAML of dicts, lists, strings, numbers and booleans."""
    return "".join(_lines(value, indent))


def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return json.dumps(v)
    return json.dumps(str(v), ensure_ascii=False)


def _block(text: str, indent: int) -> str:
    pad = " " * indent
    return "|\n" + "".join((pad + ln if ln else "") + "\n" for ln in text.rstrip("\n").split("\n"))


def _inline(v, indent: int):
    """A value after 'key:' or '- ': (text on the same line, following lines)."""
    if isinstance(v, dict) and v:
        return "", list(_lines(v, indent))
    if isinstance(v, list) and v:
        return "", list(_lines(v, indent))
    if isinstance(v, (dict, list)):
        return " {}" if isinstance(v, dict) else " []", []
    if isinstance(v, str) and "\n" in v and not v.strip("\n") == "":
        return " " + _block(v, indent).rstrip("\n"), []
    return " " + _scalar(v), []


def _lines(value, indent):
    pad = " " * indent
    if isinstance(value, dict):
        for k, v in value.items():
            head, rest = _inline(v, indent + 2)
            yield f"{pad}{k}:{head}\n"
            yield from rest
    elif isinstance(value, list):
        for v in value:
            if isinstance(v, dict) and v:
                sub = list(_lines(v, indent + 2))
                yield pad + "- " + sub[0][indent + 2:]
                yield from sub[1:]
            else:
                head, rest = _inline(v, indent + 2)
                yield f"{pad}-{head}\n"
                yield from rest
    else:
        yield pad + _scalar(value) + "\n"
