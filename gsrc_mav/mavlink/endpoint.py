"""The one MAVLink endpoint of every process (the proxy's two sides, the BS, the vehicle stub), named with
pymavlink connection strings: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:`` (as udpin), ``tcp:``, ``tcpin:``.

Two levels on one socket:

- bytes (the proxy): ``recv()`` gives whole datagrams, ``send(bytes)`` sends one. A ``udpin`` side answers every
  client it heard from recently (at most ``MAX_CLIENTS``, the most recent), as mavutil's udpin does; a ``udpout``
  side is connected to its peer, so it hears ICMP port-unreachable (how the proxy learns that the vehicle is gone)
  and sends without sendto's address parsing. TCP goes through mavutil, which also accepts and reconnects, and is
  read as a byte stream.
- messages (the BS, the vehicle): ``receive()`` parses each datagram with pymavlink's MAVLink 2 dialect (which also
  reads MAVLink 1) and stamps it with the kernel's receive time; ``send(msg)`` packs and sends. Bytes that do not
  parse are counted by reason and dropped, never raised. Each datagram is parsed on its own: a frame cut off at a
  datagram's end is dropped there, not joined to the next datagram (which would cost the next, valid, frame too).
  A ``udpin`` endpoint then replies to whoever last sent a valid frame (the way an autopilot answers its GCS).
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import sys
import time
from collections import deque

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from . import frames  # noqa: F401  (selects the MAVLink 2 dialect before pymavlink loads)

UDP_MAX = 65535
SCHEMES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
MAX_CLIENTS = 8      # a udpin side answers at most this many peers, the most recently heard: a flood from many
                     # source ports must not grow the list (and the fan-out of every send) without bound
# pymavlink's MAVLink_bad_data reasons (their leading words) -> our reasons (the names of emulator.frames.REASONS).
# A bad signature is not garbage: it is counted apart (signature_rejects, gsrc_mav.mavlink.signing).
_BAD_DATA_REASONS = (("Bad prefix", "stray_bytes"), ("invalid MAVLink CRC", "bad_crc"),
                     ("invalid incompat_flags", "bad_flags"), ("invalid MAVLink message length", "bad_length"))
TRUNCATED = "truncated"
UNDECODABLE = "undecodable"   # any other pymavlink refusal (a payload it cannot unpack, ...)


def udp_kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped at this socket because its receive buffer was full (Linux /proc/net/udp,
    the row whose inode is the socket's); None where that cannot be read."""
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


_REFUSED = object()     # Endpoint._recvmsg: the read returned an ICMP port-unreachable report, not a datagram


def _kernel_stamp(anc) -> float:
    """The SO_TIMESTAMPNS stamp among a recvmsg's ancillary data; the time now where there is none."""
    for level, kind, payload in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            return sec + nsec * 1e-9
    return time.time()


def _ask_kernel_stamps(sock: socket.socket) -> bool:
    """SO_TIMESTAMPNS on ``sock`` (Linux); whether the kernel will stamp each datagram's arrival."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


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


class Endpoint:
    """One MAVLink endpoint: a UDP socket (or a mavutil TCP connection) speaking as (source_system,
    source_component)."""

    def __init__(self, device: str, source_system: int = 255, source_component: int = 190, repeat_window: int = 0):
        """``repeat_window`` > 0 (messages): a datagram byte-identical to one of the last that many distinct ones is
        not parsed again (:class:`RecentParses`); its frames are handled, and counted, as the original's were."""
        mode, host, port = parse_device(device)
        self.recent = RecentParses(repeat_window) if repeat_window > 0 else None
        self.device = device
        self.mode = mode
        self.stream = mode.startswith("tcp")
        self.server = mode == "udpin"
        self.conn = None
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None     # messages: whom send() answers (udpin: the last valid sender)
        self.clients: list[tuple[str, int]] = []     # bytes, udpin: every peer heard from recently, in order
        self.connected = False
        if self.stream:
            from pymavlink import mavutil

            try:
                self.conn = mavutil.mavlink_connection(device, source_system=source_system, autoreconnect=True)
            except OSError as e:
                raise EndpointError(f"{device!r}: {e.strerror or e}") from None
            except Exception as e:  # mavutil raises plain exceptions for bad strings
                raise EndpointError(f"{device!r}: {e}") from None
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                if self.server:
                    sock.bind((host, port))
                else:
                    self.peer = (socket.gethostbyname(host), port)
                    # Connected, the socket hears ICMP port-unreachable (ECONNREFUSED on the next send or receive)
                    # and only that peer; send() then skips sendto's address parsing and route lookup.
                    sock.connect(self.peer)
                    self.connected = True
            except OSError as e:
                sock.close()
                raise EndpointError(f"{device!r}: {e.strerror or e}") from None
            sock.setblocking(False)
            # Room for bursts (a flood, a 64 KiB datagram): drained in batches between releases and timers.
            for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 21)
                except OSError:
                    pass
            self.sock = sock
        # Kernel arrival stamps, asked for at once: a datagram queued before the option was set carries none
        # (the stamp would be the time it is read, which is what recv_stamped must tell apart from arrival).
        self.kernel_stamps = self.sock is not None and _ask_kernel_stamps(self.sock)
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True  # garbage becomes MAVLink_bad_data, which we count and drop
        self.send_errors = 0
        self.refused = 0                 # ICMP port-unreachable reports (ECONNREFUSED) on send or receive
        self.last_error: str | None = None
        self.clients_evicted = 0
        self.bad_frames = 0
        self.bad_reasons: dict[str, int] = {}
        self.unknown_frames = 0      # valid frames of a message id this dialect does not know: ignored
        self.signature_rejects = 0
        self.peer_verified = False
        self.frames_in = 0
        self.frames_out = 0

    def fileno(self) -> int:
        if self.sock is not None:
            return self.sock.fileno()
        return self.conn.fd if getattr(self.conn, "fd", None) is not None else self.conn.port.fileno()

    @property
    def local_address(self):
        return self.sock.getsockname() if self.sock is not None else None

    # ---- bytes ------------------------------------------------------------------------------------
    def recv(self, limit: int = 64) -> list[bytes]:
        """Up to ``limit`` datagrams (UDP) or one chunk of the stream (TCP); empty when nothing is waiting."""
        if self.sock is None:
            try:
                data = self.conn.recv(16384)
            except OSError:
                return []
            return [bytes(data)] if data else []
        out = []
        sock = self.sock
        server = self.server
        for _ in range(limit):
            try:
                data, addr = sock.recvfrom(UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno == errno.ECONNREFUSED:   # ICMP from a peer not (or no longer) listening
                    self.refused += 1
                    continue
                break
            if server:
                self._heard_client(addr)
            out.append(data)
        return out

    def _heard_client(self, addr) -> None:
        """A server's clients, most recently heard last (at most MAX_CLIENTS)."""
        clients = self.clients
        if clients and addr == clients[-1]:
            return
        if addr in clients:
            clients.remove(addr)          # most recently heard last
        clients.append(addr)
        if len(clients) > MAX_CLIENTS:
            del clients[0]
            self.clients_evicted += 1

    def send(self, data) -> bytes | None:
        """Send one datagram (or stream write): bytes as they are, a pymavlink message packed. Returns the bytes
        sent, or None when they could not go (no peer yet; an OS error, counted in ``send_errors``)."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            mav = self.mav
            data = data.pack(mav)
            mav.seq = (mav.seq + 1) % 256     # as MAVLink.send does: receivers count gaps, and a repeat is a copy
        try:
            if self.connected:
                self.sock.send(data)
            elif self.sock is None:
                self.conn.write(data)
            elif self.peer is not None:
                self.sock.sendto(data, self.peer)
            elif self.clients:
                for addr in self.clients:
                    self.sock.sendto(data, addr)
            else:
                self.last_error = "no peer yet"
                return None       # a udpin side has heard from no one yet: nowhere to send
        except OSError as e:
            self.send_errors += 1
            self.last_error = errno.errorcode.get(e.errno, str(e)) if e.errno else str(e)
            if e.errno == errno.ECONNREFUSED:
                self.refused += 1       # a peer that went away is not our failure, but it is worth knowing
            return None
        self.frames_out += 1
        return data

    # ---- messages ---------------------------------------------------------------------------------
    def wait(self, wall_deadline: float) -> bool:
        """Block until a datagram is readable or the wall clock reaches ``wall_deadline``; True if readable."""
        timeout = max(0.0, wall_deadline - time.time())
        r, _, _ = select.select([self.fileno()], [], [], timeout)
        return bool(r)

    def recv_stamped(self, limit: int = 64) -> list[tuple[float, bytes]]:
        """As :meth:`recv`, each datagram with the wall time the kernel took it in (SO_TIMESTAMPNS; the time it was
        read where the platform has none): what tells a datagram queued before an event from one after it."""
        if self.sock is None:
            return [(time.time(), d) for d in self.recv(limit)]
        out = []
        for _ in range(limit):
            got = self._recvmsg()
            if got is _REFUSED:
                continue
            if got is None:
                break
            stamp, data, addr = got
            if self.server:
                self._heard_client(addr)
            out.append((stamp, data))
        return out

    def _recvmsg(self):
        """One datagram as (kernel stamp, bytes, sender); None when nothing is waiting (or the socket failed);
        _REFUSED after an ICMP port-unreachable report, counted in ``refused``."""
        try:
            data, anc, _, addr = self.sock.recvmsg(UDP_MAX, 64)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as e:
            if e.errno == errno.ECONNREFUSED:   # e.g. from an earlier send on loopback
                self.refused += 1
                return _REFUSED
            return None
        return _kernel_stamp(anc), data, addr

    def receive(self, limit: int = 256) -> list[tuple[float, object]]:
        """The frames of up to ``limit`` datagrams waiting now, each with the wall time its datagram was read.

        Bounded, so that under a flood the caller's loop still gets round to its timers and model events."""
        out = []
        if self.sock is None:
            chunk = self.recv()
            out = []
            for data in chunk:
                msgs, broken = self._parse(data)
                for reason in broken:
                    self._bad(reason)
                out.extend((time.time(), m) for m in msgs)
            return out
        for _ in range(limit):
            got = self._recvmsg()
            if got is None or got is _REFUSED:    # a refusal ends this batch, as nothing waiting does
                break
            stamp, data, addr = got
            msgs, broken = self._parse(data)
            for reason in broken:
                self._bad(reason)
            if self.server:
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
        try:
            if self.conn is not None:
                self.conn.close()
            if self.sock is not None:
                self.sock.close()
        except Exception:
            pass


# The name the BS and the vehicle stub use; the same class.
MavEndpoint = Endpoint
