"""Every error a user can act on: ``KoopError`` and its kinds, in one module.

The CLI catches ``KoopError`` in one place (``cli._KoopGroup``) and prints its message as one
line with ``exit_code``; anything else is a bug and keeps its traceback. The library raises the
same errors, so an API call refuses exactly what the command line refuses; ``path_arg``,
``paths_arg`` and ``config_arg`` check the arguments of the public functions on entry.
"""

import os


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


# -- the arguments of the public functions (``koop``'s API names), checked on entry ----------------------------
# Python would take a string for a list of paths one character at a time, and a whole KoopConfig for
# its .sim only to fail deep inside with an AttributeError; these refuse such a call in one line that
# names the function and the argument, says what was given and what to give.


def _given(value, want: type | None = None) -> str:
    """What ``value`` is, for a message: its type, and how to get ``want`` (a config type; None: a path) from it."""
    kind = _a(type(value).__name__)
    if want is None:
        for attr in ("path", "out"):  # an EpisodeSummary / TrainingRun: the file or folder it names
            if isinstance(getattr(value, attr, None), str):
                return f"{kind}; give its .{attr}"
        if isinstance(value, (list, tuple)) and len(value) == 1 and isinstance(value[0], (str, os.PathLike)):
            return f"{kind} {value!r}; give the path alone, {str(value[0])!r}"
        return kind
    for name, part in _fields(value):
        if isinstance(part, want):
            return f"{kind}; pass its .{name}"
        for sub, inner in _fields(part):
            if isinstance(inner, want):
                return f"{kind}; pass its .{name}.{sub}"
    return kind


def _a(name: str) -> str:
    """'a Config', 'an EvalConfig', 'an MPCConfig' (an initialism by its first letter's sound)."""
    vowel = name[0] in "AEIOUaeiou" or (name[:2].isupper() and name[0] in "FHLMNRSX")
    return ("an " if vowel else "a ") + name


def _fields(value) -> list[tuple[str, object]]:
    return [(f, getattr(value, f)) for f in getattr(value, "__dataclass_fields__", ())]


def path_arg(value, where: str, what: str):
    """``value`` unchanged when it is one path (``str`` or ``os.PathLike``), else a ``ConfigError``: ``where`` is
    "run_mpc: model_dir", ``what`` "a model folder"."""
    if isinstance(value, (str, os.PathLike)):
        return value
    raise ConfigError(f"{where} must be {what} (a str or Path), got {_given(value)}")


def paths_arg(value, where: str, what: str, empty_ok: bool = False, strings: bool = False) -> list:
    """``value`` as a list of paths: a list or tuple of ``str`` / ``os.PathLike`` (``strings``: of ``str``), not
    empty unless ``empty_ok``; a single string or Path (which Python would take one character at a time), an
    empty list or anything else is a ``ConfigError``. ``where``: "train: data"; ``what``: "episode files (.h5)"."""
    if isinstance(value, (str, os.PathLike)):
        name = "the string" if isinstance(value, str) else "the single path"
        raise ConfigError(f"{where} must be a list of {what}, got {name} {str(value)!r}; write [{str(value)!r}]")
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where} must be a list of {what}, got {_given(value)}")
    if not value and not empty_ok:
        raise ConfigError(f"{where} is an empty list; give one or more {what}")
    for i, p in enumerate(value):
        if not isinstance(p, str if strings else (str, os.PathLike)):
            raise ConfigError(f"{where}[{i}] must be {'a str' if strings else 'a str or Path'} (one of the {what}), "
                              f"got {_given(p)}")
    return list(value)


def config_arg(value, want: type, where: str):
    """``value`` unchanged when it is a ``want`` (a config dataclass), else a ``ConfigError`` that names the
    field holding one (a KoopConfig given for its .sim: "pass its .sim")."""
    if isinstance(value, want):
        return value
    raise ConfigError(f"{where} must be {_a(want.__name__)} ({want.__module__}), got {_given(value, want)}")
