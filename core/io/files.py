"""Atomic file output: the one way the project writes a file someone else may read (results, reports,
job signatures, benchmark figures). A reader never sees a half-written file, and a failure leaves
no temporary behind.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from pathlib import Path

from ..errors import SSSROutputError


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# mkstemp creates 0600 files; results get the mode an ordinary open() would give them.
FILE_MODE = _umask_mode()


@contextlib.contextmanager
def atomic_output(path, suffix=".tmp"):
    """Yield a temporary path beside `path`, named `.<name>.<pid>.<random><suffix>` (unique, so
    concurrent writers never share one; the process id tells remove_stale_temporaries whose it is);
    on success it is renamed to `path` (with the mode an ordinary open() would give), on any
    failure removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def json_default(o):
    """NumPy arrays and scalars as lists and numbers; anything else (paths, enums) as its str()."""
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def write_json(path, data, indent: int = 2) -> Path:
    """Write `data` as JSON to `path` atomically (NumPy values converted); returns the path."""
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(data, indent=indent, default=json_default) + "\n")
    return path


# -- the output folder: one sentence for every way it can be unusable ------------------------------

_REMEDY = {
    errno.EACCES: "permission denied: choose a folder you can write to, or fix its permissions",
    errno.EPERM: "permission denied: choose a folder you can write to, or fix its permissions",
    errno.EROFS: "it is on a read-only file system: choose a folder on a writable disk",
    errno.ENOSPC: "the disk is full: free some space or choose a folder on another disk",
    errno.EDQUOT: "the disk quota is used up: free some space or choose a folder on another disk",
    errno.ENOTDIR: "a part of the path is a file, not a folder: choose another path",
    errno.EEXIST: "a file of that name is in the way: remove it or choose another path",
    errno.ENAMETOOLONG: "the path is too long: choose a shorter one",
    errno.ENOENT: "a folder on the way does not exist or vanished: check the path",
}


def os_error_sentence(e: OSError, path, doing: str = "write") -> str:
    """One sentence for an OSError met while doing something to `path`: what, where, what to do."""
    why = _REMEDY.get(e.errno, f"{e.strerror or type(e).__name__}: check the path and the disk")
    return f"Cannot {doing} {path}: {why}."


def check_output_dir(folder) -> Path:
    """Whether `folder` could be created and written, without creating anything: the nearest
    existing ancestor must be a folder that this process may write to. Raises SSSROutputError."""
    folder = Path(folder)
    probe = folder
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        what = "is a file, not a folder" if probe == folder else f"lies under {probe}, which is a file"
        raise SSSROutputError(f"The output folder {folder} {what}: choose another --out path.")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise SSSROutputError(os_error_sentence(PermissionError(errno.EACCES, "Permission denied"), probe,
                                                "write into"))
    return folder


def prepare_output_dir(folder, needed_bytes: int = 0) -> Path:
    """Create `folder` (with its parents) and prove it usable before any work starts: a folder, not
    a file; writable (a probe file is created and removed); with at least `needed_bytes` free.
    Raises SSSROutputError with one sentence otherwise."""
    folder = check_output_dir(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".sssr-probe.{os.getpid()}.", suffix=".tmp", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise SSSROutputError(os_error_sentence(e, folder, "write into the output folder")) from None
    if needed_bytes > 0:
        free = shutil.disk_usage(folder).free
        if free < needed_bytes:
            raise SSSROutputError(
                f"The output folder {folder} has {free / 1e6:.0f} MB free but the outputs need about "
                f"{needed_bytes / 1e6:.0f} MB: free some space or choose a folder on another disk.")
    return folder


# -- temporaries of dead processes -----------------------------------------------------------------

_TEMP_NAME = re.compile(r"^\..+?\.(\d+)\.[^.]*\.tmp(\.\w+)?$")


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (True when that cannot be told: never remove then)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _remove_temporaries(folder, whose) -> list[str]:
    """Remove the hidden temporaries (atomic_output's names) in `folder` whose process id passes
    `whose(pid)`; returns the names removed."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMP_NAME.match(p.name)
        if m and p.is_file() and whose(int(m.group(1))):
            try:
                p.unlink()
                removed.append(p.name)
            except OSError:
                pass
    return removed


def remove_stale_temporaries(folder) -> list[str]:
    """Remove the temporaries that processes no longer alive left in `folder`; a live process's
    are left alone."""
    return _remove_temporaries(folder, lambda pid: pid != os.getpid() and not pid_alive(pid))


def remove_own_temporaries(folder) -> list[str]:
    """Remove this process's temporaries in `folder` (on the way out of an interrupted run)."""
    return _remove_temporaries(folder, lambda pid: pid == os.getpid())


# -- one writer per folder -------------------------------------------------------------------------

LOCK_NAME = ".sssr-lock"


class FolderLock:
    """An advisory lock on an output folder for the length of a run: a second run into the same
    folder refuses with the first one's process id instead of interleaving files with it. The
    operating system drops the lock when its process dies, however it dies, so a killed run never
    leaves the folder locked (a stale lock file is just reused)."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fh = None

    def __enter__(self):
        try:
            fh = open(self.path, "a+")
        except OSError as e:
            raise SSSROutputError(os_error_sentence(e, self.folder, "write into the output folder")) from None
        if not _try_lock(fh):
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise SSSROutputError(
                f"The output folder {self.folder} is in use by process {holder} (another SSSR run writing "
                "there): wait for it to finish, or choose another output folder.")
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            try:
                os.unlink(self.path)  # while still holding it: the folder is left as it was
            except OSError:
                pass
            self._fh.close()  # closing releases the lock
            self._fh = None
        return False


@contextlib.contextmanager
def folder_mutex(folder, name: str = ".sssr-mutex", timeout_s: float = 30.0):
    """A short exclusive section among the processes writing into `folder` (checking and writing
    the jobs' frame claims, merging a report): a file created exclusively, holding the process id,
    removed on the way out; one left by a process that died is taken over. Waits up to timeout_s
    for the others, then raises SSSROutputError naming the folder."""
    import time
    path = Path(folder) / name
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            try:
                holder = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                holder = 0
            if holder and not pid_alive(holder):
                with contextlib.suppress(OSError):
                    path.unlink()
                continue
            if time.monotonic() > deadline:
                raise SSSROutputError(f"The output folder {folder} stayed busy for {timeout_s:.0f} s (process "
                                      f"{holder or 'unknown'} holds it): try again, or choose another folder.")
            time.sleep(0.02)
        except OSError as e:
            raise SSSROutputError(os_error_sentence(e, folder, "write into the output folder")) from None
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        yield
    finally:
        with contextlib.suppress(OSError):
            path.unlink()


def _try_lock(fh) -> bool:
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt
        try:
            fh.seek(0)
            msvcrt.locking(fh.fileno(), msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False
