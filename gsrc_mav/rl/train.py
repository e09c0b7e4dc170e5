"""The ``vectorised`` trainer: Alg. 2 over ``num_envs`` episodes played side by side, K seeds trained in one program
(:func:`train_stacked`; :func:`train_vectorised` is one seed's), and the one place a configuration's trainer is run
(:func:`train_policy`, :func:`train_policies`: ``cfg.trainer`` names it, reference or vectorised).

The loop holds the algorithm's bookkeeping (epsilon, the replay memory, the target copies, model selection) once;
what a gradient step is and how the greedy actions are computed is its learner's (:class:`Learner`, which
:class:`~gsrc_mav.rl.fused.FusedStep` is), so the trainer reads as the reference loop of :mod:`gsrc_mav.rl.dqn`
with batches where that one has single transitions.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch

from ..model.scenario import Scenario, ScenarioError, SchemeSpec
from .backend import StepBackend
from .config import DqnConfig
from .dqn import EpisodeLog, QNetwork, TrainResult, gradient_steps_of, init_networks, linear_schedule
from .dqn import train as train_reference
from .env import action_branches
from .fused import FusedStep, StackedMemory
from .selection import Selector, best_members, member_seeds, score_members


class Learner(Protocol):
    """What the trainer's loop asks of the K members' networks and optimiser (:class:`FusedStep`)."""

    backend: StepBackend    # the arithmetic its steps ran on; its record goes into each checkpoint

    def greedy_actions(self, x: torch.Tensor) -> np.ndarray:
        """argmax_A Q(x, A; theta) of every member, x (K, batch, inputs): (K, batch)."""

    def take_steps(self, memory: StackedMemory, rngs: Sequence[np.random.Generator], count: int) -> list:
        """``count`` gradient steps of every member on batches of ``memory``: each step's TD losses, (count, K)."""

    def sync_target(self) -> None:
        """theta^- = theta."""

    def greedy_networks(self, q_networks: Sequence[QNetwork]) -> list[QNetwork]:
        """The networks whose greedy policies are scored and kept."""

    def end_on_greedy(self) -> None:
        """The members' networks become the greedy policies' (theta_bar's, with a weight average)."""


def train_vectorised(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int,
                     on_episode: Callable[[EpisodeLog], None] | None = None,
                     stop: Callable[[EpisodeLog, QNetwork], bool] | None = None,
                     engine: str = "auto", backend: str | None = None) -> TrainResult:
    """Alg. 2 over ``cfg.num_envs`` episodes played side by side (:class:`~gsrc_mav.rl.vector_env.WaypointVectorEnv`).

    The algorithm is :func:`gsrc_mav.rl.dqn.train`'s: the same replay memory, target network, epsilon-greedy schedule
    (over transitions), RMSprop and gamma. What changes is the bookkeeping of time: each TTI of the batch stores
    ``num_envs`` transitions, picks their actions with one forward pass, and takes ``cfg.gradient_steps`` gradient steps
    every ``cfg.train_frequency`` TTIs. ``cfg.episodes`` counts episodes over all envs, rounded up to whole rounds of
    ``num_envs``; theta^- = theta when the count passes a multiple of N^theta; ``on_episode`` sees every episode's log
    and ``stop`` the last of each round. It is :func:`train_stacked` of one seed."""
    member_log = None if on_episode is None else (lambda _k, log: on_episode(log))
    member_stop = None if stop is None else (lambda logs, nets: stop(logs[0], nets[0]))
    return train_stacked(sc, scheme, cfg, (seed,), member_log, member_stop, engine, backend)[0]


def train_stacked(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seeds: Sequence[int],
                  on_episode: Callable[[int, EpisodeLog], None] | None = None,
                  stop: Callable[[list[EpisodeLog], list[QNetwork]], bool] | None = None,
                  engine: str = "auto", backend: str | None = None) -> list[TrainResult]:
    """:func:`train_vectorised` of every seed in ``seeds`` in one program: K trainings whose gradient steps are
    taken together (:class:`FusedStep` over K members), each with its own generator, environments, memory,
    networks and model selection, drawing what a lone training of its seed draws, in the same order. Returns one
    :class:`TrainResult` per seed, in order; each one's ``seconds`` is the program's time over K.
    ``on_episode(k, log)`` sees member k's episodes; ``stop(last logs, networks)`` may end all of them.
    ``backend``: the gradient steps' (:class:`~gsrc_mav.rl.backend.StepBackend`; None: GSRC_MAV_STEP's)."""
    from .vector_env import WaypointVectorEnv

    torch.set_num_threads(1)
    if cfg.members > 1:
        # Every seed's members in one program, each the lone training of its member seed; then the best of each
        # seed's members on held-out draws. The callbacks see member 0 of each seed.
        m = cfg.members
        member_log = None if on_episode is None else (
            lambda k, log: on_episode(k // m, log) if k % m == 0 else None)
        member_stop = None if stop is None else (lambda logs, nets: stop(logs[::m], nets[::m]))
        expanded = [s for seed in seeds for s in member_seeds(seed, m)]
        trained = train_stacked(sc, scheme, dataclasses.replace(cfg, members=1), expanded, member_log, member_stop,
                                engine, backend)
        return best_members(sc, scheme, cfg, seeds, trained)
    if cfg.trainer != "vectorised":
        raise ScenarioError("dqn.trainer", f"{cfg.trainer!r}: this is the vectorised trainer; train_policy runs the "
                                           "trainer the configuration names")
    if not seeds:
        raise ValueError("train_stacked needs at least one seed")
    rngs = [np.random.default_rng(seed) for seed in seeds]
    envs = [WaypointVectorEnv(cfg.num_envs, sc, scheme, cfg.observation, cfg.trajectories, engine=engine)
            for _ in seeds]
    n_envs, n_actions, obs_dim, n_tti = envs[0].num_envs, len(envs[0].actions), envs[0].obs_spec.dim, envs[0].n_tti
    rounds = -(-cfg.episodes // n_envs)
    members = range(len(seeds))

    # Initialisation of replay memory M, theta and theta^- of every member.
    networks = [init_networks(obs_dim, n_actions, cfg, rng, action_branches(sc)) for rng in rngs]
    q_networks = [q for q, _ in networks]
    total_steps = gradient_steps_of(cfg, rounds * n_tti, n_envs)
    learner: Learner = FusedStep(q_networks, [t for _, t in networks], cfg, total_steps, StepBackend(backend))
    memory = StackedMemory(len(seeds), cfg.memory_size, obs_dim)
    decay_steps = int(cfg.exploration_fraction * cfg.episodes * n_tti)
    selectors = [Selector(sc, scheme, cfg, seed, envs[0].obs_spec) for seed in seeds]

    histories: list[list[EpisodeLog]] = [[] for _ in seeds]
    step = 0            # transitions stored, per member
    tti = 0             # vector steps taken (all envs at once)
    t0 = time.perf_counter()
    obs = [env.reset(seed=int(rng.integers(2**31)))[0] for env, rng in zip(envs, rngs)]
    for _ in range(rounds):
        losses: list[list[float]] = [[] for _ in seeds]
        done = False
        epsilon = cfg.epsilon_start
        while not done:
            # epsilon-greedy action selection, one stacked forward pass for every member's batch.
            epsilon = linear_schedule(cfg.epsilon_start, cfg.epsilon_end, decay_steps, step)
            draws = [(rng.random(n_envs) < epsilon, rng.integers(n_actions, size=n_envs)) for rng in rngs]
            greedy = None
            if not all(explore.all() for explore, _ in draws):
                with torch.no_grad():
                    greedy = learner.greedy_actions(torch.from_numpy(np.stack(obs)))
            stepped = []
            for k in members:
                explore, actions = draws[k]
                if cfg.guide:   # a share of the exploratory actions is the closed loop's (drawn only where on)
                    actions = np.where(rngs[k].random(n_envs) < cfg.guide, envs[k].closed_loop_actions(), actions)
                if greedy is not None:
                    actions = np.where(explore, actions, greedy[k])
                # The BS observes S_{i+1} and R_i of every episode.
                stepped.append((actions, *envs[k].step(actions)))
            actions, next_obs, rewards, terminated, truncated, info = zip(*stepped)
            memory.add_batch(np.stack(obs), np.stack(actions),
                             cfg.learned_rewards(np.stack(rewards)).astype(np.float32), np.stack(next_obs),
                             np.stack(terminated).astype(np.float32))
            step += n_envs
            tti += 1
            done = bool(terminated[0].all() or truncated[0].all())  # one episode length: every batch ends together

            if step > cfg.learning_starts and tti % cfg.train_frequency == 0:
                for step_losses in learner.take_steps(memory, rngs, cfg.gradient_steps):
                    for k, loss in zip(members, step_losses):
                        losses[k].append(loss)
            obs = list(next_obs)

        # Bookkeeping; theta^- = theta every N^theta episodes; the autoreset step (NEXT_STEP) starts the next round.
        before = len(histories[0])
        last = []
        for k in members:
            loss = float(np.mean(losses[k])) if losses[k] else math.nan
            logs = [EpisodeLog(before + j + 1, float(m), float(epsilon), loss) for j, m in enumerate(info[k]["mse"])]
            histories[k] += logs
            last.append(logs[-1])
            if on_episode is not None:
                for log in logs:
                    on_episode(k, log)
        if not cfg.target_every_steps and len(histories[0]) // cfg.target_every > before // cfg.target_every:
            learner.sync_target()
        score_members(selectors, len(histories[0]), q_networks, learner)
        if stop is not None and stop(last, q_networks):
            break
        obs = [env.step(np.zeros(n_envs, np.int64))[0] for env in envs]
    learner.end_on_greedy()
    seconds = (time.perf_counter() - t0) / len(seeds)
    return [selectors[k].finish(TrainResult(q_networks[k], cfg, envs[k].obs_spec, histories[k], seconds, step,
                                            step_backends=[dict(r) for r in learner.backend.record]))
            for k in members]


def train_policy(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int,
                 on_episode: Callable[[EpisodeLog], None] | None = None,
                 stop: Callable[[EpisodeLog, QNetwork], bool] | None = None) -> TrainResult:
    """One training by the trainer ``cfg.trainer`` names: Alg. 2's reference loop (:func:`gsrc_mav.rl.dqn.train`)
    or :func:`train_vectorised`."""
    if cfg.trainer == "vectorised":
        return train_vectorised(sc, scheme, cfg, seed, on_episode, stop)
    return train_reference(sc, scheme, cfg, seed, on_episode, stop)


def train_policies(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seeds: Sequence[int]) -> list[TrainResult]:
    """:func:`train_policy` of every seed: the vectorised trainer's in one program (:func:`train_stacked`: each
    seed's training the one it would be alone), the reference loop's one after another."""
    if cfg.trainer == "vectorised":
        return train_stacked(sc, scheme, cfg, tuple(seeds))
    return [train_reference(sc, scheme, cfg, seed) for seed in seeds]


