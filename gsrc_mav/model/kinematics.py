"""The UAV's motion: it flies the receiver queue's head command at constant velocity, else hovers.

:class:`Uav` advances to a given time, draining the head's budget and letting the queue re-rank when a budget is
spent on the way. Its :class:`Track` is piecewise linear, so the MSE of Eq. 9 and VA-QOM's p(t_gen) of Eq. 19 are
read from it exactly. The simulator and the vehicle stub both drive this object with their own clocks.

Its one deadline, the head's budget running out, follows the scheduling contract (:mod:`gsrc_mav.scheduling`):
``next_deadline()`` / ``fire(t)``. A spend is also handled inside any ``advance`` that passes it, so a caller
that never schedules the UAV still gets the same path; an ``observer`` hears of every spend either way.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from .queues import TIME_EPS, Command, QueuedCommand, ReceiverQueue


class Track:
    """Breakpoints (t, p) of a piecewise-linear path; ``position_at`` interpolates.

    ``keep`` bounds the breakpoints held (None: all, as the simulator's metrics need): beyond it the oldest are
    dropped, in batches of a quarter of ``keep``, so a socket process that runs for hours holds a window of its
    recent path. The start (t0, p0) stays: before it the path is p0, and between it and the oldest breakpoint
    kept ``position_at`` answers that breakpoint's position (only a command generated that far back reads it).
    ``count`` is every breakpoint ever made, ``dropped`` those no longer held.
    """

    def __init__(self, t0: float, p0: np.ndarray, keep: int | None = None):
        if keep is not None and keep < 2:
            raise ValueError(f"Track keep: expected None or >= 2 breakpoints, got {keep}")
        self.keep = keep
        self.times: list[float] = [t0]
        self.points: list[np.ndarray] = [np.array(p0, dtype=float)]
        self.start = (t0, self.points[0])
        self.dropped = 0

    @property
    def count(self) -> int:
        return self.dropped + len(self.times)

    def append(self, t: float, p: np.ndarray) -> None:
        if t <= self.times[-1]:
            self.points[-1] = p.copy()
            if len(self.times) == 1 and not self.dropped:
                self.start = (self.times[0], self.points[0])    # p0 itself replaced (a jump at t0)
            return
        self.times.append(t)
        self.points.append(p.copy())
        keep = self.keep
        if keep is not None and len(self.times) > keep + keep // 4:
            cut = len(self.times) - keep
            del self.times[:cut], self.points[:cut]
            self.dropped += cut

    def position_at(self, t: float) -> np.ndarray:
        times = self.times
        if t <= times[0]:
            return self.points[0] if self.dropped == 0 or t > self.start[0] else self.start[1]
        if t >= times[-1]:
            return self.points[-1]
        k = bisect.bisect_right(times, t)
        t0, t1 = times[k - 1], times[k]
        w = (t - t0) / (t1 - t0)
        return self.points[k - 1] + w * (self.points[k] - self.points[k - 1])

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The breakpoints held (all of them unless ``keep`` dropped some)."""
        return np.asarray(self.times), np.vstack(self.points)


class AoiStats:
    """A running aggregate of the AoI each command had when it started executing: n, sum, min, max over the
    whole run, in constant memory."""

    __slots__ = ("n", "total", "min", "max")

    def __init__(self):
        self.n, self.total, self.min, self.max = 0, 0.0, math.inf, -math.inf

    def add(self, x: float) -> None:
        self.n += 1
        self.total += x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    def summary(self) -> dict:
        """{"n", "mean", "min", "max"} in seconds; None where there is none."""
        if not self.n:
            return {"n": 0, "mean": None, "min": None, "max": None}
        return {"n": self.n, "mean": self.total / self.n, "min": self.min, "max": self.max}


class Uav:
    """Position, the receiver queue, and the AoI each command had when it started executing.

    ``keep`` (None: everything, the simulator's metrics read it all) bounds what is held for a long-running
    process: the track's breakpoints (:class:`Track`) and ``aoi_at_start``, which then holds the newest ``keep``
    values; ``aoi_stats`` aggregates every one either way.

    ``observer(event, uav)`` is told of the breakpoints the UAV makes on its own, between its callers' calls:
    ``"spent"``, a head's budget ran out at ``uav.t`` and the queue re-ranked (the velocity changes there).
    """

    def __init__(self, p0, queue: ReceiverQueue, t0: float = 0.0,
                 observer: Callable[[str, Uav], None] | None = None, keep: int | None = None):
        self.t = t0
        self.observer = observer
        self.p = np.array(p0, dtype=float)
        self.queue = queue
        self.track = Track(t0, self.p, keep)
        self.aoi_at_start: list[float] | deque[float] = [] if keep is None else deque(maxlen=keep)
        self.aoi_stats = AoiStats()
        self._head: QueuedCommand | None = None

    @property
    def velocity(self) -> np.ndarray:
        head = self.queue.head
        return head.command.velocity if head is not None else np.zeros(3)

    def advance(self, t: float) -> None:
        """Fly until ``t``; a head whose budget runs out on the way leaves the queue there and the queue re-ranks."""
        while self.t < t - TIME_EPS:
            head = self.queue.head
            if head is None:
                self._move_to(t, None)
                break
            t_stop = min(t, self.t + head.remaining)
            self._move_to(t_stop, head)
            if self._spent(head):
                self._spend()
        if t > self.t:
            self.t = t

    # ---- the scheduling contract ------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        """When the head's budget runs out, or None (no head, or a budget-free one)."""
        entries = self.queue.entries
        if not entries or entries[0].remaining == math.inf:
            return None
        # The very sum advance() stops at, so firing here and passing here in a later advance are one float.
        return self.t + entries[0].remaining

    def fire(self, t: float) -> None:
        head = self.queue.head
        self.advance(t)
        if head is not None and self.queue.head is head and self._spent(head):
            self._spend()    # a budget within TIME_EPS of spent at t: advance() had no time left to move

    def _spent(self, head: QueuedCommand) -> bool:
        """Within TIME_EPS of spent, or with less left than the clock can resolve at t (t + remaining == t: far
        from t = 0, as on a vehicle whose epoch is a GCS's boot, a float step exceeds TIME_EPS)."""
        return head.remaining <= TIME_EPS or self.t + head.remaining <= self.t

    def _spend(self) -> None:
        self.queue.on_head_spent(self.t, self.p, self.track.position_at)
        self._note_head()
        if self.observer is not None:
            self.observer("spent", self)

    def _move_to(self, t: float, head: QueuedCommand | None) -> None:
        dt = t - self.t
        if head is not None and dt > 0:
            self.p = self.p + head.command.velocity * dt
            if math.isfinite(head.remaining):
                head.remaining -= dt
        self.t = t
        self.track.append(t, self.p)

    def _note_head(self) -> None:
        head = self.queue.head
        if head is not None and head is not self._head and head.t_start is None:
            head.t_start = self.t
            age = self.t - head.command.t_gen
            self.aoi_at_start.append(age)
            self.aoi_stats.add(age)
        self._head = head

    def receive(self, command: Command, t: float) -> None:
        """A decoded command arrives at ``t`` (the vehicle has been advanced to ``t``)."""
        self.advance(t)
        self.queue.receive(command, t, self.p, self.track.position_at)
        self._note_head()

    def tti_start(self, t: float) -> None:
        self.advance(t)
        self.queue.on_tti_start(t, self.p, self.track.position_at)
        self._note_head()

    def fly(self, command: Command, t: float) -> QueuedCommand:
        """Execute ``command`` from ``t`` without a budget, in place of whatever was queued: an autopilot's own
        navigation (a mission leg in AUTO), which no C&C queue ranks. Returns its queue entry."""
        self.advance(t)
        entry = QueuedCommand(command, self.t, math.inf)
        self.queue.entries = [entry]
        self._note_head()
        return entry

    def hold(self, t: float) -> None:
        """Stop executing at ``t``: the queue is emptied and the UAV hovers until the next command."""
        self.advance(t)
        self.queue.clear()
        self._note_head()

    def relocate(self, t: float, p) -> None:
        """An outside measurement of where the UAV is at ``t`` (an autopilot's position report) replaces the
        dead-reckoned position; the track jumps there."""
        self.advance(t)
        self.p = np.array(p, dtype=float)
        self.track.append(self.t, self.p)
