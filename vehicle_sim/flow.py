"""Flow control on RADIO_STATUS, as ArduPilot does it (``GCS_Common.cpp: GCS_MAVLINK::handle_radio_status``): the
vehicle's telemetry streams slow down while its radio's transmit buffer runs short.

Each RADIO_STATUS moves ``slowdown`` (seconds added to every stream's interval) by its ``txbuf`` (percent free):
below 20 it grows by 60 ms, below 50 by 20 ms (either only while under 2 s); above 95 it shrinks by 40 ms (only
while over 200 ms), above 90 by 20 ms (while not 0). A report older than 5 s counts for nothing: no report, no
slowdown. The radio's report is the one a telemetry radio sends its own device (emulator/radio.py, docs/radio.md).
"""

from __future__ import annotations

SLOWDOWN_MAX = 2.0       # s: no growth past it
REPORT_MAX_AGE = 5.0     # s: an older report is ignored


class StreamSlowdown:
    def __init__(self):
        self.slowdown = 0.0          # seconds, in whole milliseconds as ArduPilot keeps them
        self._ms = 0
        self.last_report: float | None = None
        self.reports = 0

    def report(self, wall: float, txbuf: int) -> None:
        ms = self._ms
        if txbuf < 20 and ms < 2000:
            ms += 60
        elif txbuf < 50 and ms < 2000:
            ms += 20
        elif txbuf > 95 and ms > 200:
            ms -= 40
        elif txbuf > 90 and ms != 0:
            ms -= 20
        self._ms = ms
        self.slowdown = ms / 1000.0
        self.last_report = wall
        self.reports += 1

    def at(self, wall: float) -> float:
        """Seconds to add to a stream's interval at ``wall``."""
        if self.last_report is None or wall - self.last_report > REPORT_MAX_AGE:
            return 0.0
        return self.slowdown


def register(dispatch, vehicle) -> None:
    """RADIO_STATUS (from the vehicle's own radio) feeds ``vehicle.flow``."""
    def radio_status(stamp: float, msg) -> None:
        vehicle.flow.report(stamp, msg.txbuf)

    dispatch.register("RADIO_STATUS", radio_status)
