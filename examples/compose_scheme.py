"""Try an idea the way a researcher would: compose a scheme from the library's parts and run it.

Here: the closed-loop `feedback` generator, over the proactive repetition link, into the VA-QOM queue, set beside
TUCF on the paper scenario; then a generator of our own (a look-ahead that aims at g_{i+1} halfway) plugged into the
same episode loop without touching the library.

    .venv/bin/python examples/compose_scheme.py --runs 300
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from gsrc_mav.model.draws import stream_key
from gsrc_mav.model.generators import FeedbackGenerator, velocity_bounds
from gsrc_mav.model.metrics import summarise
from gsrc_mav.model.scenario import SchemeSpec, load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.sim.simulator import run_episode, run_scheme


class LookAheadGenerator(FeedbackGenerator):
    """m_i = (g_i - p_{i-1}) / T plus half the target's next step: anticipate the loss of the next command."""

    def command(self, i, t_gen, p_prev):
        nxt = self.target.g(min(i + 1, self.target.n_tti)) - self.target.g(i)
        return np.clip((self.target.g(i) - p_prev + 0.5 * nxt) / self.target.tti, self.lo, self.hi)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    sc = load_scenario("paper")
    # A scheme is generator x link x queue: add one to the scenario's table and it runs like the built-in ones.
    sc = dataclasses.replace(sc, schemes={**sc.schemes,
                                          "fb_pro_vaqom": SchemeSpec("feedback", "proactive", "vaqom")})
    for name in ("tucf", "feedback", "fb_pro_vaqom"):
        s = summarise(run_scheme(sc, name, args.runs, args.seed))
        print(f"{name:14s} MSE {s.mse_mean:9.2f} ± {s.mse_ci95:7.2f}   tx/cmd {s.avg_transmissions:.2f}   "
              f"loss {s.loss_rate:.3f}")

    # A generator of our own, driven by the same episode loop and the same per-run seeds.
    target = build_trajectory(sc)
    gen = LookAheadGenerator(target, *velocity_bounds(sc))
    scheme = SchemeSpec("feedback", "proactive", "vaqom")  # the generator field is only a label here
    results = [run_episode(sc, scheme, stream_key(args.seed, r), gen, target) for r in range(args.runs)]
    s = summarise(results)
    print(f"{'lookahead':14s} MSE {s.mse_mean:9.2f} ± {s.mse_ci95:7.2f}   tx/cmd {s.avg_transmissions:.2f}   "
          f"loss {s.loss_rate:.3f}")


if __name__ == "__main__":
    main()
