"""The SSSR kernels prepared in the background as soon as the add-on is enabled, so the first
click on Render SSSR does not wait for Numba: a thread runs the core's warm-up (every kernel
compiled, or loaded from the kernel cache, on two tiny frames) and the panel shows its progress
(a redraw timer runs while it does). LLVM releases the interpreter lock while it compiles, so the
UI stays live; a run that starts before the warm-up is done waits for the kernels it needs (Numba
compiles each once, under its lock) and compiles nothing twice.

Not at registration in background mode (``blender -b``, the bpy module, the command line): there
the batch starts it itself once it knows that it will render passes and run the core, so the
kernels compile while Cycles renders (the render releases the interpreter lock), and waits for it
before the core runs (batch.py).
"""
from __future__ import annotations

import threading
import time

import bpy

from . import core_bridge

_lock = threading.Lock()
_thread = None
status = {"running": False, "done": False, "kernels": 0, "kernel": "", "seconds": None, "error": ""}


def start(preset: str = "balanced") -> threading.Thread | None:
    """Start the warm-up thread (once; None when it runs or ran already, or the core's
    dependencies are missing: the first run then says what to install)."""
    global _thread
    with _lock:
        if _thread is not None:
            return None
        try:
            core_bridge.check_dependencies()
        except core_bridge.DependencyError as exc:
            status["error"] = str(exc)
            return None
        status.update(running=True, done=False, kernels=0, kernel="", seconds=None, error="")
        _thread = threading.Thread(target=_run, args=(preset,), name="sssr-warm-up", daemon=True)
        _thread.start()
        return _thread


def running() -> bool:
    return _thread is not None and _thread.is_alive()


def join(timeout: float | None = None) -> None:
    """Wait for the warm-up thread, if one was started."""
    if _thread is not None:
        _thread.join(timeout)


def _run(preset: str) -> None:
    t0 = time.perf_counter()
    try:
        cfg = core_bridge.core_module("config").preset(preset, backend="cpu")  # the Numba kernels

        def progress(k, name):
            status["kernels"], status["kernel"] = k, name

        core_bridge.core_module("pipeline").warm_up(cfg, progress)
    except Exception as exc:  # the run that needs the kernels reports it, in one sentence
        status["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        status.update(running=False, done=not status["error"], seconds=round(time.perf_counter() - t0, 1))


def status_line() -> str:
    """One line for the panel while the kernels are being prepared ('' once they are)."""
    if not status["running"]:
        return ""
    if status["kernels"]:
        return f"Preparing SSSR kernels: compiling {status['kernels']} ({status['kernel']}), first time only"
    return "Preparing SSSR kernels (loading the compiled ones)"


def _redraw():
    """Timer: redraw the Properties editors while the warm-up runs, so its line moves."""
    for window in getattr(bpy.context.window_manager, "windows", ()):
        for area in window.screen.areas:
            if area.type == "PROPERTIES":
                area.tag_redraw()
    return 0.5 if status["running"] else None


def register():
    if bpy.app.background:
        return
    if start() is not None:
        bpy.app.timers.register(_redraw, first_interval=0.5)


def unregister():
    if bpy.app.timers.is_registered(_redraw):
        bpy.app.timers.unregister(_redraw)
