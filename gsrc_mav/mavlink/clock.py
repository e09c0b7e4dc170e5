"""The shared clock of the socket system (docs/design.md §2): wall = epoch + t * time_scale.

Emulated time t is the paper's time. Every process of one run shares the epoch (a Unix time, seconds), passed by the
launcher or taken from the first C&C received. ``time_boot_ms`` of a C&C frame carries its generation time on this
clock: wall milliseconds since the epoch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass(frozen=True)
class SharedClock:
    epoch: float          # wall time (time.time()) at emulated t = 0
    time_scale: float     # wall seconds per emulated second

    def wall(self, t: float) -> float:
        """Wall time (Unix seconds) of emulated time t."""
        return self.epoch + t * self.time_scale

    def emulated(self, wall: float) -> float:
        return (wall - self.epoch) / self.time_scale

    def now(self) -> float:
        """Emulated time now."""
        return self.emulated(time.time())

    def boot_ms(self, t: float) -> int:
        """time_boot_ms for emulated time t: wall milliseconds since the epoch."""
        return max(0, int(round(t * self.time_scale * 1000.0)))

    def from_boot_ms(self, ms: int) -> float:
        return ms / 1000.0 / self.time_scale
