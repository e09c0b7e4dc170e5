"""A small MAVLink-over-UDP endpoint for the BS and the vehicle stub, named with pymavlink connection strings.

``udpin:HOST:PORT`` binds and replies to whichever peer sent to it last (the way an autopilot answers its GCS);
``udpout:HOST:PORT`` sends to a fixed peer. Frames are parsed and packed with pymavlink's MAVLink 2 dialect, which
also reads MAVLink 1; bytes that do not parse are counted by reason and dropped, never raised. Each datagram is
parsed on its own: a frame cut off at a datagram's end is dropped there, not joined to the next datagram (which
would cost the next, valid, frame too). Every datagram is stamped with the wall time it was read, so a receiver can
place it on the shared clock without the parse time.
"""

from __future__ import annotations

import select
import socket
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from . import frames  # noqa: F401  (selects the MAVLink 2 dialect before pymavlink loads)

UDP_MAX = 65535
# pymavlink's MAVLink_bad_data reasons (their leading words) -> our reasons (the names of emulator.frames.REASONS).
# A bad signature is not garbage: it is counted apart (signature_rejects, gsrc_mav.mavlink.signing).
_BAD_DATA_REASONS = (("Bad prefix", "stray_bytes"), ("invalid MAVLink CRC", "bad_crc"),
                     ("invalid incompat_flags", "bad_flags"), ("invalid MAVLink message length", "bad_length"))
TRUNCATED = "truncated"
UNDECODABLE = "undecodable"   # any other pymavlink refusal (a payload it cannot unpack, ...)


def udp_kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped at this socket because its receive buffer was full (Linux /proc/net/udp,
    the row whose inode is the socket's); None where that cannot be read."""
    import os

    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                cols = line.split()
                if len(cols) > 9 and cols[9] == inode:
                    return int(cols[-1])
    except (OSError, ValueError, StopIteration):
        pass
    return None


def bad_data_reason(text: str) -> str:
    for prefix, reason in _BAD_DATA_REASONS:
        if text.startswith(prefix):
            return reason
    return UNDECODABLE
# Linux SO_TIMESTAMPNS (not exported by Python's socket module): the kernel stamps each datagram on arrival, so the
# reception time does not include however long our loop took to get round to reading it.
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")


class EndpointError(ValueError):
    """A connection string this endpoint cannot open."""


@dataclass(frozen=True)
class Address:
    mode: str   # "udpin" or "udpout"
    host: str
    port: int


def parse_address(text: str) -> Address:
    """``udpin:127.0.0.1:14560`` -> Address; anything else is a one-line error."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "udp"):
        raise EndpointError(f"expected udpin:HOST:PORT or udpout:HOST:PORT, got {text!r}")
    mode = "udpin" if parts[0] == "udp" else parts[0]
    try:
        port = int(parts[2])
    except ValueError:
        raise EndpointError(f"bad port in {text!r}") from None
    if not 0 < port < 65536:
        raise EndpointError(f"port out of range in {text!r}")
    return Address(mode, parts[1] or "127.0.0.1", port)


class RecentParses:
    """The parses of the last ``window`` distinct datagrams, looked up by their bytes (one hash, one dict lookup):
    a byte-identical copy gets the same frames without being parsed again. A copy is counted (``hits``) and not
    remembered again, so the original leaves after ``window`` other distinct datagrams, whatever the flood of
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


class MavEndpoint:
    """One UDP socket speaking MAVLink as (source_system, source_component)."""

    def __init__(self, address: str, source_system: int, source_component: int, repeat_window: int = 0):
        """``repeat_window`` > 0: a datagram byte-identical to one of the last that many distinct ones is not
        parsed again (:class:`RecentParses`); its frames are handled, and counted, as the original's were."""
        self.address = parse_address(address)
        self.recent = RecentParses(repeat_window) if repeat_window > 0 else None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        try:
            if self.address.mode == "udpin":
                self.sock.bind((self.address.host, self.address.port))
            else:
                self.peer = (socket.gethostbyname(self.address.host), self.address.port)
        except OSError as e:
            self.sock.close()
            raise EndpointError(f"cannot open {address}: {e.strerror}") from None
        # Room for bursts (a flood, a 64 KiB datagram), as the proxy's sides have; the kernel may grant less.
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        except OSError:
            pass
        self.kernel_stamps = False
        if sys.platform.startswith("linux"):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True  # garbage becomes MAVLink_bad_data, which we count and drop
        self.bad_frames = 0
        self.bad_reasons: dict[str, int] = {}
        self.unknown_frames = 0      # valid frames of a message id this dialect does not know: ignored
        self.signature_rejects = 0
        self.peer_verified = False
        self.frames_in = 0
        self.frames_out = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg) -> bytes | None:
        """Pack and send ``msg``; returns the bytes, or None while a udpin endpoint has heard from no one."""
        if self.peer is None:
            return None
        buf = msg.pack(self.mav)
        try:
            self.sock.sendto(buf, self.peer)
            self.frames_out += 1
        except OSError:
            return None  # a peer that went away (ECONNREFUSED) is not our failure
        return buf

    def wait(self, wall_deadline: float) -> bool:
        """Block until a datagram is readable or the wall clock reaches ``wall_deadline``; True if readable."""
        timeout = max(0.0, wall_deadline - time.time())
        r, _, _ = select.select([self.sock], [], [], timeout)
        return bool(r)

    def receive(self, limit: int = 256) -> list[tuple[float, object]]:
        """The frames of up to ``limit`` datagrams waiting now, each with the wall time its datagram was read.

        Bounded, so that under a flood the caller's loop still gets round to its timers and model events."""
        out = []
        for _ in range(limit):
            try:
                data, anc, _, addr = self.sock.recvmsg(UDP_MAX, 64)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # e.g. ECONNREFUSED from an earlier send on loopback
            stamp = time.time()
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    stamp = sec + nsec * 1e-9
            msgs, broken = self._parse(data)
            for reason in broken:
                self._bad(reason)
            if self.address.mode == "udpin":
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
        return out

    def _parse(self, data: bytes) -> tuple[list, tuple[str, ...]]:
        """(frames, rejections besides the BAD_DATA frames) of one datagram. A copy of a recent one is looked up,
        not parsed (never with signing on: a copy of a signed frame is a replay, which the check must see)."""
        recent = self.recent if self.mav.signing.secret_key is None else None
        if recent is not None:
            hit = recent.get(data)
            if hit is not None:
                return hit
        broken = []
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed frames even when robust; count, drop
            msgs = []
            broken.append(UNDECODABLE)
        if self.mav.buf_len() > 0:
            broken.append(TRUNCATED)
        self._reset_parser()
        parse = (msgs, tuple(broken))
        if recent is not None:
            recent.put(data, parse)
        return parse

    def _bad(self, reason: str) -> None:
        self.bad_frames += 1
        self.bad_reasons[reason] = self.bad_reasons.get(reason, 0) + 1

    def _reset_parser(self) -> None:
        """Forget any partial frame: a datagram is a whole unit (pymavlink's parser is written for streams)."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def close(self) -> None:
        self.sock.close()
