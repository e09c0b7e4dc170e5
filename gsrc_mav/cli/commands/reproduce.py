"""``gsrc-mav reproduce``: every result of Section V as PNG figures, CSV/JSON numbers and report.md; with
``--calibrate``, the calibration of the constants the paper does not state (calibration.md, paper-fit.yaml)."""

from __future__ import annotations

import argparse
import shlex
import sys

from ...experiments.plan import HARD_POINTS
from ...rl.config import DEFAULT_PRESET, PRESETS
from .common import add_seed_arg, positive_int, print_json, stderr_console


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(","))
    except ValueError:
        seeds = ()
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative integers separated by commas, got {text!r}")
    return seeds


def _hard_points(text: str) -> tuple[tuple[str, int, int], ...]:
    """KEY=NxM,...: N training seeds at point KEY, each the best of M members (--hard-points); "" for none."""
    out = []
    for part in filter(None, text.split(",")):
        key, _, spec = part.partition("=")
        n, _, m = spec.partition("x")
        if not key or not n.isdigit() or not m.isdigit() or int(n) < 1 or int(m) < 1:
            raise argparse.ArgumentTypeError(f"expected KEY=NxM[,KEY=NxM...] (N seeds, each the best of M members; "
                                             f"positive counts), got {text!r}")
        out.append((key, int(n), int(m)))
    if len({k for k, _, _ in out}) != len(out):
        raise argparse.ArgumentTypeError(f"a point named twice in {text!r}")
    return tuple(out)


def _bandwidths(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(s) * 1e3 for s in text.split(","))
    except ValueError:
        values = ()
    if not values or any(not (0 < v < float("inf")) for v in values) or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"expected distinct positive bandwidths in kHz separated by commas, got "
                                         f"{text!r}")
    return values


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce Section V (figures, numbers, report.md), or calibrate",
                       description="Fig. Comparison (a-c) for the line and random trajectories of the scenarios "
                                   "paper and paper-fit, Fig. MSE_K_T (a, b) and Fig. Ave_MSE, with the feedback "
                                   "baseline everywhere. DeepPro and GSRC are retrained at every point with every "
                                   "training seed. With --calibrate: sweep the bandwidth B and the comparison's "
                                   "link for TUCF/VA-QOM, and write calibration.md and paper-fit.yaml.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--calibrate", action="store_true", help="run the calibration grid instead of Section V")
    p.add_argument("--runs", type=positive_int, default=None, help="episodes per scheme and point "
                   "(default 1000, quick 50)")
    p.add_argument("--episodes", type=positive_int, default=None, help="training episodes per DQN and seed "
                   "(default 1000, quick 60)")
    p.add_argument("--dqn-runs", type=positive_int, default=None, help="runs per training seed of a DQN point "
                   "(default: --runs)")
    p.add_argument("--train-seeds", type=_seeds, default=None, metavar="S,S,...",
                   help="training seeds of every DQN point (default 1,2,3,4,5)")
    p.add_argument("--hard-points", type=_hard_points, default=None, metavar="KEY=NxM,...",
                   help="N training seeds at point KEY (the --train-seeds and the next integers after the largest), "
                        "each the best of M candidate trainings on held-out draws (default "
                        f"{','.join(f'{k}={n}x{m}' for k, n, m in HARD_POINTS)}: where five seeds spread beyond 2x "
                        "and their CI did not cover a rerun on another CPU path; \"\" for none)")
    p.add_argument("--preset", choices=PRESETS, default=DEFAULT_PRESET,
                   help=f"the DQN configuration every training uses (gsrc_mav.rl.config.preset; default "
                        f"{DEFAULT_PRESET})")
    p.add_argument("--bandwidths-khz", type=_bandwidths, default=None, metavar="B,B,...",
                   help="with --calibrate: the bandwidths swept (default 100,150,200,300,500,1000)")
    p.add_argument("--fixed-only", action="store_true", help="with --calibrate: TUCF and VA-QOM only, no training "
                   "(the VA-QOM column of the table; no paper-fit.yaml)")
    p.add_argument("--quick", action="store_true", help="smoke-test sizes: fewer points, runs and episodes")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: a process pool (default); ray: Ray tasks (pip install -e '.[cluster]')")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="with --executor ray: the cluster to join (e.g. ray://head:10001 or auto); default: start "
                        "a local Ray instance with --workers CPUs")
    p.add_argument("--workers", type=positive_int, default=2, help="worker processes, or local Ray CPUs (default 2)")
    add_seed_arg(p, "seed of the evaluation runs")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field of the scenarios at every point (e.g. channel.environment=suburban)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ...experiments import CalibrationPlan, Plan, calibrate, reproduce
    from ...experiments.executors import ExecutorError, make_executor
    from ...experiments.plan import reproduce_jobs
    from ...model.scenario import load_scenario
    from ..main import CliError

    load_scenario("paper", args.overrides)  # validate the overrides once, before any process starts
    for flag, given in (("--bandwidths-khz", args.bandwidths_khz), ("--fixed-only", args.fixed_only)):
        if given and not args.calibrate:
            raise CliError(f"{flag} needs --calibrate")
    try:
        executor = make_executor(args.executor, args.workers, args.ray_address)
    except ExecutorError as e:
        raise CliError(str(e)) from None
    kw = dict(runs=args.runs, episodes=args.episodes, train_seeds=args.train_seeds, dqn_runs=args.dqn_runs,
              eval_seed=args.seed, preset=args.preset)
    if args.hard_points is not None and args.calibrate:
        raise CliError("--hard-points is Section V's; the calibration trains --train-seeds at every B")
    if args.calibrate:
        quick = dict(runs=50, episodes=60, bandwidths_hz=(150e3, 1e6)) if args.quick else {}
        quick.update({k: v for k, v in {**kw, "bandwidths_hz": args.bandwidths_khz}.items() if v is not None})
        if args.fixed_only:
            quick["train_seeds"] = ()
        plan = CalibrationPlan(**quick)
    else:
        kw["hard_points"] = args.hard_points
        try:
            plan = Plan.quick_plan(**kw) if args.quick else Plan(**{k: v for k, v in kw.items() if v is not None})
            reproduce_jobs(plan, tuple(args.overrides))   # a hard point that names no point: one line, now
        except ValueError as e:
            raise CliError(str(e)) from None
    command = "gsrc-mav reproduce " + shlex.join(sys.argv[2:] if sys.argv[1:2] == ["reproduce"] else
                                                  [f"--out={args.out}"] + (["--quick"] if args.quick else []))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = stderr_console()
    with Progress(TextColumn("calibrate" if args.calibrate else "reproduce"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.description}"), TimeElapsedColumn(), console=console,
                  disable=args.json or not sys.stderr.isatty()) as progress:
        task = progress.add_task("", total=None)

        def tick(n, total, what):
            progress.update(task, completed=n, total=total, description=what)

        try:
            if args.calibrate:
                out = calibrate(plan, Path(args.out), command, executor, tuple(args.overrides), tick)
            else:
                out = reproduce(plan, Path(args.out), command, executor, tuple(args.overrides), tick)
        except ExecutorError as e:
            raise CliError(str(e)) from None
    if args.json:
        print_json(out)
    else:
        from rich.console import Console

        extra = (f"; paper-fit: B = {out['chosen']['bandwidth_hz'] / 1e3:g} kHz, {out['chosen']['reading']}, "
                 f"distance {out['chosen']['distance_pp']:.1f} pp" if args.calibrate and out["scenario"] else "")
        Console().print(f"wrote {out['report']} and {len(out['figures'])} figures in {out['wall_seconds']:.0f} s"
                        + extra)
    return 0
