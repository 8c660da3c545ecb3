"""The one error type for bad user input (a file, a config field, a parameter, a frame).

It derives from ValueError so library callers can catch either; the `hil` CLI prints
it as one line without a traceback. It lives here, at the bottom of the import graph,
so every room can raise it.
"""


class UserError(ValueError):
    """Bad input: the message names the thing and what was expected."""
