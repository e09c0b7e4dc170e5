"""Receiver queues at the UAV: TUCF's ``latest`` and the paper's VA-QOM (Alg. 4, Eqs. 15-23).

A queue holds decoded commands; its head is the one the UAV executes. Each queued command carries an execution
budget of T that drains while it is the head (docs/design.md §3); a spent command leaves the queue. The queue never
integrates motion itself: the vehicle tells it the time and where the UAV is (``position_now``) and where it was
(``position_at``), so the same queue runs in the simulator and in the vehicle stub.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# Times are floats in seconds; sums like 0.003 - 0.002 miss T by ~1e-19 s. One picosecond absorbs that.
TIME_EPS = 1e-12


def tti_index(t: float, tti: float) -> int:
    """i^E = floor(t / T) + 1 (Eq. 15), robust to float error at TTI boundaries."""
    return int(math.floor(t / tti + 1e-9)) + 1


@dataclass(frozen=True)
class Command:
    """m_i = (v_x, v_y, v_z) generated at t_gen = t_{i-1} (Eq. 7)."""

    i: int
    t_gen: float
    velocity: np.ndarray


@dataclass
class QueuedCommand:
    command: Command
    t_arrival: float
    remaining: float            # execution budget left, seconds
    t_start: float | None = None  # when it first became the head
    aoi: float = 0.0            # as of the last ranking
    voi: float = 0.0
    si: float = 1.0


PositionAt = Callable[[float], np.ndarray]


def aoi(t: float, t_gen: float) -> float:
    """AoI(m) = t - t_gen (Eq. 17)."""
    return t - t_gen


def voi(p_hat: np.ndarray, g_hat: np.ndarray) -> float:
    """VoI(m) = -||p_hat - g_hat|| (Eq. 16)."""
    return -float(np.linalg.norm(p_hat - g_hat))


def semantic_information(aoi_value: float, voi_value: float, tti: float) -> float:
    """SI = u(T - AoI) + u(AoI - T) exp(VoI) (Eqs. 22-23): 1 for a command of this TTI, else exp(VoI).

    At AoI = T exactly both unit steps are 0 in the paper's notation; that instant is every TTI start for the
    previous command, so we follow docs/design.md: SI = 1 iff AoI < T, else exp(VoI).
    """
    if aoi_value < tti - TIME_EPS:
        return 1.0
    return math.exp(voi_value)


class ReceiverQueue:
    """Shared mechanics: budgets, the head, and the hooks the vehicle calls."""

    q_max: int = 1

    def __init__(self, tti: float, budget: bool = True):
        self.tti = tti
        self.budget = budget
        self.entries: list[QueuedCommand] = []
        self.dropped = 0

    @property
    def head(self) -> QueuedCommand | None:
        return self.entries[0] if self.entries else None

    def _entry(self, command: Command, t: float) -> QueuedCommand:
        return QueuedCommand(command, t, self.tti if self.budget else math.inf)

    def receive(self, command: Command, t: float, position_now: np.ndarray, position_at: PositionAt) -> None:
        raise NotImplementedError

    def on_tti_start(self, t: float, position_now: np.ndarray, position_at: PositionAt) -> None:
        """Called at every TTI start t_{i-1}."""

    def on_head_spent(self, t: float, position_now: np.ndarray, position_at: PositionAt) -> None:
        """The head's budget ran out at ``t``: it leaves the queue."""
        self.entries.pop(0)

    def clear(self) -> None:
        """Forget every queued command (a failsafe or a hold): not counted as dropped, none was outranked."""
        self.entries.clear()


class LatestQueue(ReceiverQueue):
    """TUCF: Q_max = 1 ordered by arrival; a newly decoded command replaces the executing one, whatever its age."""

    q_max = 1

    def receive(self, command, t, position_now, position_at):
        if self.entries:
            self.dropped += 1
        self.entries = [self._entry(command, t)]
        self.entries[0].aoi = aoi(t, command.t_gen)


class VaqomQueue(ReceiverQueue):
    """VA-QOM (Alg. 4): rank by semantic information at every TTI start, arrival, and spent head."""

    def __init__(self, tti: float, q_max: int = 10, budget: bool = True):
        super().__init__(tti, budget)
        self.q_max = q_max

    def receive(self, command, t, position_now, position_at):
        self.entries.append(self._entry(command, t))
        self.rerank(t, position_now, position_at)

    def on_tti_start(self, t, position_now, position_at):
        self.rerank(t, position_now, position_at)

    def on_head_spent(self, t, position_now, position_at):
        self.entries.pop(0)
        self.rerank(t, position_now, position_at)

    def rerank(self, t: float, position_now: np.ndarray, position_at: PositionAt) -> None:
        """Alg. 4: AoI (17), l* (18), g_hat (19), i^E (15), p_hat (20-21), VoI (16), SI (22); sort; trim."""
        if not self.entries:
            return
        T = self.tti
        for e in self.entries:
            e.aoi = aoi(t, e.command.t_gen)
        # l*: the freshest command; ties (same generation time cannot occur twice) resolve to the first.
        freshest = min(self.entries, key=lambda e: e.aoi).command
        g_hat = position_at(freshest.t_gen) + T * freshest.velocity
        horizon = tti_index(t, T) * T - t
        for e in self.entries:
            p_hat = position_now + e.command.velocity * horizon
            e.voi = voi(p_hat, g_hat)
            e.si = semantic_information(e.aoi, e.voi, T)
        self.entries.sort(key=lambda e: (-e.si, e.aoi))
        if len(self.entries) > self.q_max:
            self.dropped += len(self.entries) - self.q_max
            del self.entries[self.q_max:]


def queued_displacement(velocities: np.ndarray, remaining: np.ndarray, queued: np.ndarray) -> np.ndarray:
    """The displacement a queue will still produce from the commands in it, had it no other arrival: the sum of
    velocity x remaining budget over its entries, in queue order (head first). velocities (..., Q, 3), remaining
    (..., Q), queued (...,) the entries held. The event engine (a queue's entries) and the array engine (its packed
    queue) both sum through here, so the two give the same floats (the relative-queue state, rl/env.py)."""
    total = np.zeros(velocities.shape[:-2] + (3,))
    for c in range(velocities.shape[-2]):
        held = (c < np.asarray(queued))[..., None]
        total = total + np.where(held, velocities[..., c, :] * remaining[..., c, None], 0.0)
    return total


QueueFactory = Callable[[float, int, bool], ReceiverQueue]

# The receiver queues a scheme may name (``SchemeSpec.queue``): a factory ``(tti, q_max, budget) -> ReceiverQueue``.
QUEUES: dict[str, QueueFactory] = {
    # TUCF's command runs for T from its arrival, then the UAV hovers (Section III): its budget is not optional.
    "latest": lambda tti, q_max, budget: LatestQueue(tti, True),
    "vaqom": lambda tti, q_max, budget: VaqomQueue(tti, q_max, budget),
    # Not the paper's: a plain autopilot's receiver (ArduPilot GUIDED, PX4 OFFBOARD) holds the newest setpoint
    # until the next one replaces it (or its own timeout); used behind the proxy's egress queue.
    "hold": lambda tti, q_max, budget: LatestQueue(tti, False),
}


def register_queue(name: str, factory: QueueFactory) -> None:
    """Register a receiver queue ``(tti, q_max, budget) -> ReceiverQueue``; scenarios may then name it."""
    QUEUES[name] = factory


def make_queue(kind: str, tti: float, q_max: int, budget: bool) -> ReceiverQueue:
    try:
        factory = QUEUES[kind]
    except KeyError:
        raise ValueError(f"unknown queue {kind!r}; known: {', '.join(QUEUES)}") from None
    return factory(tti, q_max, budget)
