"""Command line of the SSSR core: `python -m core {info,run,settings} ...`.

Every user-facing error is one sentence on stderr, never a traceback. Exit status as the add-on's
batch (core.errors): 2 for a bad command line or setting, 1 when the job failed (unusable input,
output folder, disk, memory; an internal error too, SSSR_DEBUG=1 shows its traceback), 130 when
interrupted (SIGINT or SIGTERM).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import traceback

from .errors import EXIT_FAILED, EXIT_USAGE, SSSRConfigError, SSSRError


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


_swallowed = False  # an interrupt was raised where it could not take effect (_note_swallowed)


def _note_swallowed(hook_args, _default=sys.unraisablehook):
    """sys.unraisablehook: a KeyboardInterrupt raised while Python ran a callback from native code
    (Numba's LLVM calls one for its object cache while it compiles) cannot leave the callback, so
    Python would print it as "Exception ignored" and carry on. It is noted instead, and the run
    stops at its next checkpoint (interrupt_checkpoint: each kernel compile and each frame), where
    raising is safe; anything else goes to the default hook."""
    global _swallowed
    if hook_args.exc_type is not None and issubclass(hook_args.exc_type, KeyboardInterrupt):
        _swallowed = True
        return
    _default(hook_args)


def interrupt_checkpoint() -> None:
    """Raise the interrupt a native callback swallowed (_note_swallowed), if any."""
    if _swallowed:
        raise KeyboardInterrupt


def install_interrupts() -> None:
    """SIGTERM ends a run as Ctrl-C does, and an interrupt swallowed by a native callback stops the
    run at its next checkpoint (_note_swallowed)."""
    sys.unraisablehook = _note_swallowed
    try:
        signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread
        pass


if __name__ == "__main__":  # before anything slow is imported
    install_interrupts()

EPILOG = """\
examples:
  python -m core info render/frame_0001.exr
  python -m core run render/frame_*.exr --out out/sssr --preset balanced
  python -m core run f1.exr f2.exr --out out --set samples_per_quad=4 --set blur_enabled=false
  python -m core settings            # every setting with default, range and meaning

input: multilayer EXRs rendered by the SSSR add-on (Render SSSR, or the batch command
  `python -m sssr_addon.batch scene.blend --out DIR`); each holds Combined, Depth, Normal,
  the Roughness AOV, Glossy Color/Direct/Indirect, Vector when something moves, and the camera.
all or nothing: every input is checked and the output folder proved writable before any work;
  results are staged in a hidden folder and moved into DIR only when every frame has succeeded,
  so a failure or an interrupt leaves DIR as it was. One run at a time per DIR.
exit status: 0 done, 1 failed (unusable input, output folder, disk, memory, an internal error),
  2 bad command line or setting, 130 interrupted (the add-on's batch uses the same).
output per frame: DIR/<stem>.sssr.exr with layers Reflection, Composite (RGBA where Combined has
  alpha: film transparent stays transparent), TileClass,
  RaysPerPixel, Confidence, HitDistance (and Variance with the temporal denoiser; these five
  diagnostics are left out with --set debug_layers=false), plus
  DIR/<stem>.sssr.json, the report (stage times, what ran or was skipped and why, rays).
Numba compiles its kernels on first use (tens of seconds); the cache lives in
  $NUMBA_CACHE_DIR/core-<version> (default ~/.cache/blender-sssr/numba), so later runs start in about
  a second.
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m core", description="FidelityFX-style stochastic screen-space "
                                 "reflections and reflection denoiser for Blender renders.",
                                 epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="print size, passes, camera and non-finite counts of an EXR as JSON")
    p.add_argument("exr", nargs="+")

    p = sub.add_parser("run", help="run SSSR + denoiser on frames (in order) and write results",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("frames", nargs="+", help="input EXRs, in increasing frame order (history carries across them)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--preset", default="balanced", help="fast, balanced, high or reference (default balanced)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting (repeatable); see `python -m core settings`")
    p.add_argument("--backend", choices=("auto", "cpu", "gpu"), default=None,
                   help="where the chain runs (the `backend` setting, default auto: a GPU adapter when wgpu "
                        "finds one, else Numba); the first line printed says which and why")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = sub.add_parser("settings", help="list every setting with its default, range and meaning")
    p.add_argument("--json", action="store_true")

    args = ap.parse_args(argv)
    install_interrupts()
    try:
        return {"info": cmd_info, "run": cmd_run, "settings": cmd_settings}[args.cmd](args)
    except SSSRConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SSSRError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        return _interrupted(args)
    except MemoryError:
        print("error: out of memory: use smaller frames or free memory (nothing was written)", file=sys.stderr)
        return EXIT_FAILED
    except OSError as e:
        from .io.files import os_error_sentence
        print(f"error: {os_error_sentence(e, e.filename or 'a file', 'use')}", file=sys.stderr)
        return EXIT_FAILED
    except Exception as e:  # a bug, not the user's: one sentence, the traceback on request
        if _swallowed:  # what the swallowed interrupt broke (a kernel's compile cut short): the interrupt's
            return _interrupted(args)
        if os.environ.get("SSSR_DEBUG"):
            traceback.print_exc()
        print(f"error: internal error {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
              "(set SSSR_DEBUG=1 for the traceback)", file=sys.stderr)
        return EXIT_FAILED


def cmd_info(args) -> int:
    from .io.frame import info
    out = [info(p) for p in args.exr]
    print(json.dumps(out[0] if len(out) == 1 else out, indent=2))
    return 0


def cmd_run(args) -> int:
    from .config import parse_assignments, preset
    from .console import say
    from .runner import run_files
    overrides = parse_assignments(args.set)
    if args.backend is not None:
        overrides["backend"] = args.backend
    cfg = preset(args.preset, **overrides)
    t0 = time.perf_counter()

    def progress(i, n, report):
        interrupt_checkpoint()
        if not args.quiet:
            st = report["stages"]
            ran = ", ".join(f"{k} {v['ms']:.0f}ms" for k, v in st.items() if v["ran"])
            say(f"[{i + 1}/{n}] frame {report['frame']}: {report['rays_traced']} rays, "
                f"{report['total_ms']:.0f} ms ({ran})")

    def log(msg):  # the kernel preparation's lines: one per kernel compiled, so also a checkpoint
        interrupt_checkpoint()
        if not args.quiet:
            say(msg)

    outs = run_files(args.frames, args.out, cfg, preset_name=args.preset, progress=progress, log=log,
                     hold_signals_after=True)
    if not args.quiet:
        say(f"wrote {len(outs)} frame(s) to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_settings(args) -> int:
    from .config import PRESET_DOCS, PRESETS, describe
    rows = describe()
    if args.json:
        print(json.dumps({"settings": rows, "presets": PRESETS, "preset_docs": PRESET_DOCS}, indent=2))
        return 0
    for r in rows:
        rng = f"one of {r['choices']}" if r["choices"] else f"[{r['range'][0]}, {r['range'][1]}]"
        print(f"{r['name']} = {r['default']}  ({r['type']}, {rng})\n    {r['doc']}")
    print("\npresets:")
    for k, v in PRESETS.items():
        print(f"  {k}: {PRESET_DOCS.get(k, '')} ({', '.join(f'{a}={b}' for a, b in v.items()) or 'defaults'})")
    return 0


def _interrupted(args) -> int:
    done = "nothing was written (a run is all or nothing)" if args.cmd == "run" else "stopped"
    print(f"interrupted: {done}", file=sys.stderr)
    return 130


def ignore_late_signals() -> None:
    """For a command line that has finished its work: SIGINT and SIGTERM are ignored from here on.
    The interpreter's shutdown puts the default action back for signals with a Python handler
    while it waits for Numba's threads, so a signal then would kill a process whose results are
    complete (exit -2 or -15 instead of the status earned); an ignored signal stays ignored."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def leave(status: int) -> None:
    """Exit with status. An interrupted run (130) leaves without the interpreter's shutdown: the
    interrupt can land inside an import or a native call (Numba, wgpu) and leave state that the
    shutdown's destructors then trip over (a double free, a KeyboardInterrupt during teardown: the
    process dies of a signal instead of exiting 130). Nothing is lost: the run wrote nothing and
    removed its staging folder before main returned."""
    ignore_late_signals()
    if status == 130:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # a closed pipe: nothing more to say
                pass
        os._exit(130)
    sys.exit(status)


if __name__ == "__main__":
    leave(main())
