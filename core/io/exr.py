"""Low-level multi-part EXR read and atomic write (OpenEXR 3.5 binding); no SSSR meaning here.

Reading returns every channel by its full name plus the merged header, after checking that the
file is an EXR, is complete, and that all parts share one data window. Any failure becomes one
SSSRInputError sentence naming the file.
"""
from __future__ import annotations

import contextlib
import errno
import io
import os
import sys
from pathlib import Path

import numpy as np
import OpenEXR

from ..errors import SSSRInputError
from .files import atomic_output, disk_full, full_disk_error

EXR_MAGIC = b"\x76\x2f\x31\x01"
# OpenEXR (de)compresses a file's blocks of scanlines on its own thread pool, which the binding
# leaves at 0 threads (everything on the calling thread). A 1920x1080 result EXR (ZIP) took about
# 1.4 s to write on one core; with the pool the blocks compress in parallel. Set once, unless the
# process has set a pool of its own.
EXR_THREADS = min(32, os.cpu_count() or 1)
if OpenEXR.global_thread_count() == 0 and EXR_THREADS > 1:
    OpenEXR.set_global_thread_count(EXR_THREADS)


def read_channels(path) -> tuple[dict[str, np.ndarray], dict]:
    """All channels of all parts as {full channel name: (H, W) array}, and the first part's header
    merged with the custom attributes of the others."""
    path = str(path)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as e:
        raise SSSRInputError(f"{path}: cannot be opened ({e.strerror}).") from None
    if magic != EXR_MAGIC:
        raise SSSRInputError(f"{path} is not an OpenEXR file; give the multilayer EXR the SSSR add-on renders.")
    channels: dict[str, np.ndarray] = {}
    header: dict = {}
    window = None
    try:
        with _quiet_fds(), OpenEXR.File(path, header_only=True) as f:
            n_parts = len(f.parts)
        with _quiet_fds(), OpenEXR.File(path, separate_channels=True) as f:
            if len(f.parts) != n_parts:  # the binding silently drops parts it cannot decode
                raise SSSRInputError(
                    f"{path} is truncated or corrupt: {n_parts - len(f.parts)} of its {n_parts} parts cannot be "
                    "decoded; render it again.")
            for part in f.parts:
                # The binding drops a part it cannot decode (truncated file) and only prints a
                # warning: compare the channels the header promises with those that arrived.
                promised = {c.name for c in part.header.get("channels", [])}
                if promised - set(part.channels):
                    raise SSSRInputError(
                        f"{path} is truncated or corrupt: part '{part.name()}' cannot be decoded; render it again.")
                ph = part.header
                w = ph.get("dataWindow")
                wkey = None if w is None else (tuple(int(v) for v in w[0]), tuple(int(v) for v in w[1]))
                if window is None:
                    window = wkey
                elif wkey != window:
                    raise SSSRInputError(
                        f"{path}: its parts have different sizes ({window} vs {wkey} in part "
                        f"'{part.name()}'); every pass must be rendered at one resolution.")
                for k, v in ph.items():
                    header.setdefault(k, v)
                for name, ch in part.channels.items():
                    channels[name] = ch.pixels
    except SSSRInputError:
        raise
    except Exception as e:  # the binding raises RuntimeError/others for truncated or corrupt data
        raise SSSRInputError(f"{path} is truncated or corrupt and cannot be read ({_short(e)}); render it again.") from None
    if not channels:
        raise SSSRInputError(f"{path} holds no image channels.")
    shapes = {c.shape for c in channels.values()}
    if len(shapes) != 1:
        raise SSSRInputError(f"{path}: its channels have different sizes {sorted(shapes)}; every pass must have one resolution.")
    return channels, header


@contextlib.contextmanager
def _quiet_fds():
    """Silence the C++ library's own stdout/stderr warnings while it reads (we report instead)."""
    saved = []
    py_streams = (sys.stdout, sys.stderr)
    try:
        sys.stdout, sys.stderr = io.StringIO(), io.StringIO()  # the binding warns via Python print
        with open(os.devnull, "w") as null:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                    os.dup2(null.fileno(), fd)
                except OSError:
                    pass
            yield
    finally:
        sys.stdout, sys.stderr = py_streams
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


def _short(e: Exception) -> str:
    s = str(e).strip().splitlines()
    return s[0][:160] if s else type(e).__name__


LAYER_CHANNELS = {1: ("V",), 2: ("X", "Y"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def write_layers(path, layers: dict[str, np.ndarray], header: dict | None = None,
                 channel_names: dict[str, tuple[str, ...]] | None = None, half: tuple[str, ...] = ()) -> Path:
    """Write {layer name: (H, W) or (H, W, C) array} as a multi-part EXR, one part per layer,
    channels '<layer>.<c>'. Layers named in `half` are stored as float16 (values clamped to the
    half range first so nothing becomes Inf). Written to a temporary name in the target folder and
    renamed, so a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    parts = []
    for lname, arr in layers.items():
        a = np.asarray(arr)
        if a.ndim == 2:
            a = a[..., None]
        names = (channel_names or {}).get(lname) or LAYER_CHANNELS.get(a.shape[2]) or tuple(str(i) for i in range(a.shape[2]))
        dtype = np.float16 if lname in half else np.float32
        chans = {}
        for i, cn in enumerate(names):
            c = a[..., i]
            if dtype == np.float16:
                c = np.clip(np.nan_to_num(c, nan=0.0), -65504.0, 65504.0)
            chans[f"{lname}.{cn}"] = np.ascontiguousarray(c, dtype=dtype)
        h = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        h.update(header or {})
        parts.append(OpenEXR.Part(h, chans, name=lname))
    with atomic_output(path, suffix=".tmp.exr") as tmp:
        write_parts(parts, tmp)
    return path


def write_parts(parts, path) -> None:
    """OpenEXR.File(parts).write(path), with the operating system's failures as the OSError they
    are: the binding raises RuntimeError("... No space left on device.") for a full disk, which
    callers that answer OSError with one sentence would otherwise report as an internal error."""
    try:
        OpenEXR.File(parts).write(str(path))
    except RuntimeError as e:
        raise os_error_of(e, path) from None
    # a write that fitted in the binding's stream buffer is flushed on close, and a failure there
    # is dropped (an empty file, no error): on a disk left (nearly) full, the file is read back
    folder = Path(path).parent
    if disk_full(folder) and not _reads_back(path):
        raise full_disk_error(folder)


def _reads_back(path) -> bool:
    try:
        with _quiet_fds(), OpenEXR.File(str(path), separate_channels=True) as f:
            return bool(f.parts)
    except Exception:
        return False


def os_error_of(e: RuntimeError, path) -> Exception:
    """The OSError whose message (os.strerror) ends the binding's RuntimeError text, or `e` itself
    when none does (then it is not the operating system's)."""
    text = str(e)
    for code in sorted(errno.errorcode):
        why = os.strerror(code)
        if why and not why.startswith("Unknown error") and why in text:
            return OSError(code, why, str(path))
    return e
