"""The one base class of every error a user can act on.

The CLI catches ``KoopError`` in one place (``cli._KoopGroup``) and prints its message as one
line with ``exit_code``; anything else is a bug and keeps its traceback. The library raises the
same errors, so an API call refuses exactly what the command line refuses.
"""


class KoopError(Exception):
    """An input koop refuses; the message names the field or file and says what to do."""

    exit_code = 1
