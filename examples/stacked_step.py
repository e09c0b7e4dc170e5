"""CPU ms per member of one FusedStep gradient step when K trainings step together (train_stacked's members), at
the robust preset's size (4 -> 64 -> 64 -> 121, LayerNorm, batch 128, Huber), on random transitions.

    .venv/bin/python examples/stacked_step.py                 # K = 1, 5, 10, 15, twice
    .venv/bin/python examples/stacked_step.py --k 1,5 --set batch_size=256
"""
import argparse
import dataclasses
import time

import numpy as np
import torch

from gsrc_mav.rl.config import preset
from gsrc_mav.rl.dqn import FusedStep, StackedMemory, _networks

ap = argparse.ArgumentParser()
ap.add_argument("--k", default="1,5,10,15", help="comma list of member counts")
ap.add_argument("--steps", type=int, default=300, help="timed steps per K")
ap.add_argument("--repeat", type=int, default=2)
ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                help="a DqnConfig field over robust's (int or float values), repeatable")
opts = ap.parse_args()
torch.set_num_threads(1)
cfg = preset("robust", 500)
for o in opts.overrides:
    name, value = o.split("=", 1)
    cfg = dataclasses.replace(cfg, **{name: type(getattr(cfg, name))(value)})


def ms_per_member(k: int) -> float:
    nets = [_networks(4, 121, cfg, np.random.default_rng(m)) for m in range(k)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    memory, g, n = StackedMemory(k, cfg.memory_size, 4), np.random.default_rng(0), 16_000
    memory.add_batch(g.normal(size=(k, n, 4)).astype(np.float32), g.integers(121, size=(k, n)),
                     g.normal(size=(k, n)).astype(np.float32), g.normal(size=(k, n, 4)).astype(np.float32),
                     np.zeros((k, n), np.float32))
    rngs = [np.random.default_rng(m) for m in range(k)]
    for _ in range(20):
        step(memory, rngs)
    t0 = time.process_time()
    for _ in range(opts.steps):
        step(memory, rngs)
    return (time.process_time() - t0) / opts.steps / k * 1e3


for _ in range(opts.repeat):
    print("  ".join(f"K={k}: {ms_per_member(k):.3f}" for k in map(int, opts.k.split(","))), "ms per member-step",
          flush=True)
