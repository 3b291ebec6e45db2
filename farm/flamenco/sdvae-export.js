// SPDX-License-Identifier: GPL-3.0-or-later
// Flamenco 3 custom job type: SDVAE batch export of a .blend, one task per chunk of frames, each running
//   {blender} -b -y FILE --python-exit-code 2 --python <sdvae>/scripts/farm_export.py -- --frames A-B --out DIR ...
// on a worker whose Blender has the SDVAE extension installed. Install: copy this file into the Manager's
// `scripts/` folder and restart it; in Blender, Flamenco's add-on then offers "SDVAE Batch Export".
// Chunks are contiguous ranges (the export's --frames A-B) and write disjoint files into one output folder; a
// requeued task skips what verifies against OUT/manifest/ and redoes the rest.

const JOB_TYPE = {
  label: "SDVAE Batch Export",
  description: "Export SDVAE detail maps, normal maps, detailed meshes and renders, frame by frame",
  settings: [
    { key: "blendfile", type: "string", required: true, visible: false,
      description: "Path of the .blend to export (set by the add-on)" },
    { key: "frames", type: "string", required: true, eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
      evalInfo: { showLinkButton: true, description: "Scene frame range" },
      description: "Frames to export: 'A-B', or several ranges '1-10, 20-30' (each is chunked on its own)" },
    { key: "chunk_size", type: "int32", default: 16, description: "Frames per task (one Blender start per task)" },
    { key: "output_dir", type: "string", subtype: "dir_path", required: true,
      eval: "str(Path(abspath('//'), 'sdvae_export'))", description: "Folder of the outputs" },
    { key: "what", type: "string", default: "maps,normals",
      description: "Comma-separated outputs: maps, normals, wrinkle-set, mesh, render" },
    { key: "mesh_format", type: "string", default: "obj", choices: ["obj", "abc", "usd"],
      description: "obj: one file per frame; abc/usd: one cache per task" },
    { key: "sdvae_script", type: "string", default: "{sdvae}/scripts/farm_export.py", visible: false,
      description: "scripts/farm_export.py of the SDVAE checkout on the workers ({sdvae}: a two-way variable)" },
    { key: "blender_cmd", type: "string", default: "{blender}", visible: false },
  ],
};

// Contiguous chunks of at most `size` frames: "1-10, 20-25" with size 4 -> "1-4", "5-8", "9-10", "20-23", "24-25".
function sdvaeChunks(frames, size) {
  if (!(size >= 1)) throw `chunk_size must be a whole number >= 1, got ${size}`;
  const chunks = [];
  for (const part of String(frames).split(",")) {
    const text = part.trim();
    const m = /^(-?\d+)(?:\s*-\s*(-?\d+))?$/.exec(text);
    if (!m) throw `frame range '${text}' is not of the form A-B (e.g. 1-48) or a single frame`;
    const first = parseInt(m[1], 10);
    const last = m[2] === undefined ? first : parseInt(m[2], 10);
    if (first > last) throw `frame range '${text}' starts after it ends: give A-B with A <= B`;
    for (let a = first; a <= last; a += size) {
      const b = Math.min(a + size - 1, last);
      chunks.push(a === b ? `${a}` : `${a}-${b}`);
    }
  }
  return chunks;
}

function compileJob(job) {
  const s = job.settings;
  for (const chunk of sdvaeChunks(s.frames, s.chunk_size)) {
    const task = author.Task(`sdvae-export-${chunk}`, "blender");
    const args = ["--python-exit-code", "2", "--python", s.sdvae_script, "--",
      "--frames", chunk, "--out", s.output_dir, "--what", s.what, "--mesh-format", s.mesh_format];
    task.addCommand(author.Command("blender-render", {
      exe: s.blender_cmd,
      exeArgs: "{blenderArgs}",
      argsBefore: [],
      blendfile: s.blendfile,
      args: args,
    }));
    job.addTask(task);
  }
}
