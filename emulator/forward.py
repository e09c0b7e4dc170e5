"""Forwarding, written once for both directions: a side's frames leave towards the other in the order it sent them.

A radio link does not reorder what one sender sends, and neither does the proxy (docs/design.md §4). Each direction
of each vehicle's link (:mod:`emulator.links`) is a FIFO (:class:`OrderedOut`): a C&C frame waits in it for its
channel arrival time, and a frame behind it waits for it -- or for its loss to be known -- even where that frame
needs no channel, so a COMMAND_LONG sent right after a setpoint reaches the vehicle after it. With
``emulation.frames: all`` every other frame crosses the channel too (:class:`~emulator.link.FrameChannel`) and is
ready at its own arrival time. A frame is never released before the frames its side sent earlier; only a lost C&C
frame (or one the vehicle side refused) is skipped.

:class:`Side` holds what belongs to one side (an endpoint): the endpoint, its tlog (:class:`Tlog`), its tallies and
the window that recognises byte-identical copies before any parsing (:class:`DuplicateWindow`).
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Callable
from pathlib import Path

ORDER_LIMIT = 4096        # frames waiting in one direction; past it a new frame is dropped and counted (tail drop)
DUPLICATE_WINDOW = 64     # datagrams of one side remembered to recognise a byte-identical copy
_TLOG_STAMP = struct.Struct(">Q")


class Tlog:
    """A pymavlink telemetry log: each frame preceded by its wall time in µs, 8 bytes big-endian."""

    def __init__(self, path: Path):
        self.f = open(path, "wb")

    def write(self, wall: float, data, spans=None) -> None:
        """One frame, or the frames at ``spans`` ((start, end) in ``data``), each with its stamp."""
        stamp = _TLOG_STAMP.pack(int(wall * 1e6))
        if spans is None:
            self.f.write(stamp + bytes(data))
            return
        for start, end in spans:
            self.f.write(stamp + bytes(data[start:end]))

    def close(self) -> None:
        self.f.close()


class DuplicateWindow:
    """The last ``size`` datagrams of one side, to drop a byte-identical copy before any parsing.

    A MAVLink sender numbers its frames with an 8-bit sequence, so it can repeat a frame's bytes at the earliest
    256 frames later; a datagram identical to one of the last 64 is a copy (a replay, a flood of copies), dropped
    and counted. The receiver would discard it anyway: exactly one copy reaches the vehicle (docs/design.md §4).
    One hash and one set lookup per datagram, so a flood of copies costs little.
    """

    __slots__ = ("size", "recent", "seen", "copies")

    def __init__(self, size: int = DUPLICATE_WINDOW):
        self.size = size
        self.recent: deque[bytes] = deque()
        self.seen: set[bytes] = set()
        self.copies = 0

    def is_copy(self, data: bytes) -> bool:
        seen = self.seen
        if data in seen:
            self.copies += 1
            return True
        recent = self.recent
        recent.append(data)
        seen.add(data)
        if len(recent) > self.size:
            seen.discard(recent.popleft())
        return False


class OrderedOut:
    """One direction's frames, leaving in the order their side sent them.

    An entry is (wall_ready, data, spans, cmd): a frame (or the passing frames of one datagram, ``spans`` their
    (start, end) in ``data``; None for one frame) that may leave at ``wall_ready``, or a C&C command (``cmd``) that
    may leave once its arrival has fired in the link (``arrived``).
    The head leaves first; an entry ready before the head left is held and counted. Each entry's due time is
    max(its ready time, the due time of the entry ahead): the release error of a held C&C frame is measured from it.
    """

    __slots__ = ("q", "limit", "dropped", "held", "_due_ahead")

    def __init__(self, limit: int = ORDER_LIMIT):
        self.q: deque[tuple] = deque()
        self.limit = limit
        self.dropped = 0          # frames refused because this direction already held ``limit``
        self.held = 0             # entries that were ready but waited for an earlier one
        self._due_ahead = -math.inf

    def __len__(self) -> int:
        return len(self.q)

    def full(self) -> bool:
        return len(self.q) >= self.limit

    def push_frame(self, data: bytes, spans, wall_ready: float) -> bool:
        if len(self.q) >= self.limit:
            self.dropped += 1 if spans is None else len(spans)
            return False
        self.q.append((wall_ready, data, spans, None))
        return True

    def push_cc(self, cmd) -> None:
        """A command just submitted to the link (the caller checked ``full`` first)."""
        self.q.append((None, None, None, cmd))

    def fire(self, now: float, send_frame: Callable[[bytes, object, float], None],
             release_cc: Callable[[object, float], None]) -> None:
        """Let every entry go whose turn and time have come: ``send_frame(data, spans, due)`` for frames,
        ``release_cc(cmd, due)`` for C&C; a final C&C command (lost, refused) at the head is skipped."""
        q = self.q
        while q:
            wall, data, spans, cmd = q[0]
            if cmd is None:
                if wall > now:
                    return
                q.popleft()
                due = self._due(wall)
                send_frame(data, spans, due)
                continue
            if cmd.final:
                q.popleft()      # lost on the channel (decided at its last draw) or refused: its followers go on
                if cmd.wall_decided is not None and cmd.wall_decided > self._due_ahead:
                    self._due_ahead = cmd.wall_decided
                continue
            if not cmd.arrived:
                return
            q.popleft()
            release_cc(cmd, self._due(cmd.wall_scheduled))

    def _due(self, ready: float) -> float:
        if ready < self._due_ahead:
            self.held += 1
            return self._due_ahead
        self._due_ahead = ready
        return ready


def earliest_ready(dl: float | None, a: OrderedOut, b: OrderedOut) -> float | None:
    """``dl`` or the time the head frame of ``a`` or ``b`` may leave, whichever is earlier. A C&C command at the
    head adds nothing (its time is the link's). The proxy asks on every datagram, with a frame waiting in either
    direction: the heads are read here, without a call per direction."""
    for q in (a.q, b.q):
        if q:
            wall = q[0][0]
            if wall is not None and (dl is None or wall < dl):
                dl = wall
    return dl


class Side:
    """One side of the proxy (``gcs``, or a vehicle's): its endpoint, its tlog, its tallies; ``link`` is a vehicle
    side's link (None for the GCS side)."""

    def __init__(self, name: str, endpoint, tlog=None):
        self.name = name
        self.ep = endpoint
        self.link = None
        self.copies = DuplicateWindow()
        self.tlog = tlog
        self.frames_forwarded = 0      # frames of this side that reached the other side
        self.bytes_forwarded = 0
        self.malformed = 0
        self.reasons: dict[str, int] = {}
        self.channel_lost = 0          # frames: all -- frames of this side the channel lost (C&C aside)
        self.frames_sent = 0           # frames the other side's sent out of this side's endpoint
        self.bytes_sent = 0

    def held(self) -> dict[str, dict[str, int]]:
        """The size and bound of this side's copy window (the summary's ``held``)."""
        return {f"duplicates_{self.name}": {"size": len(self.copies.recent), "bound": self.copies.size}}

    def counted_send(self, dst: Side, data: bytes, spans, wall: float) -> bool:
        """Send this side's ``data`` (one frame, or the frames at ``spans``) out of ``dst``'s endpoint; counted and
        logged on ``dst``'s wire if it went."""
        if not dst.ep.send(data):
            return False
        n = 1 if spans is None else len(spans)
        self.frames_forwarded += n
        self.bytes_forwarded += len(data)
        dst.frames_sent += n
        dst.bytes_sent += len(data)
        if dst.tlog is not None:
            dst.tlog.write(wall, data, spans)
        return True
