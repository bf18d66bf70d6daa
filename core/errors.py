"""User-facing errors: each carries one sentence that names the file/pass/setting and what to do.

The command line prints `str(error)` and exits non-zero; it never shows a traceback for these.
"""


class SSSRError(Exception):
    """Base class: anything the user can fix."""


class SSSRInputError(SSSRError):
    """An input file is unreadable, incomplete or inconsistent."""


class SSSRConfigError(SSSRError):
    """A setting has the wrong type, is out of range or is unknown."""


class SSSROutputError(SSSRError):
    """An output cannot be written: the folder is missing, read-only, a file, full or in use."""


class SSSRResourceError(SSSRError):
    """The job needs more than the machine has (memory for the resolution, a frame count cap)."""
