"""The package's user errors: the scene cannot be rendered for SSSR, or SSSR has nothing to do.

Raised with a one-sentence message; the operators report it and the batch prints it
(``job.user_errors``), never a traceback.
"""


class RenderSetupError(Exception):
    """The scene cannot be rendered for SSSR; the message is one sentence for the user."""


class NothingToReflect(RenderSetupError):
    """No material can reflect within the roughness threshold: SSSR has nothing to do."""
