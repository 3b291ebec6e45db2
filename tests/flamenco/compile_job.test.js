// node --test tests/flamenco: Flamenco's job-compiler API stood in for by a small `author` object (Task,
// Command, job.addTask); the job type must compile into one blender-render command per contiguous chunk.
const test = require("node:test");
const assert = require("node:assert/strict");
const fs = require("node:fs");
const path = require("node:path");
const vm = require("node:vm");

const SOURCE = path.join(__dirname, "..", "..", "farm", "flamenco", "sdvae-export.js");

// Arrays made inside the vm context have that context's prototypes: compare plain copies.
const plain = (x) => JSON.parse(JSON.stringify(x));

function load() {
  const author = {
    Task: (name, type) => ({ name, type, commands: [], addCommand(c) { this.commands.push(c); } }),
    Command: (name, parameters) => ({ name, parameters }),
  };
  const context = vm.createContext({ author, print: () => {} });
  vm.runInContext(fs.readFileSync(SOURCE, "utf8") + "\n;this.JOB_TYPE = JOB_TYPE;", context);
  return context;
}

function compile(settings) {
  const ctx = load();
  const defaults = Object.fromEntries(ctx.JOB_TYPE.settings.filter((s) => "default" in s).map((s) => [s.key, s.default]));
  const job = { settings: { ...defaults, ...settings }, tasks: [], addTask(t) { this.tasks.push(t); } };
  ctx.compileJob(job);
  return job.tasks;
}

test("JOB_TYPE declares the export's settings", () => {
  const keys = load().JOB_TYPE.settings.map((s) => s.key);
  assert.deepEqual(plain(keys), ["blendfile", "frames", "chunk_size", "output_dir", "what", "mesh_format", "sdvae_script", "blender_cmd"]);
});

test("one blender-render task per chunk, calling farm_export.py with the chunk's frames", () => {
  const tasks = compile({ blendfile: "/proj/shot.blend", frames: "1-48", chunk_size: 16, output_dir: "/out/shot" });
  assert.deepEqual(plain(tasks.map((t) => t.name)), ["sdvae-export-1-16", "sdvae-export-17-32", "sdvae-export-33-48"]);
  for (const t of tasks) {
    assert.equal(t.type, "blender");
    assert.equal(t.commands.length, 1);
    const c = t.commands[0];
    assert.equal(c.name, "blender-render");
    assert.equal(c.parameters.exe, "{blender}");
    assert.equal(c.parameters.blendfile, "/proj/shot.blend");
  }
  assert.deepEqual(plain(tasks[1].commands[0].parameters.args), [
    "--python-exit-code", "2", "--python", "{sdvae}/scripts/farm_export.py", "--",
    "--frames", "17-32", "--out", "/out/shot", "--what", "maps,normals", "--mesh-format", "obj",
  ]);
});

test("several ranges are chunked each on its own; the last chunk is shorter; a single frame stays one", () => {
  const tasks = compile({ blendfile: "b.blend", frames: "1-10, 20-25,40", chunk_size: 4, output_dir: "o", what: "mesh", mesh_format: "abc" });
  const frames = tasks.map((t) => t.commands[0].parameters.args[6]);
  assert.deepEqual(plain(frames), ["1-4", "5-8", "9-10", "20-23", "24-25", "40"]);
  assert.deepEqual(plain(tasks[0].commands[0].parameters.args.slice(-4)), ["--what", "mesh", "--mesh-format", "abc"]);
});

test("bad frames or chunk size are refused with a message", () => {
  assert.throws(() => compile({ blendfile: "b", frames: "10-1", chunk_size: 4, output_dir: "o" }), /starts after it ends/);
  assert.throws(() => compile({ blendfile: "b", frames: "1-10:2", chunk_size: 4, output_dir: "o" }), /not of the form A-B/);
  assert.throws(() => compile({ blendfile: "b", frames: "1-10", chunk_size: 0, output_dir: "o" }), /chunk_size/);
});
