"""Arguments and output helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from rich.console import Console

from ...model.scenario import Scenario, load_scenario
from ...records import dump_json


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="a built-in scenario name or a YAML file (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one scenario field, e.g. --set link.k_max=5 (repeatable)")


def add_radio_arg(p: argparse.ArgumentParser) -> None:
    from ...model.scenario import RADIO_PRESETS

    p.add_argument("--radio", default=None, choices=tuple(RADIO_PRESETS), metavar="NAME",
                   help=f"a telemetry radio between the sides, {', '.join(RADIO_PRESETS)} (docs/radio.md); the "
                        "same as --set radio.preset=NAME (default: the scenario's, clean)")


def add_vehicles_arg(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--vehicles", type=positive_int, default=None, metavar="N",
                   help=f"{help}; the same as --set fleet.vehicles=N (default: the scenario's, 1)")


def scenario_overrides(args: argparse.Namespace) -> list[str]:
    """--set assignments, with --radio NAME as radio.preset=NAME and --vehicles N as fleet.vehicles=N ahead of
    them (an explicit --set wins)."""
    radio = getattr(args, "radio", None)
    vehicles = getattr(args, "vehicles", None)
    return (([f"radio.preset={radio}"] if radio else []) + ([f"fleet.vehicles={vehicles}"] if vehicles else [])
            + list(args.overrides))


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    return load_scenario(args.scenario, scenario_overrides(args))


def fleet_refusal(sc: Scenario) -> str | None:
    """Why the socket system cannot run this scenario's fleet, or None: several vehicles share one radio network
    only on TDM slots (docs/radio.md, "A fleet on one radio network")."""
    if not sc.radio.enabled:
        return None
    from ...model.radio.network import network_error

    return network_error(sc.radio, sc.fleet.vehicles)


# The flags below mean the same in every process that takes them (bs, vehicle, proxy, up, train, ...); one
# declaration each keeps their parsing and validation alike, and the caller says what the flag does there.

def add_scheme_arg(p: argparse.ArgumentParser, role_help: str, default: str | None = "tucf") -> None:
    """``--scheme NAME``, required where ``default`` is None."""
    p.add_argument("--scheme", default=default, required=default is None,
                   help=role_help if default is None else f"{role_help} (default: {default})")


def add_seed_arg(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--seed", type=seed_int, default=0, help=f"{help} (default: 0)")


def add_epoch_arg(p: argparse.ArgumentParser, default_help: str) -> None:
    """``--epoch UNIX_SECONDS``, t = 0 of the shared clock; ``default_help`` says where it comes from without it."""
    p.add_argument("--epoch", type=epoch_float, default=None, metavar="UNIX_SECONDS",
                   help=f"shared clock epoch, t = 0 (default: {default_help})")


def add_out_arg(p: argparse.ArgumentParser, help: str, metavar: str = "DIR", required: bool = False) -> None:
    p.add_argument("--out", default=None, required=required, metavar=metavar, help=help)


def add_signing_key_arg(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help=f"{help}. The key is never logged or written.")


def out_dir(args: argparse.Namespace) -> Path | None:
    """``--out DIR``, created; None without it."""
    from ..main import CliError

    if not args.out:
        return None
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"--out: cannot create {args.out}: {e.strerror}") from None
    return Path(args.out)


def signing_key(args: argparse.Namespace) -> bytes | None:
    """The key ``--signing-key FILE`` holds; None without the flag."""
    if args.signing_key is None:
        return None
    from ...mavlink.signing import SigningKeyError, load_key
    from ..main import CliError

    if not args.signing_key:    # read as a path, "" is the working directory
        raise CliError("--signing-key: expected a file name, got ''")
    try:
        return load_key(args.signing_key)
    except SigningKeyError as e:
        raise CliError(f"--signing-key: {e}") from None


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
nonneg_int = _int_at_least(0, "a non-negative integer")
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
    # From 1973 to 5138: a Unix time in seconds, not an emulated time (too small) or milliseconds (too large).
    if not 1e8 <= v < 1e11:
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
