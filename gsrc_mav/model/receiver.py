"""The UAV's receiver: decoded C&C velocities become commands in the scheme's receiver queue, which the model's
:class:`~gsrc_mav.model.kinematics.Uav` executes on the shared clock (the vehicle stub's offboard control, and the
proxy's egress queue in front of an autopilot); a failsafe holds position after a silence, and
the envelope of :mod:`.limits` stops the UAV where it would leave it (a fence).

Nothing here knows of sockets or wall time: the runtime passes emulated times, as the simulator does, so the
queue (Alg. 4) and the kinematics are the very objects the simulator drives. :class:`Receiver` is one process of
the scheduling contract (:mod:`gsrc_mav.scheduling`), due at the first of: the failsafe's silence running out, the
envelope's edge, the head's budget spent (in that order at a tie).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from typing import Protocol

import numpy as np

from gsrc_mav.model.kinematics import Uav
from gsrc_mav.model.queues import TIME_EPS, Command, make_queue
from gsrc_mav.model.scenario import Scenario, SchemeSpec

from .limits import Limits, exit_time

# Copies of one frame (Alg. 3's repetitions) arrive within K_max * T_rep + t_CC of each other, long before 64 other
# setpoints have come; a bounded window keeps memory flat on long runs and lets a frame identity recur after the
# 8-bit MAVLink sequence number wraps (MAVProxy repeats the same velocity with time_boot_ms = 0).
SEEN_WINDOW = 64
# Breakpoints of the path (and AoIs at start) held in memory: the queue reads p(t_gen) of its freshest command
# (Eq. 19), seconds back at most, while a vehicle or proxy runs for hours. 4096 breakpoints are ~50 s of a
# 10 Hz-TTI flight with a 50 Hz setpoint stream; the track file, when one is asked for, has every one.
TRACK_KEEP = 4096


def finite_or_none(x: float) -> float | None:
    """A number for a track record: JSON has no infinity (a budget-free VA-QOM command's remaining budget)."""
    return x if math.isfinite(x) else None


class Track(Protocol):
    """Where the receiver writes its track records (the vehicle's JSONL file, vehicle_sim/track.py)."""

    records: int
    writing: bool    # False: records are only counted, never built

    def write(self, record: dict) -> None: ...


class CountedTrack:
    """No track kept, the records counted (the egress queue's receiver)."""

    writing = False

    def __init__(self):
        self.records = 0

    def write(self, record: dict) -> None:
        self.records += 1


class Receiver:
    """The receiver side of one scheme: queue (latest or vaqom) x kinematics x failsafe x fence, with a logged
    track.

    ``listener(event, t)`` hears of every track record (``tti_start``, ``arrival``, ``spent``, ``fence``,
    ``failsafe``, a hold's reason, ``mark``'s events) after it is written: the vehicle reports its position when
    the velocity changes, the egress queue sends the autopilot the new head. ``keep`` bounds the path and AoIs held
    in memory (``TRACK_KEEP``; None: all of them, as the simulator keeps).
    """

    def __init__(self, sc: Scenario, scheme: SchemeSpec, p0, track: Track | None = None,
                 failsafe_after: float | None = None, limits: Limits | None = None,
                 listener: Callable[[str, float], None] | None = None, keep: int | None = TRACK_KEEP):
        self.tti = sc.timing.tti
        self.n_tti = sc.timing.n_tti
        self.listener = listener
        self.uav = Uav(p0, make_queue(scheme.queue, self.tti, sc.queue.q_max, sc.queue.budget),
                       observer=lambda event, uav: self._record(event), keep=keep)
        self.track = track or CountedTrack()
        self.failsafe_after = failsafe_after   # emulated seconds of silence, or None for no failsafe
        self.failsafe_active = False
        self.last_setpoint_t: float | None = None
        self._seen: OrderedDict = OrderedDict()   # the last SEEN_WINDOW frame identities
        self.accepted = 0
        self.duplicates = 0
        self.failsafes = 0
        self.limits = limits                    # the envelope (None: unbounded, as the simulator's UAV)
        self.fence_stops = 0
        self._logged = 0                        # breakpoints (Track.count) written to the track so far
        self._record("start")

    # ---- what the runtime calls ------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.uav.t

    @property
    def position(self) -> np.ndarray:
        return self.uav.p

    @property
    def velocity(self) -> np.ndarray:
        return self.uav.velocity

    def advance(self, t: float) -> None:
        """Fly to ``t`` (never back); each budget spent on the way is its own ``spent`` record (the Uav's
        observer), and a stop at the envelope's edge its own ``fence`` record."""
        uav = self.uav
        while (edge := self.edge_time()) is not None and edge <= t:
            spend = uav.next_deadline()
            if spend is not None and spend + TIME_EPS < edge:
                uav.fire(spend)           # the head spends first; the next head has its own edge
                continue
            if edge > uav.t:
                uav.advance(edge)
            uav.hold(uav.t)               # brake: hover here until a setpoint leads back inside
            self.fence_stops += 1
            self._record("fence")
        if t > uav.t:
            uav.advance(t)

    # ---- the scheduling contract ------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        due = [d for d in (self.failsafe_due(), self.edge_time(), self.uav.next_deadline()) if d is not None]
        return min(due) if due else None

    def fire(self, t: float) -> None:
        fs = self.failsafe_due()
        if fs is not None and fs <= t:
            self.failsafe(t)
            return
        edge = self.edge_time()
        if edge is not None and edge <= t:
            self.advance(t)               # stops at the edge
        else:
            self.uav.fire(t)

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(p, v) at ``t`` >= self.t if no event came first: the head flies on until its budget is spent or the
        envelope's edge is reached, then the UAV hovers. A read for telemetry; the state does not change."""
        uav = self.uav
        if uav.queue.head is None or t <= uav.t:
            return uav.p, uav.velocity
        stops = [d for d in (uav.next_deadline(), self.edge_time()) if d is not None]
        flown = min(t - uav.t, min(stops) - uav.t) if stops else t - uav.t
        return uav.p + uav.velocity * flown, uav.velocity if flown == t - uav.t else np.zeros(3)

    def tti_start(self, t: float) -> None:
        """t_{i-1}: VA-QOM re-ranks (Alg. 4); the latest queue ignores it."""
        t = max(t, self.uav.t)
        self.advance(t)
        self.uav.tti_start(t)
        self._record("tti_start", tti=int(round(t / self.tti)) + 1)

    def is_copy(self, key) -> bool:
        """Whether ``key`` is a command already received (counted as a duplicate if so)."""
        if key in self._seen:
            self.duplicates += 1
            return True
        return False

    def setpoint(self, velocity, t_gen: float, t: float, key=None, **info) -> bool:
        """A decoded C&C (paper-frame velocity, generated at ``t_gen``) arrives at ``t``. Returns False for a
        later copy of a command already received: the UAV keeps only the earliest copy (Alg. 3). Copies are
        recognised by ``key`` (default: t_gen; the runtime passes the frame's identity, since a GCS such as
        MAVProxy stamps every setpoint time_boot_ms = 0)."""
        key = t_gen if key is None else key
        if key in self._seen:
            self.duplicates += 1
            return False
        self._seen[key] = None
        if len(self._seen) > SEEN_WINDOW:
            self._seen.popitem(last=False)
        t = max(t, self.uav.t)
        self.advance(t)
        self.failsafe_active = False
        self.last_setpoint_t = t
        cmd = Command(int(round(t_gen / self.tti)) + 1, t_gen, np.asarray(velocity, dtype=float))
        self.uav.receive(cmd, t)
        self.accepted += 1
        self._record("arrival", i=cmd.i, t_gen=t_gen, **info)
        return True

    def edge_time(self) -> float | None:
        """When the executing command would take the UAV out of the envelope, or None."""
        head = self.uav.queue.head
        if self.limits is None or head is None:
            return None
        s = exit_time(self.uav.p, head.command.velocity, self.limits)
        return None if s is None else self.uav.t + s

    def failsafe_due(self) -> float | None:
        """The emulated time at which silence triggers the failsafe, or None."""
        if self.failsafe_after is None or self.failsafe_active or self.last_setpoint_t is None:
            return None
        return self.last_setpoint_t + self.failsafe_after

    def failsafe(self, t: float) -> None:
        """Hold position: the queue is emptied, so the UAV hovers until the next setpoint (ArduPilot GUID_TIMEOUT)."""
        self.advance(t)
        self.uav.hold(self.uav.t)
        self.failsafe_active = True
        self.failsafes += 1
        self._record("failsafe")

    def navigate(self, t: float, velocity, **info):
        """The autopilot flies ``velocity`` from ``t`` on its own (a mission leg in AUTO): one budget-free command
        replaces the queue, until the next leg, a hold or the envelope's edge; the setpoint-silence failsafe
        (GUIDED's) does not apply to it. Returns the queue entry, by which the caller knows whether it still
        flies."""
        t = max(t, self.uav.t)
        self.advance(t)
        self.last_setpoint_t = None
        self.failsafe_active = False
        entry = self.uav.fly(Command(0, t, np.asarray(velocity, dtype=float)), t)
        self._record("auto", **info)
        return entry

    def hold(self, t: float, reason: str) -> None:
        """Disarm or a mode change away from offboard: stop executing, keep the queue empty."""
        self.advance(t)
        self.uav.hold(self.uav.t)
        self._record(reason)

    def mark(self, t: float, event: str, **info) -> None:
        """A breakpoint for a report (a TTI end, telemetry)."""
        self.advance(max(t, self.uav.t))
        self._record(event, **info)

    # ---- the track ------------------------------------------------------------------------------------
    def _record(self, event: str, **info) -> None:
        uav = self.uav
        track = uav.track
        n = track.count
        if self.track.writing:
            # Breakpoints no record was written for (a caller that moved the Uav itself) are written as moves
            # (those the bounded track dropped already cannot be: none is, short of keep moves in one call).
            times, points, base = track.times, track.points, track.dropped
            for k in range(max(self._logged + 1, base), n - 1):
                self.track.write({"t": times[k - base], "event": "move",
                                  "p": [float(x) for x in points[k - base]]})
            head = uav.queue.head
            rec = {"t": uav.t, "event": event, "p": [float(x) for x in uav.p],
                   "v": [float(x) for x in uav.velocity], "cmd": head.command.i if head else None}
            if head is not None:
                rec.update(aoi=head.aoi, voi=head.voi, si=head.si)
            rec["queue"] = [[e.command.i, e.aoi, e.voi, e.si, finite_or_none(e.remaining)] for e in uav.queue.entries]
            rec.update(info)
            self.track.write(rec)
        else:
            # No file: the records are counted (the summary's track_records), not built.
            self.track.records += max(0, n - 1 - max(self._logged + 1, track.dropped)) + 1
        self._logged = n - 1
        if self.listener is not None:
            self.listener(event, uav.t)
