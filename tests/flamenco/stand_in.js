// SPDX-License-Identifier: GPL-3.0-or-later
//
// A STAND-IN for Flamenco Manager's job-authoring API, to compile a job type under node.
// The real Manager (Go, goja) is not installable here. This provides what a job type script
// sees there — the globals `author.Task(name, type)`, `author.Command(name, parameters)`,
// `task.addCommand`, `task.addDependency`, `job.addTask`, `path.join/basename/dirname/stem`
// and `print` — and records the tasks that compileJob creates, as JSON on stdout. Settings
// that the job gives no value get the setting's `default`, as the Manager does.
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
