"""A radio's serial line, its air queue and its packetiser (SiK's ``serial.c`` and ``packet.c``), in emulated seconds.

- :class:`SerialLine`: a UART between a device and its radio, bytes one after another at baud / 10 bytes a second
  (8N1: a start bit, 8 data bits, a stop bit).
- :class:`AirQueue`: the frames waiting to go on air, limited in bytes. A frame that does not fit is dropped whole
  and counted (SiK drops the new bytes when its serial buffer is full; the frame they belonged to is lost either way,
  and a whole-frame drop keeps the buffer holding whole frames). Its bytes count from the moment the frame is
  offered, its serial transit included: the radio's buffer is charged a little early, never late.
- :class:`Packetiser`: fills an air packet with the whole frames at the head of the queue that fit (SiK with
  MAVLINK framing: one lost air packet loses every frame in it). A frame longer than any packet can carry whole (a
  signed 280 B MAVLink 2 frame in a 250 B payload; at a low air rate, more than a TDM window holds) goes in
  pieces, alone, and is lost if any piece is.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

BITS_PER_SERIAL_BYTE = 10      # 8N1


def serial_time(n_bytes: int, baud: int) -> float:
    """Seconds for ``n_bytes`` to cross a UART at ``baud`` (10 bits a byte); 0 for no serial limit (baud 0)."""
    return n_bytes * BITS_PER_SERIAL_BYTE / baud if baud else 0.0


class SerialLine:
    """One direction of a UART: a frame's last byte is through ``serial_time`` after the line is free."""

    __slots__ = ("baud", "free_at")

    def __init__(self, baud: int):
        self.baud = baud
        self.free_at = -math.inf

    def backlog(self, t: float) -> int:
        """Bytes still waiting to go out at ``t`` (the radio's serial-out buffer)."""
        if not self.baud or self.free_at <= t:
            return 0
        return int((self.free_at - t) * self.baud / BITS_PER_SERIAL_BYTE + 0.5)

    def send(self, t: float, n_bytes: int) -> float:
        """The time the last of ``n_bytes`` written at ``t`` is through (behind what the line still carries)."""
        if not self.baud:
            return t
        start = t if t > self.free_at else self.free_at
        self.free_at = start + serial_time(n_bytes, self.baud)
        return self.free_at


@dataclass(eq=False)
class RadioFrame:
    """One MAVLink frame in a radio: from the offer to its delivery at the far device, or its loss."""

    side: int               # 0: from the GCS side, 1: from the vehicle side
    n: int                  # its length in bytes
    t_offered: float
    t_ready: float          # its last byte is in the radio (serial transit)
    token: object = None    # the caller's handle, given back on delivery or loss
    remaining: int = -1     # bytes not yet on air
    cause: str | None = None   # why it is lost, once a packet carrying it is lost
    heartbeat: bool = False
    vehicle: int = 0        # on a radio network (:mod:`.network`): the vehicle it is from or for, 0-based

    def __post_init__(self):
        if self.remaining < 0:
            self.remaining = self.n


class AirQueue:
    """Frames waiting to go on air, at most ``capacity`` bytes (the frames' whole lengths, in transit included)."""

    __slots__ = ("capacity", "used", "q", "dropped", "dropped_bytes")

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.used = 0
        self.q: deque[RadioFrame] = deque()
        self.dropped = 0
        self.dropped_bytes = 0

    def __len__(self) -> int:
        return len(self.q)

    def offer(self, frame: RadioFrame) -> bool:
        """Queue ``frame``, or drop it (counted) when its bytes do not fit in what is free."""
        if self.used + frame.n > self.capacity:
            self.dropped += 1
            self.dropped_bytes += frame.n
            return False
        self.used += frame.n
        self.q.append(frame)
        return True

    def ready(self, t: float) -> bool:
        """A frame is in the radio, waiting for the air."""
        return bool(self.q) and self.q[0].t_ready <= t

    def head_ready_at(self) -> float | None:
        return self.q[0].t_ready if self.q else None

    def txbuf(self) -> int:
        """RADIO_STATUS ``txbuf``: percent of the buffer free, in whole percent (as SiK's integer arithmetic)."""
        return (self.capacity - self.used) * 100 // self.capacity


@dataclass
class AirPacket:
    """One air packet: the pieces (frame, bytes of it) it carries, at most the payload in all."""

    pieces: list[tuple[RadioFrame, int]] = field(default_factory=list)
    n_bytes: int = 0

    @property
    def frames(self) -> list[RadioFrame]:
        return [f for f, _ in self.pieces]


class Packetiser:
    """Fills an air packet with whole frames from the head of an :class:`AirQueue` (SiK ``packet_get_next`` with
    MAVLink framing), up to ``payload`` bytes or the ``n_max`` the air allows now (a TDM window's remainder).
    ``whole`` is the longest frame that can go whole (at most the payload; a TDM window may hold less)."""

    def __init__(self, payload: int, whole: int | None = None):
        self.payload = payload
        self.whole = payload if whole is None else min(whole, payload)

    def fill(self, queue: AirQueue, t: float, n_max: int) -> AirPacket | None:
        """The next packet of frames ready by ``t``, or None when none is ready or the head does not fit."""
        n_max = min(n_max, self.payload)
        q = queue.q
        if n_max <= 0 or not q or q[0].t_ready > t:
            return None
        head = q[0]
        if head.n > self.whole:
            # Longer than any packet: in pieces, alone (a piece of it already on air goes on first).
            take = min(head.remaining, n_max)
            head.remaining -= take
            queue.used -= take
            if head.remaining == 0:
                q.popleft()
            return AirPacket([(head, take)], take)
        packet = AirPacket()
        while q and q[0].t_ready <= t and q[0].n <= self.whole and packet.n_bytes + q[0].n <= n_max:
            f = q.popleft()
            f.remaining = 0
            queue.used -= f.n
            packet.pieces.append((f, f.n))
            packet.n_bytes += f.n
        return packet if packet.pieces else None
