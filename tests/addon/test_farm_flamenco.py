"""The Flamenco job type (tools/farm/flamenco/sssr.js): its settings evaluate in Blender as the
Flamenco add-on evaluates them, its compileJob makes one `blender-render` task per chunk (with the
Manager's {blender} {blenderArgs}) and a preview-video task after them, and the tasks' commands,
run as a Worker runs them, give a single run's frames with a "Saved:" line per finished frame
(what the Worker sends to the web interface as the last rendered image).

Stand-ins: a Flamenco Manager cannot be installed here, so compileJob runs under node against a
small stand-in of the documented job-compiler API (`author.Task(name, type)` with `addCommand` and
`addDependency`, `author.Command(type, parameters)`, `job.addTask`, `job.settings`,
`frameChunker(frames, size)`, `path`, `print`); the settings' `eval` run in bpy with the names the
Flamenco add-on gives them (bpy, C, jobname, Path, abspath, last_n_dir_parts, settings); `{blender}`
is tests/support/blender_standin.py, which runs the installed extension's `-c sssr` command as
Blender does. What a real Manager adds: the queue, the Workers, the upload of the last rendered
image and ffmpeg for the video.
"""
from __future__ import annotations

import glob
import json
import re
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest

from sssr_addon import chunks
from tests.support import HANG_GUARD_S, ROOT
from tests.support.batch_runs import batch, read_exr, subprocess_env
from tests.support.blender_standin import build_extension_zip, home_env, install_standin

JOB_TYPE = ROOT / "tools" / "farm" / "flamenco" / "sssr.js"
DEMO = ROOT / "demo.blend"
BLENDER_ARGS = "-b -y"  # the Manager's default {blenderArgs}
SAVED = re.compile(r"^Saved: '(.*)'")  # the Worker's regexpFileSaved (internal/worker/command_blender.go)

HARNESS = r"""
const fs = require("fs"), vm = require("vm"), nodePath = require("path");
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
  Task: (name, type) => ({ name, type, commands: [], dependencies: [],
                           addCommand(c) { this.commands.push(c); }, addDependency(t) { this.dependencies.push(t.name); } }),
  Command: (type, parameters) => ({ type, parameters }),
};
const path = { join: nodePath.join, dirname: nodePath.dirname, basename: (p) => nodePath.basename(p),
               stem: (p) => nodePath.basename(p, nodePath.extname(p)) };
const job = { settings: JSON.parse(process.argv[3]), addTask: (t) => tasks.push(t) };
const ctx = { author, frameChunker, job, path, print: () => {} };
vm.createContext(ctx);
vm.runInContext(fs.readFileSync(process.argv[2], "utf8") + "\nthis.JOB_TYPE = JOB_TYPE; this.compileJob = compileJob;", ctx);
let error = null;
try { ctx.compileJob(job); } catch (e) { error = String(e); }
console.log(JSON.stringify({ jobType: ctx.JOB_TYPE, error,
  tasks: tasks.map(t => ({ name: t.name, type: t.type, commands: t.commands, dependencies: t.dependencies })) }));
"""

# The Flamenco add-on's evaluation of a job type's settings (job_types_propgroup.py: locals()).
EVAL = r"""
import json, os, sys
from pathlib import Path
import bpy
job_type, blend = json.loads(sys.argv[1]), sys.argv[2]
bpy.ops.wm.open_mainfile(filepath=blend, load_ui=False)
settings = type("Settings", (), {})()
for s in job_type["settings"]:
    if "default" in s:
        setattr(settings, s["key"], s["default"])
names = {"bpy": bpy, "C": bpy.context, "jobname": "sssr-test", "Path": Path,
         "abspath": lambda p: Path(os.path.abspath(bpy.path.abspath(str(p)))),  # a Path, as the add-on's
         "last_n_dir_parts": lambda n, p=None: Path(p or bpy.data.filepath).parent.parts[-n:] if n else "",
         "settings": settings}
for s in job_type["settings"]:
    if "eval" in s:
        setattr(settings, s["key"], eval(s["eval"], {}, names))
print(json.dumps(dict(vars(settings), blendfile=blend)))
"""

SETTINGS = {"frames": "1-6", "chunk_size": 2, "output_dir": "/shots/a/sssr", "preset": "high", "preroll": -1,
            "samples": 16, "resolution": "50%", "render_output_path": "/shots/a/render/a_####",
            "blendfile": "/shots/a.flamenco.blend", "fps": 24.0, "format": "PNG", "image_file_extension": ".png"}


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


def _worker_argv(cmd, blender):
    """What a Worker runs for a blender-render command (command_blender.go: exe, shlex(exeArgs),
    argsBefore, the blendfile when not empty, args)."""
    p = cmd["parameters"]
    exe = blender if p["exe"] == "{blender}" else p["exe"]
    exe_args = BLENDER_ARGS if p["exeArgs"] == "{blenderArgs}" else p["exeArgs"]
    return [exe, *shlex.split(exe_args), *p["argsBefore"], *([p["blendfile"]] if p["blendfile"] else []), *p["args"]]


def test_job_type_compiles_one_blender_render_task_per_chunk_and_a_video(tmp_path):
    out = _compile(tmp_path, SETTINGS)
    assert out["error"] is None
    render = [t for t in out["tasks"] if t["type"] == "blender"]
    assert [t["name"] for t in render] == ["sssr-1-2", "sssr-3-4", "sssr-5-6"]
    for t, chunk in zip(render, ("1-2", "3-4", "5-6")):
        (cmd,) = t["commands"]
        assert cmd["type"] == "blender-render"
        p = cmd["parameters"]
        assert (p["exe"], p["exeArgs"], p["argsBefore"], p["blendfile"]) == ("{blender}", "{blenderArgs}", [], "")
        assert p["args"] == ["-c", "sssr", "render", "/shots/a.flamenco.blend", "--frames", chunk,
                             "--out", "/shots/a/sssr", "--scene-output", "--render-output", "/shots/a/render/a_####",
                             "--preset", "high", "--resolution", "50%", "--samples", "16", "--preroll", "-1"]
    (video,) = [t for t in out["tasks"] if t["type"] == "ffmpeg"]
    assert out["tasks"][-1]["name"] == "preview-video"
    assert video["dependencies"] == [t["name"] for t in render]
    (cmd,) = video["commands"]
    assert cmd["type"] == "frames-to-video"
    assert cmd["parameters"]["inputGlob"] == "/shots/a/render/a_*.png"
    assert cmd["parameters"]["outputFile"] == "/shots/a/render/a-sssr-1-6.mp4"
    keys = {s["key"]: s for s in out["jobType"]["settings"]}
    from core.config import PRESETS, preset
    assert keys["preset"]["choices"] == list(PRESETS)  # the core's presets, in its order
    assert keys["chunk_size"]["default"] == chunks.default_chunk(preset(keys["preset"]["default"]))


def test_job_type_makes_no_video_of_exr_frames_and_refuses_a_job_without_its_scene(tmp_path):
    out = _compile(tmp_path, dict(SETTINGS, format="OPEN_EXR", image_file_extension=".exr"))
    assert out["error"] is None and [t["type"] for t in out["tasks"]] == ["blender"] * 3
    out = _compile(tmp_path, dict(SETTINGS, blendfile=""))
    assert out["tasks"] == [] and "required" in out["error"]


def _png(path):
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im)


@pytest.mark.blender  # renders demo.blend with Cycles, as a single run and as the job's tasks
def test_tasks_run_as_a_worker_runs_them_equal_a_single_run(tmp_path):
    ref, frames_dir = tmp_path / "ref", tmp_path / "frames"
    r = batch(DEMO, ref, args=["--frames", "1-4", "--resolution", "64x36", "--samples", "4",
                               "--render-output", str(tmp_path / "ref_frames" / "f_####")])
    assert r.returncode == 0, r.stderr
    job_type = _compile(tmp_path, SETTINGS)["jobType"]
    r = subprocess.run([sys.executable, "-c", EVAL, json.dumps(job_type), str(DEMO)], capture_output=True, text=True,
                       env=subprocess_env(), timeout=HANG_GUARD_S)
    assert r.returncode == 0, r.stderr[-3000:]
    settings = json.loads(r.stdout.strip().splitlines()[-1])
    assert settings["frames"] == "1-12" and settings["format"] == "PNG" and settings["fps"] == 24
    assert settings["render_output_path"] == "/tmp/"  # demo.blend's Output path, absolute, a folder still
    assert settings["output_dir"] == "/tmp/sssr"  # beside the finished frames
    settings.update(frames="1-4", chunk_size=2, resolution="64x36", samples=4, output_dir=str(tmp_path / "sssr"),
                    render_output_path=str(frames_dir / "sssr_####"))
    out = _compile(tmp_path, settings)
    assert out["error"] is None, out["error"]

    # a Worker whose Blender has the extension installed (as docs/farm.md says: before the job)
    blender = install_standin(tmp_path / "bin")
    env = home_env(tmp_path / "home", subprocess_env())
    r = subprocess.run([str(blender), "-c", "extension", "install-file", "-r", "user_default", "-e",
                        str(build_extension_zip(tmp_path / "ext"))], capture_output=True, text=True, env=env,
                       timeout=HANG_GUARD_S)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    saved = []
    for task in (t for t in out["tasks"] if t["type"] == "blender"):
        (cmd,) = task["commands"]
        r = subprocess.run(_worker_argv(cmd, str(blender)), capture_output=True, text=True, env=env,
                           timeout=HANG_GUARD_S)
        assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
        assert "runs bl_ext.user_default.sssr (" + str(tmp_path / "home") in r.stderr, r.stderr[-2000:]
        saved += [m.group(1) for m in map(SAVED.match, r.stdout.splitlines()) if m]
    assert saved == [str(frames_dir / f"sssr_{f:04d}.png") for f in range(1, 5)]
    for f in range(1, 5):
        a, b = read_exr(ref / f"frame_{f:04d}.sssr.exr"), read_exr(tmp_path / "sssr" / f"frame_{f:04d}.sssr.exr")
        assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a), f"frame {f} differs from one run"
        # the pixels (the files' metadata carries each run's own render time)
        assert np.array_equal(_png(frames_dir / f"sssr_{f:04d}.png"), _png(tmp_path / "ref_frames" / f"f_{f:04d}.png"))
    (video,) = [t for t in out["tasks"] if t["type"] == "ffmpeg"]
    assert sorted(glob.glob(video["commands"][0]["parameters"]["inputGlob"])) == saved  # the video's frames
