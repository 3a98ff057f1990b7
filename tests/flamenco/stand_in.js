// SPDX-License-Identifier: GPL-3.0-or-later
//
// A STAND-IN for Flamenco Manager's job-authoring API, to compile a job type under node.
// The real Manager (Go, goja) is not installable here. This provides what a job type script
// sees there — the globals `author.Task(name, type)`, `author.Command(name, parameters)`,
// `task.addCommand`, `task.addDependency`, `job.addTask`, `path.join/basename/dirname/stem`
// and `print` — and records the tasks that compileJob creates, as JSON on stdout. Settings
// that the job gives no value get the setting's `default`, as the Manager does. The job
// type's declaration is checked against Flamenco's OpenAPI schema of job types and settings.
//
// usage: node stand_in.js JOB_TYPE.js SETTINGS.json

"use strict";
const fs = require("fs");
const nodePath = require("path");
const vm = require("vm");

const [scriptFile, settingsFile] = process.argv.slice(2);
const recorded = [];

const author = {
  Task(name, type) {
    if (!String(name).trim() || !String(type).trim()) {
      throw new Error("author.Task(name, type): name and type are required");
    }
    const task = { name, type, commands: [], dependencies: [] };
    return {
      _task: task,
      addCommand(command) { task.commands.push(command); },
      addDependency(other) { task.dependencies.push(other._task.name); },
    };
  },
  Command(name, parameters, ...rest) {
    return { name, parameters, extra: rest };
  },
};

const sandbox = {
  author,
  path: {
    join: (...parts) => nodePath.posix.join(...parts),
    basename: (p) => nodePath.posix.basename(p),
    dirname: (p) => nodePath.posix.dirname(p),
    stem: (p) => nodePath.posix.parse(p).name,
  },
  print: (...args) => process.stderr.write(args.join(" ") + "\n"),
};
vm.createContext(sandbox);
vm.runInContext(fs.readFileSync(scriptFile, "utf8") + "\nthis.JOB_TYPE = JOB_TYPE; this.compileJob = compileJob;",
                sandbox, { filename: scriptFile });

// The job type's declaration, checked against Flamenco's OpenAPI schema of it
// (AvailableJobType: label, settings; AvailableJobSetting and its enums).
const SETTING_KEYS = new Set(["key", "type", "subtype", "choices", "propargs", "description", "default",
                              "eval", "visible", "required", "editable", "label"]);
const TYPES = { string: "string", int32: "number", float: "number", bool: "boolean" };
const SUBTYPES = new Set(["file_path", "dir_path", "file_name", "hashed_file_path"]);
const VISIBILITY = new Set(["visible", "hidden", "submission", "web"]);
const jobType = sandbox.JOB_TYPE;
for (const k of Object.keys(jobType)) {
  if (!["name", "label", "settings"].includes(k)) throw new Error(`JOB_TYPE.${k} is not part of a job type`);
}
const seen = new Set();
for (const def of jobType.settings) {
  for (const k of Object.keys(def)) {
    if (!SETTING_KEYS.has(k)) throw new Error(`setting ${def.key}: unknown field ${k}`);
  }
  if (!def.key || seen.has(def.key)) throw new Error(`setting key missing or repeated: ${def.key}`);
  seen.add(def.key);
  if (!(def.type in TYPES)) throw new Error(`setting ${def.key}: type ${def.type} is not one of ${Object.keys(TYPES)}`);
  if ("default" in def && typeof def.default !== TYPES[def.type]) throw new Error(`setting ${def.key}: default of the wrong type`);
  if (def.subtype !== undefined && (def.type !== "string" || !SUBTYPES.has(def.subtype))) throw new Error(`setting ${def.key}: bad subtype`);
  if (def.choices !== undefined && (def.type !== "string" || !def.choices.includes(def.default ?? def.choices[0]))) throw new Error(`setting ${def.key}: bad choices`);
  if (def.visible !== undefined && !VISIBILITY.has(def.visible)) throw new Error(`setting ${def.key}: visible must be one of ${[...VISIBILITY]}`);
}

const given = JSON.parse(fs.readFileSync(settingsFile, "utf8"));
const settings = {};
for (const def of sandbox.JOB_TYPE.settings) {
  if (def.key in given) settings[def.key] = given[def.key];
  else if ("default" in def) settings[def.key] = def.default;
  else if (def.required) throw new Error(`setting ${def.key} is required`);
}
const job = {
  name: "test job", settings, created: new Date(0),
  addTask(task) { recorded.push(task._task); },
};
sandbox.compileJob(job);
process.stdout.write(JSON.stringify({ job_type: sandbox.JOB_TYPE, tasks: recorded }, null, 1));
