"""What a policy over the DQNs' action grid can reach at a point: TUCF's planned commands, the closed-loop
command (g_i - p_{i-1}) / T and the closed loop less what the UAV's queue still flies, (g_i - p_{i-1} - D_i) / T
(D_i the relative-queue state's displacement, what Alg. 3's ACKs let the BS follow), each exact and rounded per axis
to the nearest velocity of the scenario's action grid (V^X x V^Y x V^Z, the 121 actions), flown over a scheme's
link and queue by the array engine on the evaluation draws (1000 runs of master seed 0, as Section V). A DQN seed
far above the rounded closed-loop command did not reach what its actions allow.

    .venv/bin/python examples/action_grid.py --scenario paper-fit --set trajectory.kind=random
    .venv/bin/python examples/action_grid.py --scenario paper --set channel.bandwidth_hz=100000.0 \
        --set trajectory.kind=random --schemes tucf,deeppro,gsrc
"""
from __future__ import annotations

import argparse

import numpy as np

from gsrc_mav.model.draws import stream_keys
from gsrc_mav.model.generators import FeedbackGenerator, PlannedGenerator, velocity_bounds
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl.env import action_table, nearest_actions
from gsrc_mav.sim.array import run_array


class OnTheGrid:
    """``inner``'s commands rounded per axis to the nearest velocity of the action grid."""

    def __init__(self, inner, sc):
        self.inner, self.sc, self.actions = inner, sc, action_table(sc)
        self.uses_position = getattr(inner, "uses_position", True)
        self.uses_queue = getattr(inner, "uses_queue", False)

    def reset(self) -> None:
        self.inner.reset()

    def commands(self, i, t_gen, p_prev, targets=None, **queue):
        return self.actions[nearest_actions(self.sc, self.inner.commands(i, t_gen, p_prev, targets, **queue))]


class QueueClosedLoop(FeedbackGenerator):
    """(g_i - p_{i-1} - D_i) / T clipped to the grid's range: the closed loop less the displacement D_i the UAV's
    queue will still fly from t_{i-1} with the commands in it (the engines pass it: ``uses_queue``)."""

    uses_queue = True

    def commands(self, i, t_gen, p_prev, targets=None, queue=None):
        return super().commands(i, t_gen, np.asarray(p_prev) + queue, targets)


def reach(sc, schemes, runs: int = 1000) -> dict[tuple[str, str], float]:
    """(scheme, generator) -> mean MSE over ``runs`` evaluation runs of each generator below on the scheme's link
    and queue."""
    target = build_trajectory(sc)
    keys = stream_keys(0, runs)
    # The closed-loop command unclipped: rounding to the grid bounds it as the grid does.
    closed_loop = FeedbackGenerator(target, np.full(3, -np.inf), np.full(3, np.inf))
    generators = {"TUCF's planned commands": PlannedGenerator(target),
                  "TUCF's planned commands on the grid": OnTheGrid(PlannedGenerator(target), sc),
                  "closed loop (g_i - p_{i-1}) / T, clipped to the grid's range": FeedbackGenerator(
                      target, *velocity_bounds(sc)),
                  "closed loop on the grid": OnTheGrid(closed_loop, sc),
                  "closed loop less the queue's displacement, clipped to the grid's range": QueueClosedLoop(
                      target, *velocity_bounds(sc)),
                  "closed loop less the queue's displacement on the grid": OnTheGrid(QueueClosedLoop(
                      target, np.full(3, -np.inf), np.full(3, np.inf)), sc)}
    return {(scheme, name): float(run_array(sc, sc.scheme(scheme), keys, gen, target).mse.mean())
            for scheme in schemes for name, gen in generators.items()}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-fit", help="a built-in scenario's name or a YAML file")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--schemes", default="tucf,deeppro", help="comma list: whose link and queue fly the commands")
    ap.add_argument("--runs", type=int, default=1000)
    opts = ap.parse_args()
    sc = load_scenario(opts.scenario, opts.overrides)
    for (scheme, name), mse in reach(sc, opts.schemes.split(","), opts.runs).items():
        spec = sc.scheme(scheme)
        print(f"{scheme} ({spec.link} link, {spec.queue} queue): {name}: {mse:.2f} m^2")
