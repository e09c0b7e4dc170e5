"""Arguments and output helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from rich.console import Console

from ...model.scenario import Scenario, load_scenario
from ...records import dump_json


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="a built-in scenario name or a YAML file (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one scenario field, e.g. --set link.k_max=5 (repeatable)")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    return load_scenario(args.scenario, args.overrides)


def _int_at_least(lo: int, what: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = lo - 1
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


positive_int = _int_at_least(1, "a positive integer")
seed_int = _int_at_least(0, "a non-negative integer seed")


def _finite_float(positive: bool, what: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not (v > 0 if positive else v >= 0) or v == math.inf:   # nan fails both comparisons
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


positive_float = _finite_float(True, "a finite number > 0")
nonneg_float = _finite_float(False, "a finite number >= 0")


def epoch_float(text: str) -> float:
    v = nonneg_float(text)
    if v < 1e8:  # 1973: a Unix time in seconds, not milliseconds or an emulated time
        raise argparse.ArgumentTypeError(f"expected a Unix time in seconds, got {text!r}")
    return v


def print_json(obj: Any) -> None:
    sys.stdout.write(dump_json(obj) + "\n")
    sys.stdout.flush()


def stderr_console() -> Console:
    return Console(stderr=True)


def on_stop_signals(stop) -> None:
    """SIGINT and SIGTERM call ``stop(name)`` ("SIGINT" / "SIGTERM") instead of killing the process, so its loop
    ends, flushes its files and writes a summary marked partial."""
    import signal

    def handler(signum, _frame):
        stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def signal_exit_code(stopped_by: str | None, default: int = 0) -> int:
    """128 + the signal's number (130 for SIGINT, 143 for SIGTERM), as a shell reports a process it killed."""
    import signal

    if stopped_by in ("SIGINT", "SIGTERM"):
        return 128 + int(getattr(signal, stopped_by))
    return default
