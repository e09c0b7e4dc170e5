"""The proxy's two sides as pymavlink connection strings (``udpin:``, ``udpout:``, ``udp:``, ``tcp:``, ``tcpin:``).

pymavlink's ``mavutil.mavlink_connection`` opens every endpoint, so a side names its peer exactly as MAVProxy, QGC
or an autopilot's docs do. For UDP the hot path then uses the socket directly, with mavutil's address rules (a
``udpin`` side answers every client it has heard from; a ``udpout`` side sends to its fixed destination), because
mavutil's per-datagram ``write`` re-resolves and loops in Python. TCP sides go through mavutil's ``recv``/``write``,
which also accept and reconnect, and are read as a byte stream.
"""

from __future__ import annotations

import errno
import socket

SCHEMES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")
MAX_DATAGRAM = 65535
MAX_CLIENTS = 8      # a udpin side answers at most this many peers, the most recently heard: a flood from many
                     # source ports must not grow the list (and the fan-out of every send) without bound


class EndpointError(ValueError):
    """A connection string that cannot be opened; the message says why, on one line."""


def _check(device: str) -> None:
    if not device.startswith(SCHEMES):
        raise EndpointError(f"{device!r}: expected one of {', '.join(s + 'HOST:PORT' for s in SCHEMES)}")
    rest = device.split(":", 1)[1]
    host, sep, port = rest.rpartition(":")
    lowest = 0 if device.startswith(("udpin:", "udp:")) else 1      # udpin port 0: the OS picks one
    if not sep or not host or not port.isdigit() or not lowest <= int(port) < 65536:
        raise EndpointError(f"{device!r}: expected HOST:PORT with a port in {lowest}..65535")


class Endpoint:
    """One side of the proxy."""

    def __init__(self, device: str):
        _check(device)
        from pymavlink import mavutil

        self.device = device
        try:
            self.conn = mavutil.mavlink_connection(device, source_system=255, autoreconnect=True)
        except OSError as e:
            raise EndpointError(f"{device!r}: {e.strerror or e}") from None
        except Exception as e:  # mavutil raises plain exceptions for bad strings
            raise EndpointError(f"{device!r}: {e}") from None
        self.stream = device.startswith("tcp")
        self.server = device.startswith(("udpin:", "udp:"))
        self.sock: socket.socket | None = self.conn.port if not self.stream else None
        self.clients: list[tuple[str, int]] = []     # udpin: every peer heard from, in order
        self.dest = None if self.server or self.stream else self.conn.destination_addr
        self.connected = False
        if self.dest is not None:
            self.dest = (socket.gethostbyname(self.dest[0]), self.dest[1])
            if self.sock is not None:
                # Connected, the socket hears ICMP port-unreachable (ECONNREFUSED on the next send or receive):
                # how the proxy learns that the vehicle is gone. It also hears only that peer.
                try:
                    self.sock.connect(self.dest)
                    self.connected = True      # send() then skips sendto's address parsing and route lookup
                except OSError:
                    pass
        if self.sock is not None:
            # Room for bursts: the proxy drains the socket in batches between releases.
            for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                try:
                    self.sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 21)
                except OSError:
                    pass
        self.send_errors = 0
        self.refused = 0                 # ICMP port-unreachable reports (ECONNREFUSED) on send or receive
        self.last_error: str | None = None
        self.clients_evicted = 0

    def fileno(self) -> int:
        if self.sock is not None:
            return self.sock.fileno()
        return self.conn.fd if getattr(self.conn, "fd", None) is not None else self.conn.port.fileno()

    @property
    def local_address(self):
        return self.sock.getsockname() if self.sock is not None else None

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
        for _ in range(limit):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno == errno.ECONNREFUSED:   # ICMP from a peer not (or no longer) listening
                    self.refused += 1
                    continue
                break
            if self.server and (not self.clients or addr != self.clients[-1]):
                if addr in self.clients:
                    self.clients.remove(addr)          # most recently heard last
                self.clients.append(addr)
                if len(self.clients) > MAX_CLIENTS:
                    del self.clients[0]
                    self.clients_evicted += 1
            out.append(data)
        return out

    def send(self, data: bytes) -> bool:
        """Send one datagram (or stream write); False when it could not go (counted in ``send_errors``)."""
        try:
            if self.connected:
                self.sock.send(data)
            elif self.sock is None:
                self.conn.write(data)
            elif self.dest is not None:
                self.sock.sendto(data, self.dest)
            elif self.clients:
                for addr in self.clients:
                    self.sock.sendto(data, addr)
            else:
                self.last_error = "no peer yet"
                return False       # a udpin side has heard from no one yet: nowhere to send
            return True
        except OSError as e:
            self.send_errors += 1
            self.last_error = errno.errorcode.get(e.errno, str(e)) if e.errno else str(e)
            if e.errno == errno.ECONNREFUSED:
                self.refused += 1
            return False

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass
