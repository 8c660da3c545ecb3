"""`hil`: the command line. Each room registers its own subcommands.

A module that owns commands exposes `register(subparsers)`; each command's handler
is set with `parser.set_defaults(func=...)` and returns an exit status. User errors
(`UserError`) print one line and exit 2, without a traceback (plants.errors.run_command).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from plants.errors import run_command

# Modules that add subcommands, in help order. Kept as names so that a broken room
# does not break `hil --help` for the others.
COMMAND_MODULES = (
    "fmus.cli",
    "can_bridge.cli",
    "harness.loop",
    "harness.commands",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop iterative optimal control of a three-link arm over CAN.",
    )
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="show the CAN libraries' own log messages (canopen, python-can)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # room not built yet
            raise
        module.register(sub)
    return parser


def configure_output(verbose: bool) -> None:
    """Line-buffered stdout, and the CAN libraries' log messages only with -v."""
    # progress lines reach a pipe or a file as they happen, not in 8 kB blocks
    if not sys.stdout.isatty() and hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)
    if verbose:
        logging.basicConfig(level=logging.WARNING, format="%(name)s: %(levelname)s: %(message)s")
    else:
        # canopen logs every SDO timeout and abort ("No SDO response received", "Transfer
        # aborted by client ...") beside the one-line error we raise for the same event
        logging.getLogger("canopen").setLevel(logging.CRITICAL)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_output(args.verbose)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
