"""The shared clock of the socket system (docs/design.md §2): wall = epoch + t * time_scale.

Emulated time t is the paper's time. Every process of one run shares the epoch (a Unix time, seconds): given on its
command line, or announced by the BS once its handshake is done (SYSTEM_TIME, below), or, failing both, estimated
from the first C&C received. ``time_boot_ms`` of a C&C frame carries its generation time on this
clock: wall milliseconds since the epoch.
"""

from __future__ import annotations

import math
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

    def boot_us(self, t: float) -> int:
        """A µs stamp for emulated time t (wall µs since the epoch, 0.01 µs emulated at time_scale 100): the first
        µs at or after t, so a state reported at t holds at the stamp too (docs/design.md §4, position reports)."""
        return max(0, math.ceil(t * self.time_scale * 1e6))

    def from_boot_us(self, us: int) -> float:
        return us / 1e6 / self.time_scale


# ---- the epoch announcement (docs/design.md §2) ------------------------------------------------------------------
# The BS fixes the epoch once its handshake is done and announces it as SYSTEM_TIME with time_boot_ms = 0 and
# time_unix_usec = the epoch in µs: "the Unix time of t = 0" (0.01 µs emulated at time_scale 100).
EPOCH_MARGIN = 0.3          # wall seconds from the handshake's end to t = 0: the announcement's time to arrive
ANNOUNCE_COPIES = 3         # copies sent ANNOUNCE_GAP apart at once (a lost datagram), then one per second
ANNOUNCE_GAP = 0.1          # wall seconds
EPOCH_MIN, EPOCH_MAX = 1e8, 1e11   # Unix seconds: 1973 .. 5138; outside, not an epoch (ms or µs by mistake)


def epoch_in_us(epoch: float) -> float:
    """``epoch`` rounded to the µs the announcement carries, so the announcer's clock is the receivers' exactly."""
    return round(epoch * 1e6) / 1e6


def epoch_announcement(epoch: float):
    """The SYSTEM_TIME that announces ``epoch``."""
    from .frames import mavlink2 as m  # here: the CLI reads this module's constants without loading pymavlink

    return m.MAVLink_system_time_message(int(round(epoch * 1e6)), 0)


def announced_epoch(time_unix_usec: int, time_boot_ms: int) -> float | None:
    """The epoch a SYSTEM_TIME announces, or None when it is no announcement (time_boot_ms != 0: a component's
    uptime, as autopilots send it) or its time is no plausible Unix time."""
    if time_boot_ms != 0:
        return None
    epoch = time_unix_usec / 1e6
    return epoch if EPOCH_MIN <= epoch < EPOCH_MAX else None


# How a process learned t = 0 (each summary's ``epoch_source``).
COMMAND_LINE = "command line"
SYSTEM_TIME = "SYSTEM_TIME"
FIRST_CC = "first C&C"
HANDSHAKE = "handshake"     # the BS fixed it itself


class EpochLatch:
    """The one rule by which every process (BS, proxy, its egress queue, vehicle) learns t = 0 (docs/design.md §2):
    an explicit ``--epoch`` wins everywhere (given here at construction, it is latched before anything is heard);
    otherwise the first epoch offered wins — the BS's own after its handshake, else the first SYSTEM_TIME
    announcement, else the first C&C; once latched the clock is never moved, and ``source`` says which it was."""

    def __init__(self, time_scale: float, epoch: float | None = None):
        self.time_scale = time_scale
        self.clock: SharedClock | None = None
        self.source: str | None = None
        if epoch is not None:
            self.offer(epoch, COMMAND_LINE)

    def offer(self, epoch: float, source: str) -> bool:
        """Latch ``epoch`` (learned from ``source``) unless one is latched already; True if this one was taken."""
        if self.clock is not None:
            return False
        self.clock = SharedClock(epoch, self.time_scale)
        self.source = source
        return True

    def announced(self, time_unix_usec: int, time_boot_ms: int) -> bool:
        """A SYSTEM_TIME heard: latched if it is an announcement (:func:`announced_epoch`) and none came first."""
        if self.clock is not None:
            return False
        epoch = announced_epoch(time_unix_usec, time_boot_ms)
        return epoch is not None and self.offer(epoch, SYSTEM_TIME)

    def first_cc(self, wall: float, time_boot_ms: int) -> bool:
        """A C&C received at ``wall`` with no epoch known: epoch = wall - time_boot_ms / 1000, exact but for the
        link's delay (the frame is taken to have arrived as it was generated)."""
        return self.offer(wall - time_boot_ms / 1000.0, FIRST_CC)
