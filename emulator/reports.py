"""What the proxy reads of the frames it forwards: the BS's epoch announcement (SYSTEM_TIME, from the GCS side) and
each vehicle's position reports (LOCAL_POSITION_NED, and LOCAL_POSITION_NED_COV stamped on the shared clock), into
that vehicle's link's :class:`~gsrc_mav.mavlink.position.PositionTracker` (docs/design.md §2, §4).

Only the fields used are read, straight from the bytes (:class:`~emulator.frames.FieldReader`); a report that does
not decode or is not finite is counted and ignored, as is a stamped report not on the shared clock.
"""

from __future__ import annotations

import math

from gsrc_mav.mavlink.frames import ned_to_paper
from gsrc_mav.mavlink.position import STAMP_WINDOW_S

from . import frames as fr

LOCAL_POSITION_NED = fr.MSG_ID["LOCAL_POSITION_NED"]
LOCAL_POSITION_NED_COV = fr.MSG_ID["LOCAL_POSITION_NED_COV"]
SYSTEM_TIME = fr.MSG_ID["SYSTEM_TIME"]


class Reports:
    """``gcs[msgid](frame, wall, None)`` and ``vehicle[msgid](frame, wall, link)``: the readers by the side that sent;
    a dict lookup per frame is as cheap as comparing the msgid and the side. ``latched()`` is called when an
    announcement sets the shared clock; ``anchor(p, wall)`` hears an autopilot's position (the egress queue)."""

    def __init__(self, epoch, latched, anchor=None):
        self.epoch = epoch
        self.latched = latched
        self.anchor = anchor
        self.position_reports = 0
        self.position_decode_errors = 0
        self.position_stamps_refused = 0    # stamped reports not on the shared clock (or before it was set)
        self._position = fr.FieldReader(LOCAL_POSITION_NED, ("x", "y", "z", "vx", "vy", "vz"))
        self._stamped = fr.FieldReader(LOCAL_POSITION_NED_COV, ("time_usec", "x", "y", "z", "vx", "vy", "vz"))
        self._system_time = fr.FieldReader(SYSTEM_TIME, ("time_unix_usec", "time_boot_ms"))
        self.gcs = {SYSTEM_TIME: self.system_time}
        self.vehicle = {LOCAL_POSITION_NED: self.position, LOCAL_POSITION_NED_COV: self.stamped}

    def system_time(self, frame: bytes, _wall: float, _link) -> None:
        """The BS's epoch announcement (docs/design.md §2) sets the clock exactly, unless one is set already (by
        --epoch, or an earlier announcement or C&C: a running clock is never moved); forwarded either way."""
        epoch = self.epoch
        if epoch.clock is None and epoch.announced(*self._system_time.read(frame)):
            self.latched()

    def position(self, frame: bytes, wall: float, link) -> None:
        try:
            f = self._position.read(frame)
        except Exception:
            self.position_decode_errors += 1
            return
        if not all(map(math.isfinite, f)):
            self.position_decode_errors += 1
            return
        p, v = ned_to_paper(f[:3]), ned_to_paper(f[3:])
        if not link.positions.stamped:       # stamped reports, where they come, say the same exactly
            link.positions.update(p, v, wall)
        self.position_reports += 1
        if self.anchor is not None:
            self.anchor(p, wall)

    def stamped(self, frame: bytes, wall: float, link) -> None:
        """A position report stamped on the shared clock (LOCAL_POSITION_NED_COV, time_usec = wall µs since the
        epoch; vehicle_sim/telemetry.py ``position_report``): the UAV's path from its stamp on."""
        try:
            f = self._stamped.read(frame)
        except Exception:
            self.position_decode_errors += 1
            return
        if not all(map(math.isfinite, f[1:])):
            self.position_decode_errors += 1
            return
        clock = self.epoch.clock
        t = clock.from_boot_us(f[0]) if clock is not None else None
        if t is None or abs(clock.wall(t) - wall) > STAMP_WINDOW_S:
            self.position_stamps_refused += 1
            return
        link.positions.report(t, ned_to_paper(f[1:4]), ned_to_paper(f[4:]), clock.from_boot_us(1))
