"""Cold Numba compile of the core, kernel by kernel: what a user waits for on a fresh machine.

    python -m tools.compile_times [--width 64 --height 36 --frames 3] [--json FILE]

Runs a whole sequence (frames of a slow camera move over the analytic demo layout, so every stage
runs, the temporal one with reprojection) in a child process with an empty kernel cache, and prints
the wall time of the run, the time of each frame, and each compiled function's compile time: total
(with the functions it compiled on the way) and self (without them). A kernel listed twice was
compiled for two type signatures; a run should compile each kernel once.

The size does not change what is compiled; a small frame keeps the run time out of the figure.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

# The child: installs a listener on Numba's compile events before importing the core, runs the
# sequence and prints one JSON line.
_CHILD = r"""
import json, sys, time
from numba.core import event

records, stack = [], []

class Listener(event.Listener):
    def on_start(self, ev):
        stack.append([ev.data["dispatcher"].py_func, time.perf_counter(), 0.0])

    def on_end(self, ev):
        fn, t0, nested = stack.pop()
        total = time.perf_counter() - t0
        if stack:
            stack[-1][2] += total
        records.append({"function": f"{fn.__module__}.{fn.__qualname__}", "total_s": total,
                        "self_s": total - nested, "depth": len(stack)})

event.register("numba:compile", Listener())
width, height, n_frames = (int(a) for a in sys.argv[1:4])
t_start = time.perf_counter()
from core.config import SSSRConfig
from core.io.camera import look_at_camera
from core.pipeline import SequenceState, run_frame
from tools import analytic
t_import = time.perf_counter() - t_start
scene = analytic.demo_scene()
cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.02 * k, 2.5, 0.9), width=width, height=height,
                       fov_x_deg=55.0, clip_start=0.1, clip_end=100.0) for k in range(n_frames)]
frames = [analytic.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1)
          for k, c in enumerate(cams)]
t_run = time.perf_counter()
state, frame_s = SequenceState(), []
for f in frames:
    t = time.perf_counter()
    state = run_frame(f, SSSRConfig(), state).state
    frame_s.append(time.perf_counter() - t)
print(json.dumps({"import_s": t_import, "run_s": time.perf_counter() - t_run, "frame_s": frame_s,
                  "records": records}))
"""


def measure(width: int = 64, height: int = 36, frames: int = 3) -> dict:
    """Run the child with an empty NUMBA_CACHE_DIR; returns its figures plus the process wall time."""
    with tempfile.TemporaryDirectory(prefix="sssr-cold-") as cache:
        # a folder below the temporary one: the blue-noise texture is cached beside the kernel cache
        # (core/passes/blue_noise.py), so it is generated cold too
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(cache, "numba")}
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", _CHILD, str(width), str(height), str(frames)],
                           capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"the compile run failed:\n{r.stderr[-3000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    out["size"] = [width, height]
    out["frames"] = frames
    return out


def report(res: dict) -> str:
    top = [r for r in res["records"] if r["depth"] == 0]
    counts = {}
    for r in top:
        counts[r["function"]] = counts.get(r["function"], 0) + 1
    lines = [f"cold run of {res['frames']} frames at {res['size'][0]}x{res['size'][1]}: {res['wall_s']:.1f} s "
             f"wall (import {res['import_s']:.1f} s, frames " + ", ".join(f"{s:.1f}" for s in res["frame_s"]) + " s)",
             f"compiling: {sum(r['total_s'] for r in top):.1f} s in {len(top)} kernel compiles "
             f"({len(counts)} kernels)", "", f"{'kernel':<58}{'total s':>9}{'self s':>9}"]
    for r in sorted(top, key=lambda r: -r["total_s"]):
        mark = "  (compiled again: another signature)" if counts[r["function"]] > 1 else ""
        lines.append(f"{r['function']:<58}{r['total_s']:9.2f}{r['self_s']:9.2f}{mark}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.compile_times", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=36)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--json", metavar="FILE", help="also write the figures to FILE")
    args = ap.parse_args(argv)
    res = measure(args.width, args.height, args.frames)
    print(report(res))
    if args.json:
        from core.io.files import write_json
        write_json(args.json, res, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
