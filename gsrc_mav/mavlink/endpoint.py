"""The one MAVLink endpoint of every process (the proxy's two sides, the BS, the vehicle stub), named with
pymavlink connection strings: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:`` (as udpin), ``tcp:``, ``tcpin:``.

Two levels on one socket:

- bytes (the proxy): ``recv()`` gives whole datagrams, ``send(bytes)`` sends one. A ``udpin`` side answers every
  client it heard from recently (at most ``MAX_CLIENTS``, the most recent), as mavutil's udpin does; a ``udpout``
  side is connected to its peer, so it hears ICMP port-unreachable (how the proxy learns that the vehicle is gone)
  and sends without sendto's address parsing. TCP (:class:`TcpStream`) is a byte stream that outlives its
  connections: ``recv()`` gives what was read, ``None`` where a connection ended, and the proxy joins the reads
  into whole frames (``emulator.frames.StreamJoiner``).
- messages (the BS, the vehicle): ``receive()`` parses each datagram with pymavlink's MAVLink 2 dialect (which also
  reads MAVLink 1) and stamps it with the kernel's receive time; ``send(msg)`` packs and sends. Bytes that do not
  parse are counted by reason and dropped, never raised. Each datagram is parsed on its own: a frame cut off at a
  datagram's end is dropped there, not joined to the next datagram (which would cost the next, valid, frame too).
  A TCP stream is parsed as one: a frame split across reads is joined, garbage between frames is counted and
  skipped to the next magic byte, and only a frame cut off by the connection's end is dropped as truncated.
  A ``udpin`` endpoint then replies to whoever last sent a valid frame (the way an autopilot answers its GCS).
"""

from __future__ import annotations

import errno
import os
import select
import selectors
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
STREAM_READ = 4096            # bytes per read of a TCP stream: one read's frames are handled before the next read
RECONNECT_FIRST = 0.1         # wall s: a tcp: endpoint connects again this long after a refusal or a lost connection,
RECONNECT_MAX = 2.0           # doubling at each refusal up to this; back to RECONNECT_FIRST once connected
STREAM_BACKLOG = 1 << 20      # bytes written to a TCP peer that its kernel has not taken yet; past it a frame is
                              # dropped whole (send_errors), never cut, so the stream stays in frames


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


class TcpStream:
    """One TCP byte stream that outlives its connections, never blocking.

    ``tcpin``: listens and serves one peer at a time; a new connection replaces the current one (a peer that
    restarts is served at once, before its old connection's end is noticed). ``tcp``: connects, and after a refusal
    or a lost connection connects again RECONNECT_FIRST later, doubling up to RECONNECT_MAX while refused. Callers
    wait on one descriptor (an epoll set of the listening, connecting and connected sockets), as on a UDP socket:
    it is readable when a read, an accept, a finished connect or a backlog flush has work to do.
    """

    def __init__(self, mode: str, host: str, port: int):
        self.mode = mode
        self.addr = (socket.gethostbyname(host), port)
        self.selector = selectors.DefaultSelector()
        self.listener: socket.socket | None = None
        self.sock: socket.socket | None = None      # the connection (or, with ``connecting``, the attempt)
        self.connecting = False
        self.remote: tuple[str, int] | None = None
        self.backlog = bytearray()                  # written, not yet taken by the kernel
        self.retry_at = 0.0
        self.backoff = RECONNECT_FIRST
        self.connections = 0        # connections made (tcpin: accepted)
        self.ended = 0              # connections that ended: the peer closed or reset it, or a new one replaced it
        self.refused = 0            # tcp: connection attempts refused
        self._ends = 0              # ends not yet reported by read()
        if mode == "tcpin":
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                ls.bind(self.addr)
                ls.listen(4)
            except OSError:
                ls.close()
                raise
            ls.setblocking(False)
            self.listener = ls
            self.selector.register(ls, selectors.EVENT_READ)
        else:
            self._connect()

    def fileno(self) -> int:
        return self.selector.fileno()

    @property
    def up(self) -> bool:
        return self.sock is not None and not self.connecting

    def _watch(self, sock, events: int) -> None:
        try:
            self.selector.modify(sock, events)
        except KeyError:
            self.selector.register(sock, events)

    def _connect(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        err = s.connect_ex(self.addr)
        if err == 0:
            self._established(s)
        elif err in (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            self.sock, self.connecting = s, True
            self._watch(s, selectors.EVENT_WRITE)      # writable once the attempt has an outcome
        else:
            s.close()
            self._refused()

    def _refused(self) -> None:
        self.refused += 1
        self._retry_later()

    def _retry_later(self) -> None:
        """The next attempt waits ``backoff``, and the one after it twice that (up to RECONNECT_MAX)."""
        self.retry_at = time.time() + self.backoff
        self.backoff = min(2 * self.backoff, RECONNECT_MAX)

    def _established(self, s: socket.socket) -> None:
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)   # a frame goes when written, as a datagram would
        try:
            self.remote = s.getpeername()[:2]
        except OSError:
            self.remote = None
        self.sock, self.connecting = s, False
        self._watch(s, selectors.EVENT_READ)
        self.connections += 1
        self.backoff = RECONNECT_FIRST

    def _drop(self) -> None:
        """End the current connection (or attempt); a connection's end is reported by the next read()."""
        s = self.sock
        if s is None:
            return
        try:
            self.selector.unregister(s)
        except (KeyError, ValueError):
            pass
        s.close()
        ended = not self.connecting      # (a failed attempt is the caller's to count: _refused)
        self.sock, self.connecting, self.remote = None, False, None
        self.backlog.clear()             # bytes for a peer that is gone
        if ended:
            self.ended += 1
            self._ends += 1
            if self.mode == "tcp":
                self._retry_later()

    def keep_up(self) -> None:
        """Accept a new peer (tcpin), settle a connection attempt or start one that is due (tcp), write what the
        backlog holds. Cheap when there is nothing to do; called by every read and by ``Endpoint.wait`` (the proxy,
        which waits on the descriptor itself, calls it once per pass)."""
        if self.listener is not None:
            while True:
                try:
                    s, _ = self.listener.accept()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self._drop()      # the newest connection is the peer
                self._established(s)
        elif self.sock is None:
            if time.time() >= self.retry_at:
                self._connect()
        elif self.connecting:
            _, writable, _ = select.select([], [self.sock], [], 0)
            if writable:
                err = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err == 0:
                    self._established(self.sock)
                else:
                    self._drop()
                    self._refused()
        if self.backlog and self.up:
            self._flush()

    def read(self, limit: int) -> list:
        """Up to ``limit`` reads of the current connection, each the bytes it gave; ``None`` where a connection
        ended (what follows, if anything, is the next connection's)."""
        out: list = []
        self._read(out, limit)       # the current peer's last bytes before a newer connection replaces it
        self.keep_up()
        self._read(out, limit)
        return out

    def _report_ends(self, out: list) -> None:
        if self._ends:
            out.extend([None] * self._ends)
            self._ends = 0

    def _read(self, out: list, limit: int) -> None:
        # An end not yet reported belongs to a connection older than the current one (a wait or a write may have
        # accepted this one): it goes first, or the new peer's first bytes would be cut off by it.
        self._report_ends(out)
        for _ in range(limit):
            if not self.up:
                return
            try:
                data = self.sock.recv(STREAM_READ)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""           # reset by the peer: an end, as a close is
            if not data:
                self._drop()
                self._report_ends(out)
                return
            out.append(data)

    def write(self, data) -> str | None:
        """Queue ``data`` whole for the peer and write what the kernel takes; None if done, else why not."""
        if not self.up:
            return "not connected"
        backlog = self.backlog
        if backlog:
            if len(backlog) + len(data) > STREAM_BACKLOG:
                return "stream backlog full"
            backlog += data
            self._flush()
            return None
        try:
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as e:
            # The peer is gone: its connection's end is read (EOF or reset) where the next read notices it.
            return errno.errorcode.get(e.errno, str(e)) if e.errno else str(e)
        if n < len(data):
            backlog += memoryview(data)[n:]
            self._watch(self.sock, selectors.EVENT_READ | selectors.EVENT_WRITE)
        return None

    def _flush(self) -> None:
        try:
            n = self.sock.send(self.backlog)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        del self.backlog[:n]
        if not self.backlog:
            self._watch(self.sock, selectors.EVENT_READ)

    def wake_at(self) -> float | None:
        """When ``keep_up`` next has timed work (a connection attempt due), if any."""
        return self.retry_at if self.mode == "tcp" and self.sock is None else None

    def counts(self) -> dict:
        return {"connections": self.connections, "connections_ended": self.ended, "connects_refused": self.refused,
                "connected": self.up}

    def close(self) -> None:
        for s in (self.sock, self.listener):
            if s is not None:
                s.close()
        self.sock = self.listener = None
        self.selector.close()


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
    """One MAVLink endpoint: a UDP socket (or a :class:`TcpStream`) speaking as (source_system,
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
        self.tcp: TcpStream | None = None
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None     # messages: whom send() answers (udpin: the last valid sender)
        self.clients: list[tuple[str, int]] = []     # bytes, udpin: every peer heard from recently, in order
        self.connected = False
        if self.stream:
            try:
                self.tcp = TcpStream(mode, host, port)
            except OSError as e:
                raise EndpointError(f"{device!r}: {e.strerror or e}") from None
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
        return self.tcp.fileno()

    @property
    def local_address(self):
        if self.tcp is not None:
            return self.tcp.listener.getsockname() if self.tcp.listener is not None else None
        return self.sock.getsockname() if self.sock is not None else None

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped at this socket (:func:`udp_kernel_drops`); None for TCP, which drops none
        (a full receive buffer holds the sender back instead)."""
        return udp_kernel_drops(self.sock) if self.sock is not None else None

    def stream_counts(self) -> dict | None:
        """TCP: connections made, ended and refused, and whether one is up now; None for UDP."""
        return self.tcp.counts() if self.tcp is not None else None

    def keep_up(self) -> None:
        """TCP: accept a new peer, (re)connect when due, write the backlog (a loop that waits on ``fileno`` itself
        calls this once per pass; ``wait`` and every read and write do it anyway)."""
        self.tcp.keep_up()
        self._tcp_refused()

    def _tcp_refused(self) -> None:
        # For TCP, ``refused`` counts refused connection attempts and connections that ended: the proxy's vehicle
        # gaps open on it as on ICMP port-unreachable.
        tcp = self.tcp
        self.refused = tcp.refused + tcp.ended

    # ---- bytes ------------------------------------------------------------------------------------
    def recv(self, limit: int = 64) -> list[bytes]:
        """Up to ``limit`` datagrams (UDP) or reads of the stream (TCP, ``None`` where a connection ended: a frame
        may be cut across reads, see ``emulator.frames.StreamJoiner``); empty when nothing is waiting."""
        if self.sock is None:
            out = self.tcp.read(limit)
            self._tcp_refused()
            return out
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
                why = self.tcp.write(data)
                if why is not None:
                    self.last_error = why
                    if why != "not connected":    # as a udpin side with no peer yet: nowhere to send, no fault
                        self.send_errors += 1
                    return None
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
        if self.tcp is not None:
            self.keep_up()
            retry = self.tcp.wake_at()
            if retry is not None:
                wall_deadline = min(wall_deadline, retry)     # a connection attempt falls due before
        timeout = max(0.0, wall_deadline - time.time())
        r, _, _ = select.select([self.fileno()], [], [], timeout)
        return bool(r)

    def recv_stamped(self, limit: int = 64) -> list[tuple[float, bytes]]:
        """As :meth:`recv`, each datagram with the wall time the kernel took it in (SO_TIMESTAMPNS; the time it was
        read where the platform has none): what tells a datagram queued before an event from one after it."""
        if self.sock is None:
            return [(time.time(), d) for d in self.recv(limit)]     # TCP has no kernel stamps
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
            for data in self.recv(min(limit, 64)):
                if data is None:
                    self._stream_ended()
                    continue
                msgs, broken = self._parse_stream(data)
                for reason in broken:
                    self._bad(reason)
                self._take(time.time(), msgs, self.tcp.remote, out)
            return out
        for _ in range(limit):
            got = self._recvmsg()
            if got is None or got is _REFUSED:    # a refusal ends this batch, as nothing waiting does
                break
            stamp, data, addr = got
            msgs, broken = self._parse(data)
            for reason in broken:
                self._bad(reason)
            self._take(stamp, msgs, addr, out)
        return out

    def _take(self, stamp: float, msgs: list, addr, out: list) -> None:
        """One datagram's (or stream read's) frames: rejections counted, valid frames into ``out``."""
        if self.server or self.tcp is not None:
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

    def _parse_stream(self, data: bytes) -> tuple[list, tuple[str, ...]]:
        """(frames, rejections besides the BAD_DATA frames) of one read of a stream, joined to what the reads
        before left: pymavlink's parser keeps a partial frame for the next read and resynchronises on the next magic
        byte after garbage (a BAD_DATA "Bad prefix" frame, counted as stray bytes)."""
        mav = self.mav
        msgs, broken = [], []
        while True:
            at = mav.buf_index
            try:
                m = mav.parse_char(data)
            except Exception:  # as in _parse; the frame that raised is skipped, the ones after it still parse
                broken.append(UNDECODABLE)
                m = None
                if mav.buf_len() > 0:
                    if mav.buf_index == at:
                        mav.buf_index += 1      # no progress: skip the byte, resynchronise on the next magic
                    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                    data = b""
                    continue
            data = b""
            if m is None:
                break
            msgs.append(m)
        if mav.buf_index:
            # pymavlink keeps the bytes it has parsed until its buffer empties, which on a stream cut mid-frame at
            # every read may be never: keep only the partial frame (< 300 bytes).
            del mav.buf[:mav.buf_index]
            mav.buf_index = 0
        return msgs, tuple(broken)

    def _stream_ended(self) -> None:
        """A TCP connection ended: a partial frame it left is truncated, not joined to the next connection's
        bytes, and the next peer is whoever speaks on the next connection."""
        if self.mav.buf_len() > 0:
            self._bad(TRUNCATED)
        self._reset_parser()
        self.peer, self.peer_verified = None, False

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
            if self.tcp is not None:
                self.tcp.close()
            if self.sock is not None:
                self.sock.close()
        except Exception:
            pass


# The name the BS and the vehicle stub use; the same class.
MavEndpoint = Endpoint
