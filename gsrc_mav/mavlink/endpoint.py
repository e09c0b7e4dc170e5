"""The one MAVLink endpoint of every process (the proxy's two sides, the BS, the vehicle stub), named with
pymavlink connection strings: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:`` (as udpin), ``tcp:``, ``tcpin:``.

A message layer over one transport (:mod:`gsrc_mav.mavlink.transport`: UDP or TCP, one class each), as
mavlink-router's endpoints frame bytes over one class per transport. The transport hands up *units*: a datagram as it
came, or a TCP stream cut into whole frames by the one framer (:mod:`gsrc_mav.mavlink.framing`). Two levels:

- bytes (the proxy): ``recv()`` gives units, ``send(bytes)`` sends one;
- messages (the BS, the vehicle): ``receive()`` cuts each unit into frames (the framer), parses each whole frame
  on its own with pymavlink's MAVLink 2 dialect (which also reads MAVLink 1; a parse of one whole frame leaves the
  parser empty, so no partial state is carried between frames or fixed up afterwards) and stamps it with the
  kernel's receive time (UDP; the read time for TCP); ``send(msg)`` packs and sends. Bytes that do not parse are
  counted by reason and dropped, never raised: stray runs and a frame cut off at a unit's end (a datagram's, or a
  TCP connection's) by the framer, CRC, flags, length and signature refusals by pymavlink. A frame cut off at a
  datagram's end is dropped there, not joined to the next datagram (which would cost the next, valid, frame too).
  A ``udpin`` or TCP endpoint replies to whoever last sent a valid frame (the way an autopilot answers its GCS).
"""

from __future__ import annotations

import select
import time
from collections import deque

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from . import frames  # noqa: F401  (selects the MAVLink 2 dialect before pymavlink loads)
from .framing import FRAME, STRAY, STRAY_BYTES, TRUNCATED, pieces
from .transport import open_transport

SCHEMES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
# pymavlink's MAVLink_bad_data reasons (their leading words) -> our reasons (emulator.frames.REASONS names two).
# A bad signature is not garbage: it is counted apart (signature_rejects, gsrc_mav.mavlink.signing).
_BAD_DATA_REASONS = (("invalid MAVLink CRC", "bad_crc"), ("invalid incompat_flags", "bad_flags"),
                     ("invalid MAVLink message length", "bad_length"))
UNDECODABLE = "undecodable"   # any other pymavlink refusal (a payload it cannot unpack, ...)


def bad_data_reason(text: str) -> str:
    for prefix, reason in _BAD_DATA_REASONS:
        if text.startswith(prefix):
            return reason
    return UNDECODABLE


class EndpointError(ValueError):
    """A connection string that cannot be opened; the message says why, on one line."""


def parse_device(device: str) -> tuple[str, str, int]:
    """``udpin:127.0.0.1:14560`` -> ("udpin", host, port); ``udp`` reads as ``udpin``. EndpointError otherwise."""
    if not isinstance(device, str) or not device.startswith(SCHEMES):
        raise EndpointError(f"{device!r}: expected one of {', '.join(s + 'HOST:PORT' for s in SCHEMES)}")
    mode, rest = device.split(":", 1)
    host, sep, port = rest.rpartition(":")
    lowest = 0 if mode in ("udpin", "udp") else 1      # udpin port 0: the OS picks one
    if not sep or not host or not port.isdigit() or not lowest <= int(port) < 65536:
        raise EndpointError(f"{device!r}: expected HOST:PORT with a port in {lowest}..65535")
    return ("udpin" if mode == "udp" else mode), host, int(port)


class RecentParses:
    """The parses of the last ``window`` distinct units, looked up by their bytes (one hash, one dict lookup):
    a byte-identical copy gets the same frames without being parsed again. A copy is counted (``hits``) and not
    remembered again, so the original leaves after ``window`` other distinct units, whatever the flood of
    copies. Only parses of at most ``MAX_FRAMES`` frames are kept (``window`` x that many message objects at most:
    a few MB)."""

    MAX_FRAMES = 64

    def __init__(self, window: int):
        self.window = window
        self._order: deque[bytes] = deque()
        self._parses: dict[bytes, tuple] = {}
        self.hits = 0

    def get(self, data: bytes):
        hit = self._parses.get(data)
        self.hits += hit is not None
        return hit

    def put(self, data: bytes, parse: tuple) -> None:
        if len(parse[0]) > self.MAX_FRAMES:
            return
        self._order.append(data)
        self._parses[data] = parse
        if len(self._order) > self.window:
            del self._parses[self._order.popleft()]


def wait_many(endpoints, wall_deadline: float) -> set[int]:
    """Block until one of ``endpoints`` has a unit readable or the wall clock reaches ``wall_deadline`` (sooner if
    a connection attempt or an accept falls due); the indices of the readable ones."""
    fds = []
    for ep in endpoints:
        t = ep.transport
        t.keep_up()
        due = t.wake_at()
        if due is not None:
            wall_deadline = min(wall_deadline, due)
        fds.append(t.fileno())
    timeout = max(0.0, wall_deadline - time.time())
    r, _, _ = select.select(fds, [], [], timeout)
    if not r:
        return set()
    ready = set(r)
    return {k for k, fd in enumerate(fds) if fd in ready}


def _of_transport(name: str, doc: str | None = None) -> property:
    """A read-only attribute of an Endpoint that is its transport's attribute ``name``."""
    return property(lambda self: getattr(self.transport, name), doc=doc or f"The transport's ``{name}``.")


class Endpoint:
    """One MAVLink endpoint: a transport (UDP or TCP) and a message layer speaking as (source_system,
    source_component)."""

    def __init__(self, device: str, source_system: int = 255, source_component: int = 190, repeat_window: int = 0):
        """``repeat_window`` > 0 (messages): a unit byte-identical to one of the last that many distinct ones is
        not parsed again (:class:`RecentParses`); its frames are handled, and counted, as the original's were."""
        mode, host, port = parse_device(device)
        try:
            self.transport = open_transport(mode, host, port)
        except OSError as e:
            raise EndpointError(f"{device!r}: {e.strerror or e}") from None
        self.recent = RecentParses(repeat_window) if repeat_window > 0 else None
        self.device = device
        self.mode = mode
        self.stream = self.transport.stream
        self.server = mode == "udpin"
        # Whom send() answers: a udpin or TCP side, the last valid sender (set by receive()); udpout, its peer.
        self.answers_sender = mode != "udpout"
        self.peer: tuple[str, int] | None = None if self.answers_sender else self.transport.remote
        self.peer_verified = False
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True  # a refused frame becomes MAVLink_bad_data, which we count and drop
        self.bad_frames = 0
        self.bad_reasons: dict[str, int] = {}
        self.unknown_frames = 0      # valid frames of a message id this dialect does not know: ignored
        self.signature_rejects = 0
        self.frames_in = 0
        self.frames_out = 0

    # ---- the transport's ------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self.transport.fileno()

    # The transport's counters and state, read through (the transport owns them; transport.py's classes).
    local_address = _of_transport("local_address")
    refused = _of_transport("refused", "The peer is gone: ICMP port-unreachable reports (UDP), refused or ended "
                                       "connections (TCP).")
    send_errors = _of_transport("send_errors")
    last_error = _of_transport("last_error")
    clients_evicted = _of_transport("clients_evicted")
    kernel_stamps = _of_transport("kernel_stamps")

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped at this socket (UDP); None for TCP, which drops none (a full receive buffer
        holds the sender back instead)."""
        return self.transport.kernel_drops()

    def stream_counts(self) -> dict | None:
        """TCP: connections made, ended and refused, accept and flush errors, and whether one is up now; None for
        UDP."""
        return self.transport.counts()

    def keep_up(self) -> None:
        """TCP: re-arm accepting, (re)connect when due, write the backlog (a loop that waits on ``fileno`` itself
        calls this once per pass; ``wait`` does it anyway)."""
        self.transport.keep_up()

    def wait(self, wall_deadline: float) -> bool:
        """Block until a unit is readable or the wall clock reaches ``wall_deadline``; True if readable."""
        return bool(wait_many([self], wall_deadline))

    def close(self) -> None:
        try:
            self.transport.close()
        except OSError:
            pass

    # ---- bytes ------------------------------------------------------------------------------------
    def recv(self, limit: int = 64) -> list[bytes]:
        """Up to ``limit`` units waiting now (datagrams, or a stream's whole frames); empty when nothing is."""
        return self.transport.recv(limit)

    def recv_stamped(self, limit: int = 64) -> list[tuple[float, bytes]]:
        """As :meth:`recv`, each unit with the wall time the kernel took it in (UDP, SO_TIMESTAMPNS; the read time
        for TCP and where the platform has none): what tells a datagram queued before an event from one after it."""
        return [(stamp, unit) for stamp, unit, _ in self.transport.read(limit) if unit is not None]

    def send(self, data) -> bytes | None:
        """Send one unit: bytes as they are, a pymavlink message packed. Returns the bytes sent, or None when they
        could not go (no peer yet; an OS error, counted in ``send_errors``)."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            mav = self.mav
            data = data.pack(mav)
            mav.seq = (mav.seq + 1) % 256     # as MAVLink.send does: receivers count gaps, and a repeat is a copy
        if self.transport.send(data, self.peer) is not None:
            return None
        self.frames_out += 1
        return data

    # ---- messages ---------------------------------------------------------------------------------
    def receive(self, limit: int = 256) -> list[tuple[float, object]]:
        """The frames of up to ``limit`` units waiting now, each with the wall time its unit was taken in.

        Bounded, so that under a flood the caller's loop still gets round to its timers and model events."""
        out = []
        for stamp, unit, addr in self.transport.read(limit):
            if unit is None:
                # A TCP connection ended: the next peer is whoever speaks on the next connection.
                self.peer, self.peer_verified = None, False
                continue
            msgs, broken = self._parse(unit)
            for reason in broken:
                self._bad(reason)
            self._take(stamp, msgs, addr, out)
        return out

    def _take(self, stamp: float, msgs: list, addr, out: list) -> None:
        """One unit's frames: rejections counted, valid frames into ``out``."""
        if self.answers_sender:
            # Reply to whoever last sent a valid frame (with signing on: a validly signed one), so garbage
            # or an unsigned intruder on the port cannot turn our telemetry away from the GCS. Until a valid
            # frame has come, a frame refused only for its signature names a provisional peer: a GCS must
            # hear our (signed) heartbeat before it can sign anything, as with a real autopilot.
            if any(m.get_type() != "BAD_DATA" for m in msgs):
                self.peer, self.peer_verified = addr, True
            elif not self.peer_verified and any(getattr(m, "reason", "") == "Invalid signature" for m in msgs):
                self.peer = addr
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if getattr(m, "reason", "") == "Invalid signature":
                    self.signature_rejects += 1   # counted by kind in gsrc_mav.mavlink.signing, not as garbage
                else:
                    self._bad(bad_data_reason(str(m.reason)))
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                self.unknown_frames += 1
                continue
            self.frames_in += 1
            out.append((stamp, m))

    def _parse(self, unit: bytes) -> tuple[list, tuple[str, ...]]:
        """(frames, rejections besides the BAD_DATA frames) of one unit. Each whole frame the framer finds is
        parsed alone, so pymavlink never holds a partial frame: the parser is empty before and after every frame.
        A copy of a recent unit is looked up, not parsed (never with signing on: a copy of a signed frame is a
        replay, which the check must see)."""
        recent = self.recent if self.mav.signing.secret_key is None else None
        if recent is not None:
            hit = recent.get(unit)
            if hit is not None:
                return hit
        msgs, broken = [], []
        cut = pieces(unit)
        parse_char = self.mav.parse_char
        for kind, start, end in cut:
            if kind == FRAME:
                try:
                    m = parse_char(unit if len(cut) == 1 else unit[start:end])
                except Exception:  # pymavlink raises on some malformed frames even when robust; count, drop
                    m = None
                if m is None:
                    broken.append(UNDECODABLE)
                else:
                    msgs.append(m)
            else:
                broken.append(STRAY_BYTES if kind == STRAY else TRUNCATED)
        parse = (msgs, tuple(broken))
        if recent is not None:
            recent.put(unit, parse)
        return parse

    def _bad(self, reason: str) -> None:
        self.bad_frames += 1
        self.bad_reasons[reason] = self.bad_reasons.get(reason, 0) + 1


# The name the BS and the vehicle stub use; the same class.
MavEndpoint = Endpoint


class MemoryEndpoint:
    """What the proxy uses of an endpoint, in memory: the datagrams ``batch`` holds are handed out by the next read,
    and every send is kept as (``now()``, bytes). A proxy driven in one process on a fake clock (tests,
    gsrc-mav bench linktrace, the benchmarks' per-frame work) reads and writes through these instead of
    sockets."""

    stream = False
    refused = send_errors = clients_evicted = 0
    last_error = None

    def __init__(self, now=lambda: 0.0):
        self.now = now
        self.batch: list[bytes] = []
        self.sent: list[tuple[float, bytes]] = []

    def recv(self) -> list[bytes]:
        b, self.batch = self.batch, []
        return b

    def recv_stamped(self) -> list[tuple[float, bytes]]:
        t = self.now()
        return [(t, d) for d in self.recv()]

    def send(self, data):
        self.sent.append((self.now(), bytes(data)))
        return data

    def kernel_drops(self) -> None:
        return None

    def stream_counts(self) -> None:
        return None

    def close(self) -> None:
        pass
