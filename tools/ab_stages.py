"""A/B timing of two versions of the core in one process: every stage of the chain, alternating.

    python -m tools.ab_stages A_DIR B_DIR [--width 1920 --height 1080 --repeats 9]

A_DIR and B_DIR each hold a `core/` package (a checkout or `git worktree add DIR COMMIT`). Both are
imported side by side under the names core_a and core_b (their imports inside core are relative),
each with all its kernels compiled or loaded from the cache first. The frames are the benchmark's
(tools/bench.py bench_chain: frame 3 of a slow camera move over the demo layout, so the temporal
stage reprojects), built once with the installed core; each version carries its own history over
frames 1 and 2. Then frame 3 is run A, B, B, A, A, B, ... (`repeats` times each, the order
alternating, since the second of a pair is favoured or penalised) and the per-stage milliseconds
of the reports are compared: medians, and B's median over A's.

On a shared machine whose speed drifts, only such interleaved runs in one process compare two
versions fairly; separate benchmark processes minutes apart do not.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import sys
import time
from pathlib import Path

import numpy as np

from core.kernel_cache import cache_root

STAGES = ("depth_pyramid", "classify", "intersect", "spatial", "temporal", "blur", "composite")
# the trace's three kernels, from the report's trace statistics (rows shown when both versions have them)
TRACE_PARTS = ("setup", "traverse", "validate")
# every module of the core that holds kernels, imported eagerly: Numba fixes a function's cache
# directory when the module is imported, and each version's __init__ points it at its own
_KERNEL_MODULES = ("pipeline", "passes.depth_pyramid", "passes.classify", "passes.intersect", "passes.composite",
                   "denoiser.spatial", "denoiser.temporal", "denoiser.blur")
_OLD_KERNEL_MODULES = ("pipeline", "depth_pyramid", "classify", "intersect", "composite", "spatial", "temporal",
                       "blur")


def load_core(src: Path, alias: str, links_root: Path):
    """Import the core package in src/core as `alias`, with every kernel module imported."""
    core_dir = Path(src).resolve() / "core"
    if not (core_dir / "__init__.py").is_file():
        raise SystemExit(f"{src} has no core/ package")
    links = links_root / hashlib.sha1(str(core_dir).encode()).hexdigest()[:12]
    links.mkdir(parents=True, exist_ok=True)
    link = links / alias
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(core_dir, target_is_directory=True)
    sys.path.insert(0, str(links))  # the alias: a stand-in for installing both versions
    pkg = importlib.import_module(alias)
    layout = _KERNEL_MODULES if (core_dir / "passes").is_dir() else _OLD_KERNEL_MODULES
    for m in layout:
        importlib.import_module(f"{alias}.{m}")
    return pkg


def bench_frames(width: int, height: int):
    from core.io.camera import look_at_camera

    from . import analytic as an
    scene = an.demo_scene()
    cams = [look_at_camera((0.3 + 0.02 * k, -6.5, 2.3), (0.0 + 0.02 * k, 2.5, 0.9), width=width, height=height,
                           fov_x_deg=55.0, clip_start=0.1, clip_end=100.0) for k in range(3)]
    return [an.render(scene, c, prev_camera=cams[k - 1] if k else None, frame_number=k + 1)
            for k, c in enumerate(cams)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.ab_stages", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="folder holding version A's core/")
    ap.add_argument("b", help="folder holding version B's core/")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    # versions older than core/kernel_cache.py cache their kernels only under NUMBA_CACHE_DIR
    os.environ.setdefault("NUMBA_CACHE_DIR", str(cache_root()))
    # each alias lives in a folder named after its source, the same in every run: versions older
    # than core/kernel_cache.py name their kernel cache by the source path, so a new path each run
    # would compile them again
    links_root = cache_root().parent / "ab-links"
    versions = {}
    for name, src in (("A", args.a), ("B", args.b)):
        t = time.perf_counter()
        pkg = load_core(Path(src), f"core_{name.lower()}", links_root)
        versions[name] = pkg
        print(f"{name}: {src} (imported in {time.perf_counter() - t:.1f} s)", flush=True)
    frames = bench_frames(args.width, args.height)
    states = {}
    for name, pkg in versions.items():
        t = time.perf_counter()
        pipe = sys.modules[f"{pkg.__name__}.pipeline"]
        cfg_mod = importlib.import_module(f"{pkg.__name__}.config")
        cfg = cfg_mod.SSSRConfig()
        st = pipe.SequenceState()
        st = pipe.run_frame(frames[0], cfg, st).state
        st = pipe.run_frame(frames[1], cfg, st).state
        pipe.run_frame(frames[2], cfg, st)  # warm
        states[name] = (pipe, cfg, st)
        print(f"{name}: warm-up (compile or cache load) {time.perf_counter() - t:.1f} s", flush=True)
    rows = (*STAGES, *(f"  {p}" for p in TRACE_PARTS), "total")
    ms = {name: {s: [] for s in rows} for name in versions}
    for r in range(args.repeats):
        # A, B then B, A: whichever runs second after the other measured faster or slower on this
        # machine (the same code loaded twice read 1.18x on one stage in A-then-B order)
        for name in (list(versions) if r % 2 == 0 else list(versions)[::-1]):
            pipe, cfg, st = states[name]
            t = time.perf_counter()
            rep = pipe.run_frame(frames[2], cfg, st).report
            ms[name]["total"].append((time.perf_counter() - t) * 1e3)
            for s in STAGES:
                ms[name][s].append(rep["stages"][s]["ms"] if rep["stages"][s]["ran"] else 0.0)
            for p in TRACE_PARTS:
                sec = rep.get("trace", {}).get(f"{p}_seconds")
                if sec is not None:
                    ms[name][f"  {p}"].append(sec * 1e3)
    print(f"\n{args.width}x{args.height}, {args.repeats} interleaved runs each, load {os.getloadavg()[0]:.2f}")
    print(f"{'stage':<14}{'A ms':>9}{'B ms':>9}{'B/A':>8}")
    for s in rows:
        if not (ms["A"][s] and ms["B"][s]):
            continue
        a, b = float(np.median(ms["A"][s])), float(np.median(ms["B"][s]))
        print(f"{s:<14}{a:9.1f}{b:9.1f}{(b / a if a > 0 else float('nan')):8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
