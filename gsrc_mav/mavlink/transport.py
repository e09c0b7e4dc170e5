"""The two transports under the endpoint's message layer (docs/design.md §4): UDP and TCP, one class each.

Both hand the layers above the same thing, *units*: a UDP datagram as it came, or a TCP stream cut into whole
frames (:class:`~gsrc_mav.mavlink.framing.StreamJoiner`), so the proxy's byte path and the endpoint's parser read
both alike. The interface (what :class:`~gsrc_mav.mavlink.endpoint.Endpoint` uses):

- ``recv(limit)``: units waiting now (the proxy's byte path); ``read(limit)``: the same as (stamp, unit, sender),
  where a unit of None marks the end of a TCP connection (what follows is the next connection's);
- ``send(data, to)``: None once sent, else why not (a fault also counted in ``send_errors``); ``to`` is whom the
  message layer answers (a udpin side's last valid sender), None for the transport's own choice;
- ``keep_up()``: the timed work of a loop pass (TCP: connect, re-arm accepting, write the backlog); ``wake_at()``
  when it next falls due; ``fileno()``: one descriptor to wait on;
- counters: ``refused`` (the peer is gone: ICMP port-unreachable, or a TCP connection refused or ended),
  ``send_errors``, ``last_error``, ``clients_evicted`` (udpin); ``counts()`` (TCP: its connections and errors; None
  for UDP), ``kernel_drops()``.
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

from .framing import StreamJoiner

UDP_MAX = 65535
MAX_CLIENTS = 8      # a udpin side answers at most this many peers, the most recently heard: a flood from many
                     # source ports must not grow the list (and the fan-out of every send) without bound
STREAM_READ = 4096            # bytes per read of a TCP stream: one read's frames are handled before the next read
STREAM_READS = 64             # reads per call at most (256 KiB, a few thousand frames), whatever the caller's limit
RECONNECT_FIRST = 0.1         # wall s: a tcp: endpoint connects again this long after a refusal or a lost connection,
RECONNECT_MAX = 2.0           # doubling at each refusal up to this; back to RECONNECT_FIRST once connected
ACCEPT_BACKOFF_FIRST = 0.05   # wall s: after a failed accept (EMFILE: no descriptor left) the listener is not
ACCEPT_BACKOFF_MAX = 1.0      # watched for this long, doubling up to this; the waiting peer stays in the kernel's
                              # backlog. Without it the listener stays readable and every wait returns at once.
STREAM_BACKLOG = 1 << 20      # bytes written to a TCP peer that its kernel has not taken yet; past it a frame is
                              # dropped whole (send_errors), never cut, so the stream stays in frames
NO_PEER = "no peer yet"       # a udpin side has heard from no one: nowhere to send, no fault
NOT_CONNECTED = "not connected"   # TCP with no connection up: the same


def error_name(e: OSError) -> str:
    return errno.errorcode.get(e.errno, str(e)) if e.errno else str(e)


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


# Linux SO_TIMESTAMPNS (not exported by Python's socket module): the kernel stamps each datagram on arrival, so the
# reception time does not include however long our loop took to get round to reading it.
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")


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


class UdpTransport:
    """One UDP socket. ``udpin`` binds and answers every client it heard from recently (at most MAX_CLIENTS, the
    most recent), as mavutil's udpin does, unless the message layer names whom to answer; ``udpout`` is connected
    to its peer, so it hears ICMP port-unreachable (how the proxy learns that the vehicle is gone) and sends without
    sendto's address parsing."""

    stream = False

    def __init__(self, mode: str, host: str, port: int):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.remote: tuple[str, int] | None = None      # udpout: the peer
        try:
            if mode == "udpin":
                sock.bind((host, port))
            else:
                self.remote = (socket.gethostbyname(host), port)
                sock.connect(self.remote)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        # Room for bursts (a flood, a 64 KiB datagram): drained in batches between releases and timers.
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 21)
            except OSError:
                pass
        self.sock = sock
        self.server = mode == "udpin"
        # Each datagram is read into this one buffer and copied out at its own size. recvfrom(UDP_MAX) mallocs
        # 64 KiB per datagram and shrinks it in place: a small datagram kept a while (a copy window, a frame in
        # flight) then pins a piece of the heap that the next 64 KiB cannot use, and the heap grows (the proxy
        # with its egress queue: +2.4 MB in its first 3 minutes at 500 datagrams/s, docs/robustness.md).
        self._buf = memoryview(bytearray(UDP_MAX))
        # Kernel arrival stamps, asked for at once: a datagram queued before the option was set carries none
        # (the stamp would be the time it is read, which is what the proxy's gap tracker must tell apart).
        self.kernel_stamps = _ask_kernel_stamps(sock)
        self.clients: list[tuple[str, int]] = []     # udpin: every peer heard from recently, in order
        self.clients_evicted = 0
        self.refused = 0                 # ICMP port-unreachable reports (ECONNREFUSED) on send or receive
        self.send_errors = 0
        self.last_error: str | None = None

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def local_address(self):
        return self.sock.getsockname()

    def kernel_drops(self) -> int | None:
        return udp_kernel_drops(self.sock)

    def counts(self) -> None:
        return None

    def keep_up(self) -> None:
        pass

    def wake_at(self) -> None:
        return None

    def recv(self, limit: int = 64) -> list[bytes]:
        out = []
        sock, buf = self.sock, self._buf
        server = self.server
        for _ in range(limit):
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno == errno.ECONNREFUSED:   # ICMP from a peer not (or no longer) listening
                    self.refused += 1
                    continue
                break
            if server:
                self._heard_client(addr)
            out.append(bytes(buf[:n]))
        return out

    def read(self, limit: int = 64) -> list[tuple[float, bytes, tuple]]:
        """As :meth:`recv`, each datagram with the wall time the kernel took it in (SO_TIMESTAMPNS; the time it was
        read where the platform has none) and its sender: what tells a datagram queued before an event from one
        after it."""
        out = []
        sock, buf = self.sock, self._buf
        for _ in range(limit):
            try:
                n, anc, _, addr = sock.recvmsg_into((buf,), 64)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno == errno.ECONNREFUSED:   # e.g. from an earlier send on loopback
                    self.refused += 1
                    continue
                break
            if self.server:
                self._heard_client(addr)
            out.append((_kernel_stamp(anc), bytes(buf[:n]), addr))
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

    def send(self, data, to=None) -> str | None:
        try:
            if self.remote is not None:
                self.sock.send(data)
            elif to is not None:
                self.sock.sendto(data, to)
            elif self.clients:
                for addr in self.clients:
                    self.sock.sendto(data, addr)
            else:
                self.last_error = NO_PEER
                return NO_PEER
        except OSError as e:
            self.send_errors += 1
            self.last_error = error_name(e)
            if e.errno == errno.ECONNREFUSED:
                self.refused += 1       # a peer that went away is not our failure, but it is worth knowing
            return self.last_error
        return None

    def close(self) -> None:
        self.sock.close()


class TcpTransport:
    """One TCP byte stream that outlives its connections, never blocking.

    ``tcpin``: listens and serves one peer at a time; a newer connection replaces the current one (a peer that
    restarts is served at once, before its old connection's end is noticed). The replacement happens inside
    :meth:`read` and only once the current connection has been read to its end or to what the kernel holds now, so
    the old peer's last bytes (a frame and then a close) come before the new peer's, whatever the caller does
    between reads. ``tcp``: connects, and after a refusal or a lost connection connects again RECONNECT_FIRST later,
    doubling up to RECONNECT_MAX while refused. Callers wait on one descriptor (an epoll set of the listening,
    connecting and connected sockets), as on a UDP socket: it is readable when a read, an accept, a finished connect
    or a backlog flush has work to do.
    """

    stream = True
    kernel_stamps = False
    clients_evicted = 0      # one peer at a time: a replaced one is counted in ``ended``

    def __init__(self, mode: str, host: str, port: int):
        self.mode = mode
        self.addr = (socket.gethostbyname(host), port)
        self.selector = selectors.DefaultSelector()
        self.listener: socket.socket | None = None
        self.sock: socket.socket | None = None      # the connection (or, with ``connecting``, the attempt)
        self.connecting = False
        self.remote: tuple[str, int] | None = None
        self.joiner = StreamJoiner()
        self.backlog = bytearray()                  # written, not yet taken by the kernel
        self.retry_at = 0.0
        self.backoff = RECONNECT_FIRST
        self.accept_at = 0.0                        # tcpin: when the listener is watched again after a failed accept
        self.accept_backoff = ACCEPT_BACKOFF_FIRST
        self.connections = 0        # connections made (tcpin: accepted)
        self.ended = 0              # connections that ended: the peer closed or reset it, or a new one replaced it
        self.connects_refused = 0   # tcp: connection attempts refused
        self.accept_errors = 0      # tcpin: accepts that failed (EMFILE, ENFILE, ENOBUFS, ...)
        self.flush_errors = 0       # backlog writes that failed: the peer is gone, its end is read next
        self.send_errors = 0
        self.last_error: str | None = None
        self.bytes_read = 0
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

    @property
    def refused(self) -> int:
        """Connection attempts refused and connections that ended: the proxy's vehicle gaps open on it as on ICMP
        port-unreachable."""
        return self.connects_refused + self.ended

    @property
    def local_address(self):
        return self.listener.getsockname() if self.listener is not None else None

    def kernel_drops(self) -> None:
        return None      # TCP drops nothing: a full receive buffer holds the sender back instead

    def counts(self) -> dict:
        return {"connections": self.connections, "connections_ended": self.ended,
                "connects_refused": self.connects_refused, "accept_errors": self.accept_errors,
                "flush_errors": self.flush_errors, "connected": self.up}

    def _watch(self, sock, events: int) -> None:
        try:
            self.selector.modify(sock, events)
        except KeyError:
            self.selector.register(sock, events)

    # ---- connections --------------------------------------------------------------------------------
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
        self.connects_refused += 1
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

    def _close_sock(self) -> None:
        s = self.sock
        try:
            self.selector.unregister(s)
        except (KeyError, ValueError):
            pass
        s.close()
        self.sock, self.connecting = None, False
        self.backlog.clear()             # bytes for a peer that is gone

    def _end(self, out: list) -> None:
        """The current connection ended (read to its end, or replaced after being read to what it held): the
        partial frame it left goes out alone, then the end mark; the connection is closed."""
        now = time.time()
        out.extend((now, u, self.remote) for u in self.joiner.units([None]))
        out.append((now, None, self.remote))
        self._close_sock()
        self.remote = None
        self.ended += 1
        if self.mode == "tcp":
            self._retry_later()

    def _accept(self, out: list, limit: int) -> bool:
        """Take one waiting connection as the peer (the current one, already read to what it holds, ends first);
        True if one was taken. A failed accept is counted, and the listener rests for the back-off."""
        try:
            s, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as e:
            self.accept_errors += 1
            self.last_error = error_name(e)
            self.selector.unregister(self.listener)
            self.accept_at = time.time() + self.accept_backoff
            self.accept_backoff = min(2 * self.accept_backoff, ACCEPT_BACKOFF_MAX)
            return False
        self.accept_backoff = ACCEPT_BACKOFF_FIRST
        if self.sock is not None:
            # What came in since the last read (microseconds ago), then the end: a peer still writing past
            # ``limit`` reads has been replaced, and its later bytes are not read.
            self._read_current(out, limit)
            if self.sock is not None:
                self._end(out)
        self._established(s)
        return True

    def keep_up(self) -> None:
        """Watch the listener again once its back-off is over (tcpin), settle a connection attempt or start one
        that is due (tcp), write what the backlog holds. Cheap when there is nothing to do; ``Endpoint.wait`` calls
        it, and the proxy, which waits on the descriptor itself, once per pass."""
        if self.listener is not None:
            if self.accept_at and time.time() >= self.accept_at:
                self.accept_at = 0.0
                self.selector.register(self.listener, selectors.EVENT_READ)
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
                    self._close_sock()
                    self._refused()
        if self.backlog and self.up:
            self._flush()

    def wake_at(self) -> float | None:
        """When ``keep_up`` next has timed work (a connection attempt due, the listener's back-off over), if any."""
        if self.mode == "tcp":
            return self.retry_at if self.sock is None else None
        return self.accept_at or None

    # ---- reading ------------------------------------------------------------------------------------
    def read(self, limit: int = 64) -> list[tuple[float, bytes | None, tuple | None]]:
        """Units of up to ``limit`` reads of the current connection, each as (read time, unit, peer); a unit of
        None where a connection ended. A newer connection waiting is accepted only once the current one has been
        read to what the kernel holds (or to its end); if ``limit`` came first, at the next read."""
        out: list = []
        limit = min(limit, STREAM_READS)
        drained = self._read_current(out, limit)
        if drained and self.listener is not None and not self.accept_at and self._accept(out, limit):
            self._read_current(out, limit)
        return out

    def recv(self, limit: int = 64) -> list[bytes]:
        return [u for _, u, _ in self.read(limit) if u is not None]

    def _read_current(self, out: list, limit: int) -> bool:
        """Up to ``limit`` reads of the current connection into ``out``; True if it then held nothing more (or
        ended, or there is none), False if ``limit`` came first."""
        for _ in range(limit):
            if not self.up:
                return True
            try:
                data = self.sock.recv(STREAM_READ)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                data = b""           # reset by the peer: an end, as a close is
            if not data:
                self._end(out)
                return True
            self.bytes_read += len(data)
            now = time.time()
            out.extend((now, u, self.remote) for u in self.joiner.units((data,)))
        return False

    # ---- writing ------------------------------------------------------------------------------------
    def send(self, data, to=None) -> str | None:
        """Queue ``data`` whole for the peer and write what the kernel takes (``to`` is unused: a stream has one
        peer); None if done, else why not."""
        if not self.up:
            self.last_error = NOT_CONNECTED
            return NOT_CONNECTED
        backlog = self.backlog
        if backlog:
            if len(backlog) + len(data) > STREAM_BACKLOG:
                return self._send_failed("stream backlog full")
            backlog += data
            self._flush()
            return None
        try:
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as e:
            # The peer is gone: its connection's end is read (EOF or reset) where the next read notices it.
            return self._send_failed(error_name(e))
        if n < len(data):
            backlog += memoryview(data)[n:]
            self._watch(self.sock, selectors.EVENT_READ | selectors.EVENT_WRITE)
        return None

    def _send_failed(self, why: str) -> str:
        self.send_errors += 1
        self.last_error = why
        return why

    def _flush(self) -> None:
        try:
            n = self.sock.send(self.backlog)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            # The peer is gone (reset, broken pipe): the backlog is for nobody. Counted once, not at every pass;
            # the connection's end is read where the next read notices it.
            self.flush_errors += 1
            self.last_error = error_name(e)
            n = len(self.backlog)
        del self.backlog[:n]
        if not self.backlog:
            self._watch(self.sock, selectors.EVENT_READ)

    def close(self) -> None:
        for s in (self.sock, self.listener):
            if s is not None:
                s.close()
        self.sock = self.listener = None
        self.selector.close()


def open_transport(mode: str, host: str, port: int):
    """The transport of a parsed connection string's mode: ``udpin``/``udpout`` or ``tcpin``/``tcp``."""
    return (TcpTransport if mode.startswith("tcp") else UdpTransport)(mode, host, port)
