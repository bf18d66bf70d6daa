"""Running the command-line batch in a subprocess, and reading what it wrote (the add-on and fault tests)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from core.kernel_cache import cache_root
from tests.support import HANG_GUARD_S, ROOT

PY = sys.executable
NUMBA_CACHE = str(cache_root())  # the subprocesses get a temporary HOME, but the user's kernel cache


def subprocess_env(**extra) -> dict:
    """The environment of a batch subprocess: the user's kernel cache, no test delay unless given."""
    out = dict(os.environ)
    out["NUMBA_CACHE_DIR"] = NUMBA_CACHE
    out.pop("SSSR_TEST_FRAME_DELAY", None)
    out.update(extra)
    return out


BATCH_ARGS = ["--frames", "1-3", "--resolution", "64x36", "--samples", "4", "--preset", "balanced"]


def batch(blend, out, *extra, env=None, wait=True, args=BATCH_ARGS):
    """Run the batch on `blend` into `out` (tiny renders by default); wait=False gives the Popen, in
    its own process group."""
    cmd = [PY, "-m", "sssr_addon.batch", str(blend), "--out", str(out), *args, *extra]
    if not wait:
        return subprocess.Popen(cmd, cwd=str(ROOT), env=env or subprocess_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
    return subprocess.run(cmd, cwd=str(ROOT), env=env or subprocess_env(), capture_output=True, text=True, timeout=HANG_GUARD_S)


def read_exr(path):
    import OpenEXR
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {f"{p.name()}/{n}": np.array(c.pixels) for p in f.parts for n, c in p.channels.items()}


def visible_files(folder: Path):
    return sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))


def stable_report(path):
    rep = json.loads(Path(path).read_text())
    for key in ("total_ms", "kernel_warmup_s", "output", "file"):  # timings and paths vary
        rep.pop(key, None)
    for st in rep.get("stages", {}).values():
        st.pop("ms", None)
    rep.pop("trace", None)
    return rep

