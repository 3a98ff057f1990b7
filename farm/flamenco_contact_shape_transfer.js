// SPDX-License-Identifier: GPL-3.0-or-later
//
// Contact Shape Transfer as a Flamenco job type: frame chunks, then a merge.
//
// Install: copy this file into the `scripts` folder next to the Flamenco Manager
// executable and restart the Manager (docs/farm.md). Every chunk task runs the batch
// (batch.py of the extension, as installed on the workers) on its frames with the job's
// overlap and writes its chunk file into <output_dir>/chunks; the merge task depends on
// all of them and merges exactly those files (listed on its command line, never a glob).
// The chunks are the same as the Open Job Description job's (batch.py --write-job openjd):
// as few as `chunk_size` allows, of equal size but the last.

const JOB_TYPE = {
  label: "Contact Shape Transfer",
  settings: [
    { key: "blendfile", type: "string", required: true, visible: "hidden",
      description: "The .blend with the source, posed source and target" },
    { key: "frames", type: "string", required: true, eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
      description: "Inclusive frame range, 'first-last'" },
    { key: "chunk_size", type: "int32", default: 10, propargs: { min: 1 },
      description: "Most frames one task solves (balanced down to equal chunks)" },
    { key: "overlap", type: "int32", default: 8, propargs: { min: 0 },
      description: "Frames solved before and after each chunk (not written), for the merge" },
    { key: "source", type: "string", required: true, description: "Source object (standard pose)" },
    { key: "posed_source", type: "string", default: "", description: "Posed source object (default: the source)" },
    { key: "target", type: "string", required: true, description: "Target object (standard pose)" },
    { key: "batch_args", type: "string", default: "",
      description: "Further batch.py options, words separated by spaces (e.g. --drop *:ground --max-iterations 50)" },
    { key: "output_dir", type: "string", subtype: "dir_path", required: true,
      description: "Folder of the merged result; the chunks go to its chunks/ folder" },
    { key: "result_stem", type: "string", default: "result",
      description: "File name of the merged result, without .blend" },
    { key: "batch_script", type: "string", required: true,
      description: "batch.py inside the extension as installed on the workers" },
    { key: "runner", type: "string", default: "blender", choices: ["blender", "python"],
      description: "blender: Flamenco's Blender with the extension; python: the bpy module's Python" },
    { key: "python_exe", type: "string", default: "python3",
      description: "A Python with the bpy module and scipy (runner python)" },
  ],
};

function compileJob(job) {
  const s = job.settings;
  const [first, last] = parseRange(s.frames);
  const size = balancedSize(last - first + 1, s.chunk_size);
  const chunkDir = path.join(s.output_dir, "chunks");
  const shared = ["--source", s.source]
    .concat(s.posed_source ? ["--posed-source", s.posed_source] : [])
    .concat(["--target", s.target])
    .concat(words(s.batch_args));

  const chunkFiles = [];
  const transfers = [];
  for (let lo = first; lo <= last; lo += size) {
    const hi = Math.min(lo + size - 1, last);
    const frames = `${lo}-${hi}`;
    const stem = path.join(chunkDir, `${s.result_stem}_${frames}`);
    chunkFiles.push(`${stem}.npz`);
    const task = author.Task(`transfer-${frames}`, taskType(s));
    task.addCommand(makeDirectory(chunkDir));
    task.addCommand(batchCommand(s, shared.concat([
      "--frames", frames, "--overlap", `${s.overlap}`, "--chunk", `${stem}.npz`, "--output", `${stem}.blend`,
    ]), hi - lo + 1));
    job.addTask(task);
    transfers.push(task);
  }

  const merge = author.Task("merge", taskType(s));
  merge.addCommand(batchCommand(s, ["--target", s.target, "--merge"].concat(chunkFiles).concat([
    "--frames", `${first}-${last}`, "--output", path.join(s.output_dir, `${s.result_stem}.blend`),
  ]), 1));
  for (const t of transfers) {
    merge.addDependency(t);
  }
  job.addTask(merge);
}

// 'a-b', 'a..b' or 'a' -> [a, b]
function parseRange(text) {
  const m = String(text).trim().match(/^(-?\d+)\s*(?:(?:-|\.\.|:)\s*(-?\d+))?$/);
  if (!m) {
    throw `frames must be a range 'first-last', got "${text}"`;
  }
  const lo = parseInt(m[1], 10);
  const hi = m[2] === undefined ? lo : parseInt(m[2], 10);
  if (hi < lo) {
    throw `frames "${text}" is an empty range`;
  }
  return [lo, hi];
}

// Frames per chunk: as few chunks as maxSize allows, all equal but the last (farm/plan.py).
function balancedSize(count, maxSize) {
  if (!(maxSize >= 1)) {
    throw `chunk_size must be at least 1, got ${maxSize}`;
  }
  const chunks = Math.ceil(count / maxSize);
  return Math.ceil(count / chunks);
}

function words(text) {
  return String(text || "").split(/\s+/).filter((w) => w.length > 0);
}

function taskType(s) {
  return s.runner === "python" ? "misc" : "blender";
}

function makeDirectory(dir) {
  return author.Command("exec", { exe: "mkdir", args: ["-p", dir] });
}

// The batch with Flamenco's Blender (`{blender} {blenderArgs} scene --python batch.py -- ...`)
// or with the bpy module's Python (`python batch.py scene ...`).
function batchCommand(s, batchArgs, frameCount) {
  if (s.runner === "python") {
    return author.Command("exec", { exe: s.python_exe, args: [s.batch_script, s.blendfile].concat(batchArgs) });
  }
  if (s.runner !== "blender") {
    throw `runner must be blender or python, got "${s.runner}"`;
  }
  return author.Command("blender-render", {
    exe: "{blender}",
    exeArgs: "{blenderArgs}",
    argsBefore: [],
    blendfile: s.blendfile,
    args: ["--python-exit-code", "1", "--python", s.batch_script, "--"].concat(batchArgs),
  }, frameCount);
}
