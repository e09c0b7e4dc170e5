"""The ``gsrc-mav`` command line. Each subcommand lives in its own module with ``register`` and ``run``; importing
one never imports torch or sockets until it runs."""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from .scenario import ScenarioError

# module path -> subcommand; the module defines register(subparsers) and run(args) -> int.
COMMAND_MODULES = [
    "gsrc_mav.commands.simulate",
    "gsrc_mav.commands.channel",
    "gsrc_mav.commands.scenario",
    "gsrc_mav.commands.bench",
    "gsrc_mav.commands.train",
    "gsrc_mav.commands.reproduce",
    "gsrc_mav.commands.proxy",
    "gsrc_mav.commands.vehicle",
    "gsrc_mav.commands.bs",
]


class CliError(Exception):
    """A user error the CLI reports on one line with exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad flag on one line (the usage stays one ``--help`` away)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """All subcommands; or, when ``argv`` names one whose module is ``gsrc_mav.commands.<name>``, only that one:
    registering ``train`` imports torch (its flags come from DqnConfig), 1.5 s and more that a restarted vehicle
    or proxy must not spend before it is back on the link."""
    parser = Parser(prog="gsrc-mav", description="Goal-oriented semantic UAV control (GSRC): simulator, DQN, "
                                                 "and a MAVLink link emulator.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    first = next((a for a in argv if not a.startswith("-")), None) if argv else None
    only = f"gsrc_mav.commands.{first}"
    for name in ([only] if only in COMMAND_MODULES else COMMAND_MODULES):
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ScenarioError, CliError) as e:
        print(f"gsrc-mav {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gsrc-mav {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
