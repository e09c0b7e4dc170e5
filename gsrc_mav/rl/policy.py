"""The trained policy as a command generator: A_i = argmax_A Q(S_i, A; theta) (:class:`DqnGenerator`), and the
stacked members' greedy policies as one generator (:class:`StackedGreedy`, the stacked trainer's scorings)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..model.scenario import Scenario
from ..model.trajectories import TargetTrajectory
from .env import ObservationSpec, action_table

if TYPE_CHECKING:
    from .dqn import QNetwork, TrainResult
    from .fused import FusedStep

class _Sends:
    """What a greedy generator sent last, m_{i-1} T (the relative-last state's; None until it sends): the BS knows
    its own commands, so the generator keeps them, in every engine and in the socket BS alike."""

    actions: np.ndarray
    target: TargetTrajectory
    last: np.ndarray | None = None

    def reset(self) -> None:
        self.last = None

    def _send(self, action):
        """The command(s) of ``action`` (an index, or one per run), remembered as m_{i-1} T for the next TTI."""
        m = self.actions[action]
        self.last = m * self.target.tti
        return m


class DqnGenerator(_Sends):
    """A_i = argmax_A Q(S_i, A; theta): the trained policy as a :class:`~gsrc_mav.model.generators.CommandGenerator`."""

    def __init__(self, q_network: QNetwork, obs_spec: ObservationSpec, actions: np.ndarray,
                 target: TargetTrajectory):
        self.q_network = q_network.eval()
        self.obs_spec = obs_spec
        self.actions = actions
        self.target = target
        # The relative-queue state: the engines pass ``queue``, the displacement the UAV's queue still holds.
        self.uses_queue = obs_spec.uses_queue

    def action(self, i: int, t_gen: float, p_prev: np.ndarray, queue: np.ndarray | None = None) -> int:
        return single_action(self.q_network, self.obs_spec.encode(p_prev, t_gen, self.target.g(i),
                                                                  self.target.g(i - 1), queue, self.last))

    def command(self, i, t_gen, p_prev, queue=None):
        return self._send(self.action(i, t_gen, p_prev, queue))

    def commands(self, i, t_gen, p_prev, targets=None, queue=None):
        """m_i of every run (the array engine): one batched forward pass, every row equal to :meth:`command`
        (:func:`greedy_rows`)."""
        obs = encode_targets(self.obs_spec, self.target, i, t_gen, p_prev, targets, queue, self.last)
        with torch.no_grad():
            q = self.q_network(torch.from_numpy(obs))
        return self._send(greedy_rows(q.numpy(), obs, lambda r: self.q_network))


def encode_targets(obs_spec: ObservationSpec, target: TargetTrajectory, i: int, t_gen: float, p_prev: np.ndarray,
                   targets: np.ndarray | None, queue: np.ndarray | None = None,
                   last: np.ndarray | None = None) -> np.ndarray:
    """S_i of every run of the array engine at TTI i: g_i and g_{i-1} from the shared target, or from ``targets``
    (R, N_TTI + 1, 3), each run's own; ``queue`` (R, 3) the queued displacement (relative-queue)."""
    if targets is None:
        return obs_spec.encode_batch(p_prev, t_gen, target.g(i), target.g(i - 1), queue, last)
    return obs_spec.encode_batch(p_prev, t_gen, targets[:, i], targets[:, i - 1], queue, last)


def single_action(q_network: QNetwork, obs: np.ndarray) -> int:
    """argmax_A Q(obs, A) by one unbatched forward pass (:meth:`DqnGenerator.action`'s arithmetic)."""
    with torch.no_grad():
        return int(q_network(torch.from_numpy(np.ascontiguousarray(obs))).argmax())


def greedy_rows(q: np.ndarray, obs: np.ndarray, network_of: Callable[[int], QNetwork]) -> np.ndarray:
    """The argmax of each row of batched Q-values ``q`` (overwritten). A batched matrix product rounds differently
    from the single one :meth:`DqnGenerator.action` runs, so a row whose two best Q-values lie within that rounding
    is decided by that single pass of ``network_of(row)`` on ``obs[row]``: every row is what ``action`` picks."""
    best = q.argmax(axis=1)
    if q.shape[1] > 1:
        rows = np.arange(len(q))
        tol = 1e-5 * (np.abs(q).max(axis=1) + 1.0)     # measured: the two products differ by < 6e-7 of it
        top = q[rows, best]
        q[rows, best] = -np.inf
        for r in np.flatnonzero(top - q.max(axis=1) <= tol).tolist():
            best[r] = single_action(network_of(r), obs[r])
    return best


class StackedGreedy(_Sends):
    """The greedy policies of the K members of a :class:`FusedStep` (:meth:`FusedStep.greedy_networks`'s) as one
    generator over K blocks of ``runs`` runs (member k's the k-th), with one stacked forward pass per TTI."""

    def __init__(self, step: FusedStep, q_networks: Sequence[QNetwork], obs_spec: ObservationSpec,
                 actions: np.ndarray, target: TargetTrajectory, runs: int):
        self.step, self.q_networks, self.runs = step, q_networks, runs
        self.obs_spec, self.actions, self.target = obs_spec, actions, target
        self.uses_queue = obs_spec.uses_queue

    def commands(self, i, t_gen, p_prev, targets=None, queue=None):
        obs = encode_targets(self.obs_spec, self.target, i, t_gen, p_prev, targets, queue, self.last)
        k = len(self.q_networks)
        with torch.no_grad():
            q = self.step.greedy_q_values(torch.from_numpy(obs).view(k, self.runs, -1)).reshape(k * self.runs, -1)
        return self._send(greedy_rows(q.numpy(), obs, lambda r: self.q_networks[r // self.runs]))



def generator_from_result(result: TrainResult, sc: Scenario, target: TargetTrajectory) -> DqnGenerator:
    return DqnGenerator(result.q_network, result.obs_spec, action_table(sc), target)
