"""The Open Job Description template (tools/farm/openjd/sssr.template.yaml): it passes `openjd check`,
and `openjd run` runs it locally, chunk by chunk, giving a single run's frames.

Stand-in: the template's tasks call `blender -c sssr render ...`; no Blender executable is installed
here (only the bpy module), so BlenderExecutable points at a small script that does what Blender's
`-c sssr` does: it calls the extension's registered command, sssr_addon.cli_command, with the
arguments after `-c sssr` (the command's registration is tested in the installed extension,
tests/addon/test_addon.py). What a real farm adds: the workers, the shared folder and a queue; the
template, its chunking and the commands are the same.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from tests.support import HANG_GUARD_S, ROOT
from tests.support.batch_runs import batch, read_exr, subprocess_env, visible_files

pytestmark = pytest.mark.blender
TEMPLATE = ROOT / "tools" / "farm" / "openjd" / "sssr.template.yaml"
OPENJD = [sys.executable, "-m", "openjd"]
DEMO = ROOT / "demo.blend"

SHIM = """#!{python}
# stands in for `blender` on a farm worker: `blender -c sssr ARGS` runs the extension's command
import sys
sys.path.insert(0, {root!r})
args = sys.argv[1:]
if args[:2] != ["-c", "sssr"]:
    sys.exit("this stand-in only runs 'blender -c sssr ...'")
from sssr_addon import cli_command
sys.exit(cli_command(args[2:]))
"""


def _openjd(*args, env=None):
    return subprocess.run([*OPENJD, *args], cwd=ROOT, capture_output=True, text=True, timeout=HANG_GUARD_S,
                          env=env or subprocess_env())


def test_template_passes_openjd_check():
    r = _openjd("check", str(TEMPLATE))
    assert r.returncode == 0 and "passes validation" in r.stdout, r.stdout + r.stderr


def test_openjd_run_in_chunks_equals_a_single_run(tmp_path):
    ref, out = tmp_path / "ref", tmp_path / "farm"
    r = batch(DEMO, ref, args=["--frames", "1-6", "--resolution", "64x36", "--samples", "4"])
    assert r.returncode == 0, r.stderr
    shim = tmp_path / "blender"
    shim.write_text(SHIM.format(python=sys.executable, root=str(ROOT)))
    shim.chmod(0o755)
    r = _openjd("run", str(TEMPLATE), "-p", f"SceneFile={DEMO}", "-p", "Frames=1-6", "-p", "ChunkSize=2",
                "-p", f"OutputDir={out}", "-p", "Resolution=64x36", "-p", "Samples=4",
                "-p", f"BlenderExecutable={shim}")
    assert r.returncode == 0, (r.stdout + r.stderr)[-4000:]
    log = r.stdout + r.stderr
    assert log.count("SSSR batch:") == 3, log[-4000:]  # three chunks of two frames, one task each
    assert "--frames 3-4" in log or "frames 3-4" in log, log[-4000:]
    names = [p.relative_to(out) for p in visible_files(out) if p.name != "batch-report.json"]
    assert names == [p.relative_to(ref) for p in visible_files(ref) if p.name != "batch-report.json"]
    for f in range(1, 7):
        a, b = read_exr(ref / f"frame_{f:04d}.sssr.exr"), read_exr(out / f"frame_{f:04d}.sssr.exr")
        assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a), f"frame {f} differs from one run"
    assert not [p.name for p in out.rglob("*") if p.name.startswith(".")]
    assert os.path.isfile(out / "batch-report.json")
