"""Where the UAV is at emulated time t, from its position reports: the one rule by which the link proxy draws the
channel (emulator/link.py) and the BS generates m_i from p_{i-1} (gsrc_mav/station.py), so both evaluate the
vehicle's stamped reports identically (docs/design.md §4, "How the proxy knows the position").
"""

from __future__ import annotations

import bisect

import numpy as np

from .clock import SharedClock

# A stamped report more than this far (wall seconds) from its receipt is not on the shared clock (an autopilot's
# time_usec counts from its own boot): refused and counted.
STAMP_WINDOW_S = 1.0


class PositionTracker:
    """Where the UAV is at emulated time t, from its position reports: p + v (t - t_report), from the report in force
    at t. Positions are in the paper frame; before any report the UAV is at the scenario's p_0 and still.

    Two kinds of report (docs/design.md §4, "How the proxy knows the position"):

    - *stamped* (``report``): the vehicle stub's LOCAL_POSITION_NED_COV, stamped on the shared clock at each of its
      breakpoints and at each instant the link may draw, with the position at the stamp. Between breakpoints the
      UAV flies at constant velocity, so a report determines its path until the next one. The last ``HISTORY``
      are kept in time order and the one stamped at or before t is in force there: a draw made after a later
      report came in still uses the segment the UAV was on at t. ``covers(t)``: a report stamped at or after t has
      come, so none in force at t is still on its way (reports leave the vehicle in time order).
    - *unstamped* (``update``): an autopilot's LOCAL_POSITION_NED, whose time_boot_ms counts from its own boot,
      placed at its receipt; used only while no stamped report has come.

    ``at`` works on Python floats: per component the same IEEE operations as numpy's on 3-vectors, without an array
    per draw.
    """

    HISTORY = 64

    def __init__(self, p0):
        self.p = np.asarray(p0, dtype=float)
        self.v = np.zeros(3)
        self._p = tuple(float(c) for c in self.p)
        self._v = (0.0, 0.0, 0.0)
        self._t_report = 0.0      # emulated time of the report (needs the clock; set on the first ``at``)
        self._clock: SharedClock | None = None
        self.wall_report: float | None = None
        self.reports = 0
        self._times: list[float] = []                     # stamped reports, ascending
        self._states: list[tuple[tuple, tuple]] = []      # their (p, v)
        self.tol = 0.0            # a stamp's resolution: reports within it of t count as at t
        self.stamped = 0

    def update(self, position, velocity, wall: float) -> None:
        self.p = np.asarray(position, dtype=float)
        self.v = np.asarray(velocity, dtype=float)
        self._p = tuple(float(c) for c in self.p)
        self._v = tuple(float(c) for c in self.v)
        self._clock = None
        self.wall_report = wall
        self.reports += 1

    def report(self, t: float, position, velocity, resolution: float = 0.0) -> None:
        """A stamped report: the UAV at ``position`` at emulated ``t``, flying at ``velocity`` from there on.
        ``resolution``: the stamp's step, emulated seconds (1 µs wall / time_scale)."""
        self.p = np.asarray(position, dtype=float)
        self.v = np.asarray(velocity, dtype=float)
        state = (tuple(float(c) for c in self.p), tuple(float(c) for c in self.v))
        times = self._times
        k = len(times) if not times or t >= times[-1] else bisect.bisect_right(times, t)
        times.insert(k, t)
        self._states.insert(k, state)
        if len(times) > self.HISTORY:
            del times[0], self._states[0]
        self.tol = resolution / 2
        self.stamped += 1

    def covers(self, t: float) -> bool:
        """Whether the report in force at t has come (always, while the reports are unstamped)."""
        return not self._times or self._times[-1] >= t - self.tol

    def at(self, t: float | None, clock: SharedClock | None) -> tuple[float, float, float]:
        """Position at emulated time t (extrapolated from the report in force; p_0 before any)."""
        times = self._times
        if times and t is not None:
            # A report stamped within half a stamp step after t is the one made at t (stamps are rounded up).
            k = max(0, bisect.bisect_right(times, t + self.tol) - 1)
            (p, v), dt = self._states[k], t - times[k]
            return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt)
        if self.wall_report is None or clock is None:
            return self._p        # no report yet, or no clock yet to extrapolate on: the latest position
        if self._clock is not clock:
            self._clock = clock
            self._t_report = clock.emulated(self.wall_report)
        dt = t - self._t_report
        p, v = self._p, self._v
        return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt)
