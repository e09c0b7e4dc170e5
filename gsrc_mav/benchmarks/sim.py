"""Simulator speed: episodes per second for each scheme on a scenario (default: paper).

Every scheme runs the same number of episodes in this one process, so the per-scheme rates are comparable; the
ratio column is each scheme's rate over TUCF's, measured side by side.
"""

from __future__ import annotations

import argparse
import time

from ..cli.commands.common import add_scenario_args, positive_int, print_json, scenario_from_args


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--episodes", type=positive_int, default=200, help="episodes per scheme")
    p.add_argument("--scheme", default="tucf,vaqom,feedback", help="comma list of schemes")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.simulate import parse_schemes
    from ..sim.simulator import run_scheme

    sc = scenario_from_args(args)
    rates = {}
    for name in parse_schemes(args.scheme, sc.schemes):
        run_scheme(sc, name, 5, 12345)  # warm caches and imports
        t0 = time.perf_counter()
        run_scheme(sc, name, args.episodes, 0)
        rates[name] = args.episodes / (time.perf_counter() - t0)
    base = rates.get("tucf") or next(iter(rates.values()))
    if args.json:
        print_json({"episodes_per_s": rates, "ratio_to_tucf": {k: v / base for k, v in rates.items()}})
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"bench sim: {args.episodes} episodes per scheme, N_TTI = {sc.timing.n_tti}")
    t.add_column("scheme")
    t.add_column("episodes/s", justify="right")
    t.add_column("TTIs/s", justify="right")
    t.add_column("ratio to tucf", justify="right")
    for k, v in rates.items():
        t.add_row(k, f"{v:.0f}", f"{v * sc.timing.n_tti:.0f}", f"{v / base:.2f}")
    Console().print(t)
    return 0
