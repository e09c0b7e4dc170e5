"""Gaps of the vehicle side: from its first ICMP port-unreachable report to the next frame heard from it.

A vehicle that restarts (or dies) leaves a gap; C&C frames released into it most likely went into a closed port,
and releases the endpoint could not send at all are counted apart. The latest ``MAX_GAPS`` gaps are kept for the
summary, ``total`` counts all.
"""

from __future__ import annotations

import time
from collections import deque

MAX_GAPS = 100


class GapTracker:
    def __init__(self, max_gaps: int = MAX_GAPS):
        self.open: dict | None = None
        self.gaps: deque[dict] = deque(maxlen=max_gaps)
        self.total = 0
        self.refused_seen = 0
        self.opened_kernel_time = 0.0     # time.time() when the open gap opened, the kernel stamps' clock

    def refused(self, wall: float, refused_count: int) -> None:
        """The vehicle side's port answered port-unreachable (its endpoint's count is ``refused_count``)."""
        self.refused_seen = refused_count
        if self.open is None:
            self.open = {"wall_from": wall, "wall_to": None, "cc_released_into_gap": 0, "cc_send_failed": 0}
            self.opened_kernel_time = time.time()
            self.total += 1
            self.gaps.append(self.open)

    def heard(self, wall: float, kernel_stamp: float | None = None) -> bool:
        """A datagram came from the vehicle: the open gap (if any) closes, unless the kernel took it in before the
        gap opened (``kernel_stamp``): one the dead vehicle sent, still queued when the refusal came (a loaded
        proxy reads late). True if it closed a gap."""
        gap = self.open
        if gap is None or (kernel_stamp is not None and kernel_stamp <= self.opened_kernel_time):
            return False
        gap["wall_to"] = wall
        gap["duration_s"] = wall - gap["wall_from"]
        self.open = None
        return True

    def summary(self) -> dict:
        return {"vehicle_gaps": list(self.gaps), "vehicle_gaps_total": self.total}
