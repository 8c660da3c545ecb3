"""The one error type for bad user input (a file, a config field, a parameter, a frame).

It derives from ValueError so library callers can catch either; the `hil` CLI prints
it as one line without a traceback. It lives here, at the bottom of the import graph,
so every room can raise it.
"""


class UserError(ValueError):
    """Bad input: the message names the thing and what was expected."""


def run_command(func, args) -> int:
    """Run a command handler: its exit status; a UserError is one line on stderr (status 2),
    Ctrl-C is status 130, a closed output pipe (`| head`) ends quietly."""
    import sys

    try:
        return int(func(args) or 0)
    except UserError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        sys.stderr.close()
        return 0
