"""The kernels prepared in the background when the add-on is enabled in the UI (warmup.py): the
thread runs the core's warm-up once, the panel's line follows it, and a run after it finds every
kernel ready. In background mode (here) enabling the add-on starts nothing."""
from __future__ import annotations

import json
import subprocess
import textwrap
import time

import pytest

from tests.support import HANG_GUARD_S, ROOT
from tests.support.batch_runs import PY
from tests.support.batch_runs import subprocess_env as _env

pytestmark = pytest.mark.blender

SCRIPT = textwrap.dedent("""
    import json, sys, time
    import bpy, sssr_addon
    from sssr_addon import warmup, core_bridge
    sssr_addon.register()
    res = {"started_in_background": warmup._thread is not None}
    t = warmup.start()
    res["second_start"] = warmup.start() is None
    lines = set()
    while t.is_alive():
        lines.add(warmup.status_line()); time.sleep(0.02)
    t.join()
    res["lines"] = sorted(l for l in lines if l)
    res["status"] = dict(warmup.status)
    res["line_after"] = warmup.status_line()
    # a run after it: every kernel is ready (nothing compiles, the warm-up is quick)
    cfg = core_bridge.core_module("config").preset("balanced", backend="cpu")
    compiled = []
    t0 = time.perf_counter()
    core_bridge.core_module("pipeline").warm_up(cfg, lambda k, name: compiled.append(name))
    res["second_warm_up"] = {"compiled": compiled, "seconds": time.perf_counter() - t0}
    print("RESULT " + json.dumps(res))
""")


def test_the_kernels_are_prepared_in_the_background_once():
    r = subprocess.run([PY, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, env=_env(), timeout=HANG_GUARD_S)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert r.returncode == 0 and line, (r.stdout + r.stderr)[-3000:]
    res = json.loads(line[len("RESULT "):])
    assert not res["started_in_background"]  # blender -b, the bpy module: the run prepares them itself
    assert res["second_start"]  # one warm-up per session
    st = res["status"]
    assert st["done"] and not st["running"] and st["error"] == "" and st["seconds"] is not None, st
    assert all(line.startswith("Preparing SSSR kernels") for line in res["lines"]), res["lines"]
    assert res["line_after"] == ""
    assert res["second_warm_up"]["compiled"] == [], res["second_warm_up"]


BATCH_SCRIPT = textwrap.dedent("""
    import json, sys, time
    from sssr_addon import batch, warmup, job as jobmod
    times = {}
    def slow_warm_up(preset):  # the warm-up of an empty kernel cache, as the batch sees it
        times["warm_start"] = time.perf_counter()
        time.sleep(float(sys.argv[1]))
        warmup.status.update(running=False, done=True, kernels=3, kernel="x", seconds=float(sys.argv[1]))
        times["warm_end"] = time.perf_counter()
    warmup._run = slow_warm_up
    run_core = jobmod.Job.run_core
    def timed_run_core(self, *a, **k):
        times["core_start"] = time.perf_counter()
        return run_core(self, *a, **k)
    jobmod.Job.run_core = timed_run_core
    render = jobmod.Job.render_frame
    def timed_render(self, f):
        out = render(self, f)
        times.setdefault("first_render_end", time.perf_counter())
        return out
    jobmod.Job.render_frame = timed_render
    status = batch.main(sys.argv[2:])
    print("RESULT " + json.dumps({"status": status, "times": times, "started": warmup._thread is not None}), flush=True)
    batch.leave(status)
""")


def _batch_with_slow_warm_up(out, seconds, wait=True):
    from tests.support.batch_runs import BATCH_ARGS
    cmd = [PY, "-c", BATCH_SCRIPT, str(seconds), str(ROOT / "demo.blend"), "--out", str(out), *BATCH_ARGS]
    if not wait:
        return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=_env(), timeout=HANG_GUARD_S)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert r.returncode == 0 and line, (r.stdout + r.stderr)[-3000:]
    return json.loads(line[len("RESULT "):]), r.stdout


def test_the_batch_prepares_the_kernels_while_cycles_renders(tmp_path):
    """The batch starts the warm-up before its first render and runs the core only after it; a
    second run with every frame complete renders nothing and starts none; an interrupt during
    the renders does not wait for it (main returns 130 at once, before the interrupt watcher's
    hard exit)."""
    res, out = _batch_with_slow_warm_up(tmp_path / "o", 2.0)
    t = res["times"]
    assert res["status"] == 0 and res["started"]
    assert t["warm_start"] < t["first_render_end"], t  # beside the renders, not after them
    assert t["warm_end"] <= t["core_start"], t  # the core waits for the kernels
    assert "SSSR kernels: 3 compiled beside the renders in 2.0 s" in out
    res, _ = _batch_with_slow_warm_up(tmp_path / "o", 2.0)
    assert res["status"] == 0 and not res["started"] and "warm_start" not in res["times"]
    import signal
    from sssr_addon.interrupts import GRACE_S
    proc = _batch_with_slow_warm_up(tmp_path / "o2", 300.0, wait=False)
    deadline = time.time() + HANG_GUARD_S
    while not (tmp_path / "o2" / "passes").is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=HANG_GUARD_S)
    assert proc.returncode == 130 and time.perf_counter() - t0 < GRACE_S + 3.0, err
    # the job unwound and main returned (the watcher's hard exit after GRACE_S would print no result)
    assert '"status": 130' in out, out + err
