"""``gsrc-mav reproduce``: every result of Section V as PNG figures, CSV/JSON numbers and report.md."""

from __future__ import annotations

import argparse
import shlex
import sys

from .common import positive_int, print_json, seed_int, stderr_console


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce Section V (figures, numbers, report.md)",
                       description="Fig. Comparison (a-c) for the line and random trajectories, Fig. MSE_K_T (a, b) "
                                   "and Fig. Ave_MSE, with the feedback baseline everywhere. DeepPro and GSRC are "
                                   "retrained for every link condition of the sweeps, in parallel processes.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--runs", type=positive_int, default=None, help="episodes per scheme and point "
                   "(default 1000, quick 50)")
    p.add_argument("--episodes", type=positive_int, default=None, help="training episodes per retrained DQN "
                   "(default 1000, quick 80)")
    p.add_argument("--quick", action="store_true", help="smoke-test sizes: fewer points, runs and episodes")
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes (default 2)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the evaluation runs (training uses seed 1)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field of the paper scenario at every point (e.g. channel.environment=suburban)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ...model.scenario import load_scenario
    from ...sim.experiments import Plan, reproduce

    load_scenario("paper", args.overrides)  # validate the overrides once, before any process starts
    kw = dict(runs=args.runs, episodes=args.episodes, workers=args.workers, eval_seed=args.seed)
    plan = Plan.quick_plan(**kw) if args.quick else Plan(**{k: v for k, v in kw.items() if v is not None})
    command = "gsrc-mav reproduce " + shlex.join(sys.argv[2:] if sys.argv[1:2] == ["reproduce"] else
                                                  [f"--out={args.out}"] + (["--quick"] if args.quick else []))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = stderr_console()
    with Progress(TextColumn("reproduce"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=console, disable=args.json or not sys.stderr.isatty()) as progress:
        task = progress.add_task("", total=None)
        out = reproduce(plan, Path(args.out), command, base_overrides=tuple(args.overrides),
                        progress=lambda n, total, what: progress.update(task, completed=n, total=total,
                                                                        description=what))
    if args.json:
        print_json(out)
    else:
        from rich.console import Console

        Console().print(f"wrote {out['report']} and {len(out['figures'])} figures in {out['wall_seconds']:.0f} s")
    return 0
