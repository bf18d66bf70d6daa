"""The Flamenco job type (tools/farm/flamenco/sssr.js) compiles a job into one task per chunk, each
running `blender -c sssr render` on its frames.

Stand-in: a Flamenco Manager cannot be installed here, so the job type's compileJob runs under
node against a small stand-in of the documented job-compiler API: `author.Task(name, type)` with
`addCommand`, `author.Command(type, parameters)`, `job.addTask`, `job.settings`, and
`frameChunker(frames, size)` (the Manager's chunker: frame ranges to contiguous chunk strings). What
a real Manager adds: the settings' `eval` run by the Flamenco add-on in Blender at submission, the
`{blender}` variable resolved per Worker platform, the task queue and the Workers.
"""
from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from tests.support import HANG_GUARD_S, ROOT

JOB_TYPE = ROOT / "tools" / "farm" / "flamenco" / "sssr.js"

HARNESS = r"""
const fs = require("fs"), vm = require("vm");
const tasks = [];
function frameChunker(frames, size) {            // stand-in for the Manager's chunker
  const all = [];
  for (const part of String(frames).split(",")) {
    const [a, b] = part.split("-").map(Number);
    for (let f = a; f <= (isNaN(b) ? a : b); f++) all.push(f);
  }
  const out = [];
  for (let i = 0; i < all.length; i += size) {
    const c = all.slice(i, i + size);
    out.push(c.length > 1 ? `${c[0]}-${c[c.length - 1]}` : `${c[0]}`);
  }
  return out;
}
const author = {                                  // stand-in for the Manager's `author` API
  Task: (name, type) => { const t = { name, type, commands: [], addCommand(c) { this.commands.push(c); } }; return t; },
  Command: (type, parameters) => ({ type, parameters }),
};
const job = { settings: JSON.parse(process.argv[3]), addTask: (t) => tasks.push(t) };
const ctx = { author, frameChunker, job };
vm.createContext(ctx);
vm.runInContext(fs.readFileSync(process.argv[2], "utf8") + "\nthis.JOB_TYPE = JOB_TYPE; this.compileJob = compileJob;", ctx);
let error = null;
try { ctx.compileJob(job); } catch (e) { error = String(e); }
console.log(JSON.stringify({ jobType: ctx.JOB_TYPE, tasks: tasks.map(t => ({ name: t.name, type: t.type, commands: t.commands })), error }));
"""


def _compile(tmp_path, settings):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (the Flamenco job type is JavaScript)")
    harness = tmp_path / "harness.js"
    harness.write_text(HARNESS)
    r = subprocess.run([node, str(harness), str(JOB_TYPE), json.dumps(settings)], capture_output=True, text=True,
                       timeout=HANG_GUARD_S)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_job_type_compiles_one_task_per_chunk(tmp_path):
    settings = {"frames": "1-6", "chunk_size": 2, "output_dir": "/shots/a/sssr", "preset": "high", "preroll": -1,
                "blendfile": "/shots/a.blend"}
    out = _compile(tmp_path, settings)
    assert out["error"] is None
    assert [t["name"] for t in out["tasks"]] == ["sssr-1-2", "sssr-3-4", "sssr-5-6"]
    for t, chunk in zip(out["tasks"], ("1-2", "3-4", "5-6")):
        (cmd,) = t["commands"]
        assert cmd["type"] == "exec" and cmd["parameters"]["exe"] == "{blender}"
        assert cmd["parameters"]["args"] == ["-c", "sssr", "render", "/shots/a.blend", "--frames", chunk,
                                             "--out", "/shots/a/sssr", "--preset", "high", "--preroll", "-1"]
    keys = {s["key"]: s for s in out["jobType"]["settings"]}
    assert set(keys) >= {"frames", "chunk_size", "output_dir", "preset", "preroll", "blendfile"}
    assert "frame_start" in keys["frames"]["eval"] and "render.filepath" in keys["output_dir"]["eval"]
    from core.config import PRESETS
    assert keys["preset"]["choices"] == list(PRESETS)  # the core's presets, in its order


def test_job_type_refuses_a_job_without_its_scene(tmp_path):
    out = _compile(tmp_path, {"frames": "1-6", "chunk_size": 2, "output_dir": "/o", "preset": "fast", "preroll": 0,
                              "blendfile": ""})
    assert out["tasks"] == [] and "required" in out["error"]
