"""Errors a user can cause. The CLI turns them into one line and a non-zero exit, never a traceback."""


class OpenGaffError(Exception):
    """Base of every error that is the user's input, not a bug. The message is one line and names the file/field."""

    exit_code = 1


class ParamError(OpenGaffError):
    """A parameter is unknown, of the wrong type or out of range (a usage error: exit code 2)."""

    exit_code = 2


class InputError(OpenGaffError):
    """An input file (scene, label, checkpoint, image) is missing or malformed."""


class StoreError(OpenGaffError):
    """A Zarr artifact is missing, from another schema version, or has a wrong field (name, shape, dtype)."""


class TrainingError(OpenGaffError):
    """Training diverged (NaN/inf loss); the message names the iteration and the term."""


class OutputError(OpenGaffError):
    """An output or checkpoint cannot be written (disk full, read-only folder): the message names the path and
    the cause. Exit code 2, like every file-system failure the CLI reports (pipeline/cli.py)."""

    exit_code = 2
