"""Atomic file output: the one way the project writes a file someone else may read (results, reports,
job signatures, benchmark figures). A reader never sees a half-written file, and a failure leaves
no temporary behind.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# mkstemp creates 0600 files; results get the mode an ordinary open() would give them.
FILE_MODE = _umask_mode()


@contextlib.contextmanager
def atomic_output(path, suffix=".tmp"):
    """Yield a temporary path beside `path` (a unique name, so concurrent writers never share one);
    on success it is renamed to `path` (with the mode an ordinary open() would give), on any
    failure removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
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
