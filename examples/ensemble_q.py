"""Two ways to combine two trainings per seed at a hard point, side by side on the evaluation draws (1000 runs of
master seed 0): the better of the two (what ``members`` = 2 keeps, here by the evaluation itself, so an upper bound
on what held-out selection picks) and the greedy policy of their mean Q-values (an ensemble), against the single
trainings. Seeds 2-11 by the default preset, paired (2, 3), (4, 5), ...; docs/deeppro.md, "The branched head".

    .venv/bin/python examples/ensemble_q.py --point B100k --scheme deeppro
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main() -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from ablation import POINTS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--point", default="B100k", choices=sorted(POINTS))
    ap.add_argument("--scheme", default="deeppro", choices=("deeppro", "gsrc"))
    ap.add_argument("--seeds", default="2-11", help="an even count of consecutive training seeds, paired in order")
    args = ap.parse_args()
    lo, hi = (int(x) for x in args.seeds.split("-"))
    seeds = list(range(lo, hi + 1))
    if len(seeds) % 2:
        ap.error("--seeds needs an even count")

    import torch

    from gsrc_mav.model.draws import stream_keys
    from gsrc_mav.rl.backend import cpu_path
    from gsrc_mav.rl.config import DEFAULT_PRESET, preset
    from gsrc_mav.rl.selection import GreedyScorer
    from gsrc_mav.rl.train import train_policies

    torch.set_num_threads(1)
    sc = POINTS[args.point].scenario()
    results = train_policies(sc, args.scheme, preset(DEFAULT_PRESET, 1000), seeds)
    score = GreedyScorer(sc, args.scheme, stream_keys(0, 1000), results[0].obs_spec)

    class MeanQ(torch.nn.Module):
        def __init__(self, nets):
            super().__init__()
            self.nets = torch.nn.ModuleList(nets)

        def forward(self, x):
            return sum(n(x) for n in self.nets) / len(self.nets)

    single = [score(r.q_network) for r in results]
    pairs = range(len(seeds) // 2)
    best = [min(single[2 * k], single[2 * k + 1]) for k in pairs]
    mean_q = [score(MeanQ([results[2 * k].q_network, results[2 * k + 1].q_network]).eval()) for k in pairs]

    def line(name, m):
        return f"{name}: {min(m):.1f}-{max(m):.1f} m^2, {max(m) / min(m):.2f}x, mean {np.mean(m):.1f}"

    path = cpu_path()
    print(f"{args.point} {args.scheme}, {DEFAULT_PRESET}, numpy {path['numpy']} / torch {path['torch']}")
    for name, m in (("single", single), ("better of each pair", best), ("mean-Q ensemble of each pair", mean_q)):
        print(line(name, m))


if __name__ == "__main__":
    main()
