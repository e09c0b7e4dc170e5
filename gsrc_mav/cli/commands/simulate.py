"""``gsrc-mav simulate``: Monte Carlo of named schemes in the discrete-event simulator (docs/design.md §5)."""

from __future__ import annotations

import argparse
import sys

from ...model.scenario import ScenarioError
from .common import (
    add_scenario_args,
    add_seed_arg,
    add_vehicles_arg,
    positive_int,
    print_json,
    scenario_from_args,
    stderr_console,
)


def register(sub) -> None:
    p = sub.add_parser("simulate", help="Monte Carlo of schemes in the simulator",
                       description="Run N episodes of each scheme and report MSE (Eq. 9) mean +- 95% CI.")
    add_scenario_args(p)
    p.add_argument("--scheme", default="tucf,vaqom", help="comma list of scheme names, or 'all' "
                   "(built in: tucf, vaqom, deeppro, gsrc, feedback; more in the scenario's schemes:)")
    p.add_argument("--runs", type=positive_int, default=1000, help="episodes per scheme (paper: 1000)")
    add_vehicles_arg(p, "a fleet of N vehicles, each its own draws, trajectory, generator, link and queue, sharing "
                     "the BS's TTIs as fleet.sharing says; MSE per vehicle and over the fleet")
    add_seed_arg(p, "master seed; run r uses SeedSequence(seed).spawn()[r]")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[SCHEME=]FILE",
                   help="DQN weights for dqn-generator schemes (default: the shipped checkpoint)")
    p.add_argument("--allow-scenario-mismatch", action="store_true",
                   help="use a DQN checkpoint trained on another scenario (same action space) anyway")
    p.add_argument("--engine", choices=("auto", "array", "event"), default="auto",
                   help="array: all runs at once as arrays (same numbers as event, run by run); event: one episode "
                   "at a time through the event loop; auto (default): array where the scheme's generator and "
                   "channel allow it, else event (said on stderr)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of a table")
    p.set_defaults(run=run)


def parse_schemes(text: str, known) -> list[str]:
    from ..main import CliError

    names = list(known) if text.strip() == "all" else [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise CliError("--scheme: give at least one scheme")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise CliError(f"--scheme: unknown scheme {unknown[0]!r}; known: {', '.join(known)}")
    return list(dict.fromkeys(names))


def parse_checkpoints(items: list[str], schemes: list[str]) -> dict[str, str]:
    """``FILE`` applies to every dqn scheme, ``SCHEME=FILE`` to one."""
    out: dict[str, str] = {}
    for item in items:
        if "=" in item and item.split("=", 1)[0] in schemes:
            name, path = item.split("=", 1)
            out[name] = path
        else:
            out.update({s: item for s in schemes if s not in out})
    return out


def run(args: argparse.Namespace) -> int:
    from ...model.metrics import summarise, summarise_fleet
    from ...sim.array import simulate_fleet
    from ..main import CliError

    sc = scenario_from_args(args)
    names = parse_schemes(args.scheme, sc.schemes)
    checkpoints = parse_checkpoints(args.checkpoint, names)
    n_vehicles = sc.fleet.vehicles
    results = {}
    show_progress = not args.json and sys.stderr.isatty()
    console = stderr_console()
    from rich.progress import Progress

    with Progress(console=console, transient=True, disable=not show_progress) as progress:
        for name in names:
            task = progress.add_task(name, total=args.runs * n_vehicles)
            kwargs = {"checkpoint": checkpoints[name]} if name in checkpoints else {}
            if args.allow_scenario_mismatch and sc.schemes[name].generator == "dqn":
                kwargs["allow_scenario_mismatch"] = True
            try:
                fleet = simulate_fleet(sc, name, args.runs, args.seed, args.engine, generator_kwargs=kwargs,
                                       progress=lambda n, task=task: progress.update(task, completed=n),
                                       on_fallback=lambda why: console.print(f"note: {why}"))
            except ValueError as e:
                if args.engine != "array" or isinstance(e, ScenarioError):
                    raise
                raise CliError(f"--engine array: {e}") from None
            # The fleet's figures (docs/design.md §3, "A fleet"; one vehicle: its own), and a fleet's per vehicle.
            results[name] = summarise_fleet(fleet).as_dict()
            if n_vehicles > 1:
                results[name]["vehicles"] = [summarise(eps).as_dict() for eps in fleet]
    if args.json:
        print_json({"scenario": sc.to_dict(), "results": results})
        return 0
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from ...experiments.plan import PAPER_REDUCTIONS

    fleet = f", {n_vehicles} vehicles {sc.fleet.sharing}, MSE the fleet's" if n_vehicles > 1 else ""
    table = Table(title=f"{sc.name}: {args.runs} runs/scheme, seed {args.seed}{fleet}", box=box.SIMPLE_HEAD,
                  pad_edge=False, padding=(0, 1), collapse_padding=True)
    # The paper's Fig. Comparison (c) beside ours where the scenario is a reading of the paper's own (one UAV).
    paper = sc.name in ("paper", "paper-fit") and n_vehicles == 1 and any(n in PAPER_REDUCTIONS for n in results)
    # AoI statistics are in --json; the table keeps to 80 columns.
    cols = ("scheme", "gen·K·queue", "MSE m²", "±95%", "vs tucf", *(("paper",) if paper else ()), "tx/cmd", "loss")
    for col in cols:
        table.add_column(col, justify="left" if col.startswith(("scheme", "gen")) else "right",
                         min_width=17 if col.startswith("gen") else None)
    base = results.get("tucf", {}).get("mse_mean")
    for name, r in results.items():
        s = sc.schemes[name]
        k = sc.k_max_of(s)
        rel = f"{100 * (r['mse_mean'] / base - 1):+.1f}%" if base else "-"
        ref = ((f"{PAPER_REDUCTIONS[name]:+.1f}%" if name in PAPER_REDUCTIONS else "-"),) if paper else ()
        table.add_row(name, f"{s.generator}·{k}·{s.queue}", f"{r['mse_mean']:.2f}", f"{r['mse_ci95']:.2f}", rel,
                      *ref, f"{r['avg_transmissions']:.2f}", f"{r['loss_rate']:.3f}")
    Console().print(table)
    if n_vehicles > 1:
        Console().print(vehicle_table(sc, results))
    return 0


def vehicle_table(sc, results: dict):
    """MSE per vehicle (rows) and scheme (columns); their CIs, losses and AoI are in --json."""
    from rich import box
    from rich.table import Table

    from ...model.fleet import offsets

    table = Table(title="MSE m² per vehicle", box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1),
                  collapse_padding=True)
    table.add_column("vehicle", justify="right")
    table.add_column("offset m", justify="right")
    for name in results:
        table.add_column(name, justify="right")
    for v, off in enumerate(offsets(sc)):
        table.add_row(str(v), ",".join(f"{x:g}" for x in off),
                      *(f"{r['vehicles'][v]['mse_mean']:.2f}" for r in results.values()))
    return table
