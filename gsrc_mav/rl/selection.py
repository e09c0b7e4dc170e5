"""Model selection (a deviation from Alg. 2, ``select_every``): the greedy policy scored on validation draws a few
times over training, the best-scored network kept (SB3's EvalCallback; docs/deeppro.md)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from ..model.scenario import Scenario, SchemeSpec
from .config import HELD_OUT_SEED_BASE, VALIDATION_SEED_BASE, DqnConfig
from .env import ObservationSpec, action_table
from .policy import DqnGenerator, StackedGreedy

if TYPE_CHECKING:
    from .dqn import QNetwork, TrainResult
    from .fused import FusedStep


def validation_seed(train_seed: int) -> int:
    """The master seed of a training's validation draws: VALIDATION_SEED_BASE + seed, never an evaluation seed."""
    return VALIDATION_SEED_BASE + int(train_seed)


def member_seeds(train_seed: int, members: int) -> list[int]:
    """The seeds of a training seed's ``members`` candidate trainings, members * seed + j: disjoint between seeds,
    the seed itself for one member."""
    return [members * int(train_seed) + j for j in range(members)]


def held_out_seed(train_seed: int) -> int:
    """The master seed on which a seed's members' kept networks are compared: HELD_OUT_SEED_BASE + seed, neither an
    evaluation seed nor any member's validation seed."""
    return HELD_OUT_SEED_BASE + int(train_seed)


def best_members(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seeds: Sequence[int],
                 trained: Sequence[TrainResult]) -> list[TrainResult]:
    """Of each seed's ``cfg.members`` trainings (``trained``: seed by seed, member by member, as
    :func:`member_seeds` orders them), the one whose kept network scores best on the seed's held-out draws (ties:
    the first). A kept network's own validation score is the best of its scorings, biased low; the held-out score
    of each is not, so the members compete on equal terms. The result carries every member's scores and, as its
    ``seconds``, all its members' training and the held-out scorings."""
    from ..model.draws import stream_keys

    m = cfg.members
    out = []
    for k, seed in enumerate(seeds):
        group = trained[k * m:(k + 1) * m]
        t0 = time.perf_counter()
        scorer = GreedyScorer(sc, scheme, stream_keys(held_out_seed(seed), cfg.select_runs), group[0].obs_spec)
        scores = [scorer(r.q_network) for r in group]
        scoring = time.perf_counter() - t0
        best = group[int(np.argmin(scores))]
        best.members = [{"seed": s, "held_out_mse": round(score, 4),
                         "validation_mse": round(min(v for _, v in r.selection), 4),
                         "selected_episode": r.selected_episode}
                        for s, score, r in zip(member_seeds(seed, m), scores, group)]
        best.member_seed = member_seeds(seed, m)[int(np.argmin(scores))]
        best.config = cfg
        best.seconds = sum(r.seconds for r in group) + scoring
        best.select_seconds = sum(r.select_seconds for r in group) + scoring
        out.append(best)
    return out

class GreedyScorer:
    """Mean MSE (Eq. 9) of a Q-network's greedy policy over fixed draw streams on the array engine: one batched
    forward pass per TTI for all runs."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec | str, streams: np.ndarray, obs_spec: ObservationSpec):
        from ..model.trajectories import build_trajectory

        self.sc = sc
        self.scheme = sc.scheme(scheme) if isinstance(scheme, str) else scheme
        self.streams = streams
        self.target, self.actions, self.obs_spec = build_trajectory(sc), action_table(sc), obs_spec

    def __call__(self, q_network: QNetwork) -> float:
        from ..sim.array import run_array

        generator = DqnGenerator(q_network, self.obs_spec, self.actions, self.target)
        try:
            return float(np.mean(run_array(self.sc, self.scheme, self.streams, generator, self.target).mse))
        finally:
            q_network.train()


def score_members(selectors: Sequence[Selector], episodes_done: int, q_networks: Sequence[QNetwork],
                  step: FusedStep) -> None:
    """:meth:`Selector.after` of every member of :func:`~gsrc_mav.rl.train.train_stacked` at once: their
    validation runs in one batch of the array engine, the members' greedy policies in one stacked forward pass per
    TTI. Each member's score is the one its own scoring gives (the same runs, and each action the one its network
    picks: :func:`~gsrc_mav.rl.policy.greedy_rows`)."""
    if not selectors[0].due(episodes_done):
        return
    from ..sim.array import run_array

    t0 = time.perf_counter()
    scorer = selectors[0].scorer
    runs = len(scorer.streams)
    q_networks = step.greedy_networks(q_networks)
    generator = StackedGreedy(step, q_networks, scorer.obs_spec, scorer.actions, scorer.target, runs)
    mse = run_array(scorer.sc, scorer.scheme, np.concatenate([s.scorer.streams for s in selectors]), generator,
                    scorer.target).mse
    seconds = (time.perf_counter() - t0) / len(selectors)
    for k, (selector, q_network) in enumerate(zip(selectors, q_networks)):
        selector.record(episodes_done, float(np.mean(mse[k * runs:(k + 1) * runs])), q_network, seconds)


class Selector:
    """``cfg.select_every`` scorings evenly over ``cfg.episodes`` (the last at the end) on ``cfg.select_runs``
    validation runs; :meth:`finish` loads the best-scored weights into the network (ties: the later)."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int, obs_spec: ObservationSpec):
        from ..model.draws import stream_keys

        n = cfg.select_every
        self.marks = sorted({max(1, math.ceil(j * cfg.episodes / n)) for j in range(1, n + 1)}) if n else []
        self.scorer = (GreedyScorer(sc, scheme, stream_keys(validation_seed(seed), cfg.select_runs), obs_spec)
                       if n else None)
        self.scores: list[tuple[int, float]] = []
        self.best: tuple[float, int, dict] | None = None
        self.seconds = 0.0

    def due(self, episodes_done: int) -> bool:
        """Whether ``episodes_done`` passed the next mark (the vectorised trainer ends rounds of num_envs)."""
        return bool(self.marks) and episodes_done >= self.marks[0]

    def after(self, episodes_done: int, q_network: QNetwork) -> None:
        """Score if :meth:`due`."""
        if self.due(episodes_done):
            t0 = time.perf_counter()
            mse = self.scorer(q_network)
            self.record(episodes_done, mse, q_network, time.perf_counter() - t0)

    def record(self, episodes_done: int, mse: float, q_network: QNetwork, seconds: float) -> None:
        """The scoring ``mse`` of ``q_network`` after ``episodes_done`` episodes (``seconds`` its cost)."""
        while self.marks and self.marks[0] <= episodes_done:
            self.marks.pop(0)
        self.seconds += seconds
        self.scores.append((episodes_done, mse))
        if self.best is None or mse <= self.best[0]:
            self.best = (mse, episodes_done, {k: v.clone() for k, v in q_network.state_dict().items()})

    def finish(self, result: TrainResult) -> TrainResult:
        if self.best is None:
            return result
        if self.scores[-1][0] != len(result.history):   # stopped early: score the last network too
            self.marks = [len(result.history)]
            self.after(len(result.history), result.q_network)
        _, episode, weights = self.best
        result.last_weights = {k: v.clone() for k, v in result.q_network.state_dict().items()}
        result.q_network.load_state_dict(weights)   # in place: FusedStep's flat buffer keeps its views
        result.selection, result.selected_episode, result.select_seconds = self.scores, episode, self.seconds
        return result


