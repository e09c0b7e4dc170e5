"""CPU ms per member of one FusedStep gradient step when K trainings step together (train_stacked's members), at
the robust preset's size (4 -> 64 -> 64 -> 121, LayerNorm, batch 128, Huber), on random transitions, taken as
training takes them: a TTI's gradient steps in one call (``FusedStep.take_steps``; ``--together 1``: one a call).

    .venv/bin/python examples/stacked_step.py                 # K = 1, 5, 10, 15, twice
    .venv/bin/python examples/stacked_step.py --k 1,5 --set batch_size=256
    .venv/bin/python examples/stacked_step.py --k 5 --together 1
"""
import argparse
import dataclasses
import time

import numpy as np
import torch

from gsrc_mav.rl.config import preset
from gsrc_mav.rl.dqn import init_networks
from gsrc_mav.rl.fused import FusedStep, StackedMemory

ap = argparse.ArgumentParser()
ap.add_argument("--k", default="1,5,10,15", help="comma list of member counts")
ap.add_argument("--steps", type=int, default=300, help="timed steps per K")
ap.add_argument("--repeat", type=int, default=2)
ap.add_argument("--together", type=int, default=0, help="gradient steps per call, >= 1 (default: the preset's per TTI)")
ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                help="a DqnConfig field over robust's (int or float values), repeatable")
opts = ap.parse_args()
torch.set_num_threads(1)
cfg = preset("robust", 500)
for o in opts.overrides:
    name, value = o.split("=", 1)
    cfg = dataclasses.replace(cfg, **{name: type(getattr(cfg, name))(value)})
together = opts.together or cfg.gradient_steps
if together < 1:
    ap.error(f"--together must be >= 1, got {together}")


def ms_per_member(k: int) -> float:
    nets = [init_networks(4, 121, cfg, np.random.default_rng(m)) for m in range(k)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    memory, g, n = StackedMemory(k, cfg.memory_size, 4), np.random.default_rng(0), 16_000
    memory.add_batch(g.normal(size=(k, n, 4)).astype(np.float32), g.integers(121, size=(k, n)),
                     g.normal(size=(k, n)).astype(np.float32), g.normal(size=(k, n, 4)).astype(np.float32),
                     np.zeros((k, n), np.float32))
    rngs = [np.random.default_rng(m) for m in range(k)]
    for _ in range(max(1, 24 // together)):    # the same 24 warm-up steps, however many a call
        step.take_steps(memory, rngs, together)
    calls = max(1, opts.steps // together)
    t0 = time.process_time()
    for _ in range(calls):
        step.take_steps(memory, rngs, together)
    return (time.process_time() - t0) / (calls * together) / k * 1e3


for _ in range(opts.repeat):
    print("  ".join(f"K={k}: {ms_per_member(k):.3f}" for k in map(int, opts.k.split(","))),
          f"ms per member-step ({together} a call)", flush=True)
