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
  them (the simulator: the UAV, then each command's link in command order). ``run_until(t)`` fires every
  deadline before ``t`` (``inclusive=True``: at or before ``t``); the caller then applies its input at ``t``.

- The same driver runs on two clocks: the simulator calls ``run_until`` with simulated times, the socket
  processes with ``clock.emulated(wall_now)`` and sleep until ``clock.wall(next_deadline())`` (wall =
  epoch + t * time_scale, docs/design.md §2); :meth:`Scheduler.next_wall` and :meth:`Scheduler.run_until_wall`
  do that conversion. A process is always fired at its own emulated deadline, never at the (later) wall time
  the runtime woke up, so a late wake-up delays side effects on sockets but never changes the model's numbers.

Nothing here imports from the project: the model implements the contract by shape, not by inheritance.
"""

from __future__ import annotations

import math
from typing import Callable, Protocol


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
        self._processes: list = []
        self._transient: set[int] = set()
        for p in processes:
            self.add(p)

    def add(self, process: Process, *, transient: bool = False) -> None:
        """Run ``process`` from now on. A transient process (one command's link) is dropped the first time it
        has nothing due: nothing outside it can make it due again."""
        self._processes.append(process)
        if transient:
            self._transient.add(id(process))

    def remove(self, process: Process) -> None:
        self._processes.remove(process)
        self._transient.discard(id(process))

    @property
    def processes(self) -> tuple:
        return tuple(self._processes)

    def next_deadline(self) -> float | None:
        """The earliest deadline of any process, or None."""
        best = None
        for p in self._processes:
            d = p.next_deadline()
            if d is not None and (best is None or d < best):
                best = d
        return best

    def run_until(self, t_end: float, *, inclusive: bool = False) -> int:
        """Fire every deadline before ``t_end`` (at or before, with ``inclusive``), earliest first; returns how
        many fired."""
        procs = self._processes
        transient = self._transient
        fired = 0
        last, repeats = None, 0
        while True:
            best, t_best, dead = None, math.inf, None
            for p in procs:
                d = p.next_deadline()
                if d is None:
                    if transient and id(p) in transient:
                        dead = dead or []
                        dead.append(p)
                elif d < t_best:
                    best, t_best = p, d
            if dead:
                for p in dead:
                    self.remove(p)
            if best is None or t_best > t_end or (t_best == t_end and not inclusive):
                break
            if best is last and t_best == self.now:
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
