"""Every error a user can act on: ``KoopError`` and its kinds, in one module.

The CLI catches ``KoopError`` in one place (``cli._KoopGroup``) and prints its message as one
line with ``exit_code``; anything else is a bug and keeps its traceback. The library raises the
same errors, so an API call refuses exactly what the command line refuses.
"""


class KoopError(Exception):
    """An input koop refuses; the message names the field or file and says what to do."""

    exit_code = 1


class ConfigError(KoopError, ValueError):
    """A configuration that is invalid; the message says what to change."""

    exit_code = 2


class DataFileError(KoopError, ValueError):
    """An episode file that is missing, malformed or of another format; names file and field."""


class SimulationDiverged(KoopError, RuntimeError):
    """The run blew up; the message gives the step, the cause and what to change."""


class ModelError(KoopError, ValueError):
    """A model folder that is missing, malformed or does not fit the data; says what to do."""


class ControlError(KoopError, ValueError):
    """A model, goal or probe a controller cannot use; says what to do instead."""


def folder_given(name: str, what: str) -> str:
    """The line for a folder given where a file is expected (``name``: the path or ``field = 'path'``,
    ``what``: "an episode file"): it says so, not "not found", which would send the user looking
    for a path that exists."""
    return f"{name} is a folder; {what} is expected"
