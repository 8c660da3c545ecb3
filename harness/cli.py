"""`hil`: the command line. Each room registers its own subcommands.

A module that owns commands exposes `register(subparsers)`; each command's handler
is set with `parser.set_defaults(func=...)` and returns an exit status. User errors
(`UserError`) print one line and exit 2, without a traceback (plants.errors.run_command).
"""
from __future__ import annotations

import argparse
import importlib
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
