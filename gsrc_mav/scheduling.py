"""One scheduling contract for every part of the model that has a deadline, and the one driver that runs them.

The contract (SimPy's habit: the scheduler knows nothing of models, the models nothing of the scheduler):

- A *process* is any object with two methods, in emulated seconds (the paper's time t):

  ``next_deadline() -> float | None``
      When the object next needs time to act on its own, or None when nothing is due unless an input comes (a
      command arrives, a frame is submitted). It is a pure query, cheap, and may be asked any number of times;
      an object computes it afresh from its state each time, so an input that moves a deadline needs no call
      to the driver.
  ``fire(t)``
      Act at ``t``, the value ``next_deadline()`` just returned. It must make progress: afterwards the object
      is due later than ``t``, or at ``t`` again only for a further step that it counts (the next of K_max
      repetitions sent at once when T_rep = 0). It may change other processes' deadlines (an arrival gives
      the UAV a budget to spend); the driver asks every process again before the next step.

- :class:`Scheduler` fires the earliest deadline among its processes, one at a time, in time order; equal
  deadlines fire in the order the processes were added, so a runtime states its tie rule by the order it adds
  them (the vehicle: the TTI ticker, then the receiver; the simulator: each command's link in command order).
  ``run_until(t)`` fires every deadline before ``t`` (``inclusive=True``: at or before ``t``); the caller then
  applies its input at ``t``. A process added with ``transient=True`` is dropped once it has nothing due.

- The same driver runs on two clocks: the simulator calls ``run_until`` with simulated times, the socket
  processes with ``clock.emulated(wall_now)`` and sleep until ``clock.wall(next_deadline())`` (wall =
  epoch + t * time_scale, docs/design.md §2); :meth:`Scheduler.next_wall` and :meth:`Scheduler.run_until_wall`
  do that conversion. A process is always fired at its own emulated deadline, never at the (later) wall time
  the runtime woke up, so a late wake-up delays side effects on sockets but never changes the model's numbers.

Nothing here imports from the project: the model implements the contract by shape, not by inheritance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol


class Process(Protocol):
    def next_deadline(self) -> float | None:
        """Emulated time of the next event this object owes, or None."""

    def fire(self, t: float) -> None:
        """Act at emulated time ``t`` (the deadline just reported)."""


class WallClock(Protocol):
    def wall(self, t: float) -> float:
        """Wall seconds of emulated ``t``."""

    def emulated(self, wall: float) -> float:
        """Emulated seconds of wall time ``wall``."""


class SchedulerError(RuntimeError):
    """A process broke the contract (its deadline did not move after it fired)."""


# A process that reports the very deadline it just fired, this many times running, is stuck, not busy: the
# largest legitimate run of same-time steps is K_max repetitions at T_rep = 0 (K_max <= 1000, scenario.py).
STUCK_FIRES = 100_000


class Scheduler:
    """Fires the earliest deadline among its processes, ties in the order they were added."""

    def __init__(self, processes=()):
        self.now = -math.inf          # the latest deadline fired (emulated seconds)
        self.fired = 0                # events fired, for benchmarks and tests
        # Three parallel lists, so the hot loop makes no attribute lookups: the processes, their bound
        # next_deadline methods, and whether each is transient.
        self._processes: list = []
        self._queries: list = []
        self._transient: list[bool] = []
        for p in processes:
            self.add(p)

    def add(self, process: Process, *, transient: bool = False) -> None:
        """Run ``process`` from now on. A transient process (one command's link) is dropped the first time it
        has nothing due: nothing outside it can make it due again."""
        self._processes.append(process)
        self._queries.append(process.next_deadline)
        self._transient.append(transient)

    def remove(self, process: Process) -> None:
        k = self._processes.index(process)
        del self._processes[k], self._queries[k], self._transient[k]

    @property
    def processes(self) -> tuple:
        return tuple(self._processes)

    def next_deadline(self) -> float | None:
        """The earliest deadline of any process, or None."""
        best = None
        for query in self._queries:
            d = query()
            if d is not None and (best is None or d < best):
                best = d
        return best

    def run_until(self, t_end: float, *, inclusive: bool = False) -> int:
        """Fire every deadline before ``t_end`` (at or before, with ``inclusive``), earliest first; returns how
        many fired."""
        procs, queries, transient = self._processes, self._queries, self._transient
        fired = 0
        last, repeats = None, 0
        while True:
            k_best, t_best = -1, math.inf
            k, n = 0, len(queries)
            while k < n:
                d = queries[k]()
                if d is None:
                    if transient[k]:          # idle for good: drop it here (k_best < k keeps its index)
                        del procs[k], queries[k], transient[k]
                        n -= 1
                        continue
                elif d < t_best:
                    k_best, t_best = k, d
                k += 1
            if k_best < 0 or t_best > t_end or (t_best == t_end and not inclusive):
                break
            best = procs[k_best]
            if t_best == self.now and best is last:
                repeats += 1
                if repeats > STUCK_FIRES:
                    raise SchedulerError(f"{type(best).__name__} stays due at t = {t_best!r} after firing")
            else:
                last, repeats = best, 0
            if t_best > self.now:
                self.now = t_best
            best.fire(t_best)
            fired += 1
        self.fired += fired
        return fired

    # ---- the wall clock -----------------------------------------------------------------------------
    def next_wall(self, clock: WallClock | None) -> float:
        """Wall time of the next deadline on ``clock``; inf when none is due or the clock is not known yet."""
        if clock is None:
            return math.inf
        d = self.next_deadline()
        return math.inf if d is None else clock.wall(d)

    def run_until_wall(self, clock: WallClock | None, wall_now: float) -> int:
        """Fire every deadline due by ``wall_now`` on ``clock`` (inclusive), each at its own emulated time."""
        if clock is None:
            return 0
        return self.run_until(clock.emulated(wall_now), inclusive=True)


class Ticker:
    """A process due at j * period for j = first .. last (None: without end), calling ``on_tick(j, t)``.

    The TTI boundaries t_j = j T of the vehicle, the egress queue and the BS: t is computed as j * period, the
    same product the simulator uses for (i - 1) T, so every runtime lands on the same floats.
    """

    def __init__(self, period: float, on_tick: Callable[[int, float], None], first: int = 0,
                 last: int | None = None):
        if not period > 0:
            raise ValueError(f"ticker period must be positive, got {period!r}")
        self.period = period
        self.on_tick = on_tick
        self.j = first                # the next tick
        self.last = last

    def next_deadline(self) -> float | None:
        if self.last is not None and self.j > self.last:
            return None
        return self.j * self.period

    def fire(self, t: float) -> None:
        j = self.j
        self.j += 1                   # before the callback, so a callback that asks for the deadline sees the next
        self.on_tick(j, t)


__all__ = ["Process", "Scheduler", "SchedulerError", "Ticker", "WallClock"]
