"""C&C generators at the BS: at TTI start t_{i-1} they turn what the BS knows into m_i.

The BS knows the target waypoints g (paper §II-A), the UAV's reported position p_{i-1} (ideal uplink) and the time.
Every generator implements :class:`CommandGenerator`; the DQN generator (``gsrc_mav.rl.checkpoint``) is registered here
under ``dqn``, so a scheme names its generator and nothing else branches on it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Protocol

import numpy as np

from .scenario import Scenario
from .trajectories import TargetTrajectory


class CommandGenerator(Protocol):
    def reset(self) -> None:
        """Start of an episode."""

    def command(self, i: int, t_gen: float, p_prev: np.ndarray) -> np.ndarray:
        """m_i, a velocity (paper frame, m/s), for TTI i (1-based) generated at t_gen with the UAV at p_prev."""


class BatchCommandGenerator(CommandGenerator, Protocol):
    """A generator the array engine (``gsrc_mav.sim.array``) can run over many runs at once."""

    def commands(self, i: int, t_gen: float, p_prev: np.ndarray, targets: np.ndarray | None = None) -> np.ndarray:
        """m_i of every run, (R, 3) (or (3,) for all): ``p_prev`` (R, 3); ``targets`` the runs' own waypoints
        (R, N_TTI + 1, 3), or None for the generator's target. Row r equals ``command(i, t_gen, p_prev[r])``."""


# A generator that sets ``uses_queue`` reads the displacement the UAV's receiver queue still holds (the engines pass
# ``queue=`` to command / commands: the relative-queue DQN). The socket BS generates from p_{i-1} alone: the proxy
# repeats the frames (Alg. 3) and the BS never hears when a copy was decoded, so it cannot follow the queue
# (station.py refuses such a generator, `up` before anything starts).
SOCKET_QUEUE_REFUSAL = ("observation relative-queue reads the UAV's receiver queue from Alg. 3's ACK timing, which "
                        "the socket BS does not receive (the proxy repeats the frames): run it with simulate or "
                        "reproduce")


def target_rows(target: TargetTrajectory, targets: np.ndarray | None, i: int) -> np.ndarray:
    """g_i of every run: (R, 3) from per-run ``targets``, else the shared target's (3,)."""
    return target.g(i) if targets is None else targets[:, i]


class PlannedGenerator:
    """TUCF's generator: the fixed sequence m_i = (g_i - g_{i-1}) / T, whatever the UAV does."""

    uses_position = False   # open loop: a BS need not wait for the report of p_{i-1}

    def __init__(self, target: TargetTrajectory):
        self.target = target

    def reset(self) -> None:
        pass

    def command(self, i, t_gen, p_prev):
        return (self.target.g(i) - self.target.g(i - 1)) / self.target.tti

    def commands(self, i, t_gen, p_prev, targets=None):
        return (target_rows(self.target, targets, i) - target_rows(self.target, targets, i - 1)) / self.target.tti


class FeedbackGenerator:
    """Beyond the paper: m_i = (g_i - p_{i-1}) / T, clipped per axis to the velocity set's range."""

    def __init__(self, target: TargetTrajectory, lo: np.ndarray, hi: np.ndarray):
        self.target = target
        self.lo, self.hi = lo, hi

    def reset(self) -> None:
        pass

    def command(self, i, t_gen, p_prev):
        return np.clip((self.target.g(i) - p_prev) / self.target.tti, self.lo, self.hi)

    def commands(self, i, t_gen, p_prev, targets=None):
        return np.clip((target_rows(self.target, targets, i) - p_prev) / self.target.tti, self.lo, self.hi)


def velocity_bounds(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    a = sc.actions
    return (np.array([min(a.vx), min(a.vy), min(a.vz)], float), np.array([max(a.vx), max(a.vy), max(a.vz)], float))


GeneratorFactory = Callable[..., CommandGenerator]

GENERATORS: dict[str, GeneratorFactory | str] = {
    "planned": lambda sc, target, **kw: PlannedGenerator(target),
    "feedback": lambda sc, target, **kw: FeedbackGenerator(target, *velocity_bounds(sc)),
}


def register_generator(name: str, factory: GeneratorFactory | str) -> None:
    """Register a factory ``(sc, target, **kwargs) -> CommandGenerator``, or its entry point ``"module:attr"``."""
    GENERATORS[name] = factory


def generator_factory(name: str) -> GeneratorFactory:
    try:
        factory = GENERATORS[name]
    except KeyError:
        raise ValueError(f"unknown generator {name!r}; known: {', '.join(GENERATORS)}") from None
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        factory = GENERATORS[name] = getattr(importlib.import_module(module), attr)
    return factory


def make_generator(name: str, sc: Scenario, target: TargetTrajectory, **kwargs) -> CommandGenerator:
    return generator_factory(name)(sc, target, **kwargs)
