"""CPU seconds per training of one Section V point: its five seeds trained as reproduce trains them
(``train_policies``: the default preset, the seeds in one program), with where the time went and each seed's best
validation score (the same code, seeds and gradient-step backend give the same scores, so two commits' figures
show whether the trainings are the same ones).

    .venv/bin/python examples/train_cost.py                              # line, deeppro, seeds 1-5
    .venv/bin/python examples/train_cost.py --point fit-random --scheme gsrc
    .venv/bin/python examples/train_cost.py --point fit-random --backends compiled,eager,compiled,eager
    .venv/bin/python examples/train_cost.py --point fit-line \
        --preset robust-long-relative,robust-long-relative-branched,robust-long-relative,robust-long-relative-branched

``--backends`` trains the point once per entry, in one process, on that FusedStep backend (GSRC_MAV_STEP):
alternating them measures the two side by side. Run it at two commits alternately (a git worktree of the other on
PYTHONPATH) to compare them: this machine's speed varies from hour to hour, so only figures taken side by side
compare.
"""
import argparse
import os
import time

import numpy as np

from gsrc_mav.experiments import Plan, experiment_points
from gsrc_mav.experiments.jobs import train_policies
from gsrc_mav.rl.config import DEFAULT_PRESET, PRESETS

ap = argparse.ArgumentParser()
ap.add_argument("--point", default="line", help="a point key of reproduce's plan (default line)")
ap.add_argument("--scheme", default="deeppro", choices=("deeppro", "gsrc"))
ap.add_argument("--seeds", default="1,2,3,4,5", help="comma list of training seeds")
ap.add_argument("--episodes", type=int, default=1000, help="the budget reproduce passes (the preset caps it)")
ap.add_argument("--preset", default=DEFAULT_PRESET,
                help=f"a preset, or a comma list trained in turn (alternate them to compare): {', '.join(PRESETS)}")
ap.add_argument("--backends", default="", help="comma list of auto, compiled, eager (default: GSRC_MAV_STEP's)")
opts = ap.parse_args()
points = {p.key: p for ps in experiment_points(Plan()).values() for p in ps}
if opts.point not in points:
    ap.error(f"unknown point {opts.point!r}; known: {', '.join(sorted(points))}")
seeds = tuple(int(s) for s in opts.seeds.split(","))
presets = opts.preset.split(",")
if bad := [p for p in presets if p not in PRESETS]:
    ap.error(f"unknown preset(s) {', '.join(bad)}; known: {', '.join(PRESETS)}")
runs = [(p, b) for p in presets for b in (opts.backends.split(",") if opts.backends else [None])]
for preset, backend in runs:
    if backend is not None:
        os.environ["GSRC_MAV_STEP"] = backend
    t0 = time.process_time()
    results = train_policies(points[opts.point].scenario(), opts.scheme, seeds, opts.episodes, preset)
    cpu = (time.process_time() - t0) / len(seeds)
    backends = "/".join(b["backend"] for b in results[0].step_backends)
    print(f"{opts.point} {opts.scheme} seeds {opts.seeds} ({preset}, {backends} steps): "
          f"{cpu:.2f} CPU s per training (validation scorings {np.mean([r.select_seconds for r in results]):.2f} s "
          "of it)")
    print("best validation score per seed (m^2):", ", ".join(f"{min(m for _, m in r.selection):.1f}" for r in results),
          flush=True)
