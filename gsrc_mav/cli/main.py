"""The ``gsrc-mav`` command line. Each subcommand lives in its own module with ``register`` and ``run``; importing
one never imports torch or sockets until it runs."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ..model.scenario import ScenarioError

# module path -> subcommand; the module defines register(subparsers) and run(args) -> int.
COMMAND_MODULES = [
    "gsrc_mav.cli.commands.simulate",
    "gsrc_mav.cli.commands.channel",
    "gsrc_mav.cli.commands.linktrace",
    "gsrc_mav.cli.commands.scenario",
    "gsrc_mav.cli.commands.bench",
    "gsrc_mav.cli.commands.train",
    "gsrc_mav.cli.commands.reproduce",
    "gsrc_mav.cli.commands.proxy",
    "gsrc_mav.cli.commands.vehicle",
    "gsrc_mav.cli.commands.bs",
    "gsrc_mav.cli.commands.up",
]


class CliError(Exception):
    """A user error the CLI reports on one line with exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad flag on one line (the usage stays one ``--help`` away)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """All subcommands, or with ``only`` (a subcommand name) just that one: a child process of ``gsrc-mav up``
    then skips importing the others (``train`` pulls in torch at registration, seconds on a loaded machine)."""
    parser = Parser(prog="gsrc-mav", description="Goal-oriented semantic UAV control (GSRC): simulator, DQN, "
                                                 "and a MAVLink link emulator.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for name in COMMAND_MODULES:
        if only is None or name.rsplit(".", 1)[1] == only:
            importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    known = {name.rsplit(".", 1)[1] for name in COMMAND_MODULES}
    parser = build_parser(argv[0] if argv and argv[0] in known else None)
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
