"""Section V reproduced: Fig. Comparison (a-c) on both trajectories, Fig. MSE_K_T (a, b) and Fig. Ave_MSE, and the
calibration of the constants the paper does not give.

The pipeline, one module per step: :mod:`.plan` (what runs: the points of every experiment and the flat list of
jobs), :mod:`.jobs` (the work of one job: train, evaluate), :mod:`.executors` (where jobs run: a process pool or a
Ray cluster), :mod:`.aggregate` (training seeds pooled into a point's numbers, reductions and verdicts),
:mod:`.report` (results.json/csv and report.md), :mod:`.figures` (the PNGs) and :mod:`.calibration` (the grid
behind ``paper-fit``).

Every experiment is a list of *points* (a built-in scenario plus ``--set`` overrides). The work is a flat list of
*jobs* — one scheme at one point, with one training seed where the scheme has a DQN — and each job is a pure
function of its inputs (:func:`.jobs.run_job`), so the local process pool and a Ray cluster give the same numbers.
DeepPro and GSRC are trained at every point with every training seed (:func:`.jobs.train_policies`, the one place
training happens; a point's seeds train in one task, their gradient steps taken together, each seed's training the
one it would be alone) and then simulated greedily; the planned schemes and the feedback baseline are simulated as
they are (:func:`.jobs.evaluate`, the one place simulation happens). A DQN point is reported as the mean over its
training seeds with a 95 % CI that includes the training variance, the evaluation CI beside it
(:func:`.aggregate.aggregate`). The sweeps apply the same K_max and T_rep to every scheme
(``Scenario.with_all_proactive``), as docs/design.md §3 says.

Fig. Comparison is drawn for the scenario ``paper`` (our defaults for what the paper omits) and for ``paper-fit``
(those constants calibrated to the paper's three reductions by :func:`.calibration.calibrate`), side by side in
report.md.

Outputs in DIR: PNG figures, CSV and JSON numbers, ``report.md`` (and for the calibration ``calibration.md``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .aggregate import aggregate, collect, lowest_verdict, reduction, seed_spread, trend_verdict
from .calibration import CalibrationPlan, calibrate, distance
from .executors import EXECUTORS, ExecutorError, LocalExecutor, RayExecutor, make_executor
from .figures import draw_figures
from .jobs import evaluate, run_job, run_points, train_policies, train_policy
from .plan import (
    DQN_SCHEMES,
    PAPER_FOUR,
    PAPER_REDUCTIONS,
    SCHEMES,
    Job,
    Plan,
    Point,
    experiment_points,
    reproduce_jobs,
)
from .report import seed_failures, why_we_differ, write_numbers, write_report

__all__ = [
    "DQN_SCHEMES", "EXECUTORS", "PAPER_FOUR", "PAPER_REDUCTIONS", "SCHEMES", "CalibrationPlan", "ExecutorError",
    "Job", "LocalExecutor", "Plan", "Point", "RayExecutor", "aggregate", "calibrate", "collect", "distance",
    "evaluate", "experiment_points", "lowest_verdict", "make_executor", "reduction", "reproduce", "reproduce_jobs",
    "run_job", "seed_failures", "seed_spread", "train_policies", "train_policy", "trend_verdict", "why_we_differ",
]


def reproduce(plan: Plan, out_dir: Path, command: str, executor=None, base_overrides: tuple[str, ...] = (),
              progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    jobs = reproduce_jobs(plan, base_overrides)
    res, wall, executor_desc, timings = run_points(jobs, out_dir, executor, progress)
    data = write_numbers(res, plan, out_dir, wall, executor_desc, timings)
    figures = draw_figures(res, plan, out_dir, base_overrides)
    report = write_report(data, res, plan, out_dir, figures, command, base_overrides)
    return {"out": str(out_dir), "report": str(report), "figures": [str(p) for p in figures],
            "wall_seconds": wall, "jobs": len(jobs), "cpus": os.cpu_count()}
