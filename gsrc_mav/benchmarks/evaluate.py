"""Where a reproduce job's evaluation time goes: the array engine's summary, the curves (Fig. Comparison's
error-over-time curves and run 0's track) and, for a DQN, its forward passes, per scheme.

Each scheme is evaluated as a reproduce job does (:func:`gsrc_mav.experiments.jobs.evaluate`, in its parts) on the
same scenario and seed, in this one process: ``--runs`` runs through the array engine for the summary, then the
first ``--track-runs`` of them for the curves (:func:`~gsrc_mav.experiments.jobs.error_curves`: the array engine
again, recording each run's error at Eq. 9's samples, and run 0 through the event engine for its track). A DQN
scheme flies the shipped policy of the scenario; the time spent in its Q-network (the forward passes, batched over
runs in the array engine, one state at a time in the event engine) is timed inside each part. The last column is
what an evaluation costs with the curves against without them, measured in the same run. The first evaluation of
each scheme is preceded by a short warm-up (imports, the array engine's compiled kernel, the checkpoint's first
load).
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager

from ..cli.commands.common import add_scenario_args, positive_int, print_json, scenario_from_args


def add_args(p: argparse.ArgumentParser) -> None:
    from ..experiments.plan import TRACK_RUNS

    add_scenario_args(p)
    p.add_argument("--runs", type=positive_int, default=1000, help="runs per scheme for the summary (array engine)")
    p.add_argument("--track-runs", type=positive_int, default=TRACK_RUNS,
                   help=f"runs of the curves (default {TRACK_RUNS}, as reproduce): the array engine recording "
                        "errors, run 0 also through the event engine for its track")
    p.add_argument("--scheme", default="tucf,vaqom,gsrc", help="comma list of schemes (default tucf,vaqom,gsrc)")
    p.add_argument("--json", action="store_true")


@contextmanager
def _forward_timer():
    """Seconds spent in the DQN generator's ``action`` / ``commands`` (a ``commands`` call that falls back to
    ``action`` for a near-tie is counted once)."""
    from ..rl.policy import DqnGenerator

    spent = [0.0]
    depth = [0]
    originals = {name: getattr(DqnGenerator, name) for name in ("action", "commands")}

    def wrap(fn):
        def timed(self, *a, **kw):
            depth[0] += 1
            t0 = time.perf_counter()
            try:
                return fn(self, *a, **kw)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    spent[0] += time.perf_counter() - t0
        return timed

    for name, fn in originals.items():
        setattr(DqnGenerator, name, wrap(fn))
    try:
        yield spent
    finally:
        for name, fn in originals.items():
            setattr(DqnGenerator, name, fn)


def measure(sc, name: str, runs: int, track_runs: int) -> dict:
    """Seconds of the summary, of the curves, and of the forward passes inside each, for one scheme."""
    from ..experiments.jobs import error_curves
    from ..model.metrics import summarise
    from ..sim.array import simulate_runs

    summarise(simulate_runs(sc, name, min(runs, 8), 12345))   # warm-up
    error_curves(sc, name, (0, 1), 12345)
    with _forward_timer() as fwd:
        t0 = time.perf_counter()
        summarise(simulate_runs(sc, name, runs, 0))
        summary = time.perf_counter() - t0
        summary_fwd = fwd[0]
        t0 = time.perf_counter()
        error_curves(sc, name, (0, min(runs, track_runs)), 0)
        curves = time.perf_counter() - t0
        curves_fwd = fwd[0] - summary_fwd
    return {"summary_s": summary, "summary_forward_s": summary_fwd, "curves_s": curves, "curves_forward_s": curves_fwd,
            "summary_ms_per_run": 1e3 * summary / runs, "curves_ms_per_run": 1e3 * curves / min(runs, track_runs),
            "with_curves_over_without": (summary + curves) / summary}


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.simulate import parse_schemes

    sc = scenario_from_args(args)
    out = {name: measure(sc, name, args.runs, args.track_runs) for name in parse_schemes(args.scheme, sc.schemes)}
    if args.json:
        print_json({"schemes": out, "runs": args.runs, "track_runs": args.track_runs, "n_tti": sc.timing.n_tti})
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"bench evaluate: summary over {args.runs} runs (array engine), curves over "
                    f"{min(args.runs, args.track_runs)} runs (array engine; run 0's track by the event engine), "
                    f"N_TTI = {sc.timing.n_tti}")
    for col in ("scheme", "summary s", "of it DQN", "curves s", "of it DQN", "summary ms/run", "curves ms/run",
                "with / without curves"):
        t.add_column(col, justify="left" if col == "scheme" else "right")
    for k, v in out.items():
        t.add_row(k, f"{v['summary_s']:.2f}", f"{v['summary_forward_s']:.2f}", f"{v['curves_s']:.2f}",
                  f"{v['curves_forward_s']:.2f}", f"{v['summary_ms_per_run']:.3f}", f"{v['curves_ms_per_run']:.2f}",
                  f"{v['with_curves_over_without']:.1f}x")
    Console().print(t)
    return 0
