"""The ground station on a socket: pymavlink's MAVLink over UDP to the proxy's GCS side, running one
:class:`~.transfers.Transfer` at a time and sending a HEARTBEAT a second meanwhile, as a GCS does."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from emulator.radio import RADIO_SYSID

from ...mavlink.frames import mavlink2 as m
from ...station import GCS_COMPID, GCS_SYSID
from ..harness import udp_socket
from .transfers import Transfer
from .vehicle import VEHICLE

STOP = threading.Event()             # set on Ctrl-C: every GroundStation raises Interrupted at its next wait


class Interrupted(Exception):
    pass


class GroundStation:
    """pymavlink's MAVLink over a UDP socket to the proxy's GCS side: runs a Transfer to its end, a HEARTBEAT every
    second meanwhile, and counts every frame it sends and every vehicle frame it receives."""

    def __init__(self, dest: tuple[str, int], clock: Callable[[], float] = time.monotonic):
        self.sock = udp_socket(0.05)
        self.dest = dest
        self.clock = clock
        self.mav = m.MAVLink(None, GCS_SYSID, GCS_COMPID)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent = 0
        self.received = 0               # frames from the vehicle, every type
        self.radio_frames = 0           # RADIO_STATUS from the radios (RADIO_SYSID)
        self.next_beat = 0.0

    def send(self, msgs) -> None:
        for msg in msgs:
            data = bytes(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                self.sock.sendto(data, self.dest)
            except OSError:
                continue
            self.sent += 1

    def _beat(self, now: float) -> None:
        if now >= self.next_beat:
            self.next_beat = now + 1.0
            self.send([m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)])

    def receive(self, until: float) -> list:
        """The vehicle's messages in the next datagram to arrive before ``until`` (none: an empty list), so that
        each is handled as it arrives."""
        if STOP.is_set():
            raise Interrupted
        self.sock.settimeout(max(1e-4, until - self.clock()))
        try:
            data = self.sock.recvfrom(65535)[0]
        except (TimeoutError, OSError):
            return []
        return self._parse(data)

    def _parse(self, data: bytes) -> list:
        out = []
        for msg in self.parser.parse_buffer(bytearray(data)) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            if msg.get_srcSystem() == RADIO_SYSID:
                self.radio_frames += 1
            elif msg.get_srcSystem() == VEHICLE[0]:
                self.received += 1
                out.append(msg)
        return out

    def run(self, transfer: Transfer, cap: float) -> float:
        """Run ``transfer`` until it ends or ``cap`` seconds pass (then it is left unfinished); its seconds."""
        t0 = self.clock()
        self._beat(t0)
        self.send(transfer.start(t0))
        while not transfer.finished:
            now = self.clock()
            if now - t0 >= cap:
                break
            self._beat(now)
            self.send(transfer.poll(now))
            for msg in self.receive(min(transfer.deadline, t0 + cap, self.next_beat)):
                self.send(transfer.handle(msg, self.clock()))
        return self.clock() - t0

    def idle(self, seconds: float) -> None:
        """Keep the link as a GCS does (heartbeats), reading and counting what comes."""
        end = self.clock() + seconds
        while (now := self.clock()) < end:
            self._beat(now)
            self.receive(min(end, self.next_beat))

    def drain(self) -> None:
        """Read what is left in the socket (the proxy has stopped)."""
        self.sock.setblocking(False)
        while True:
            try:
                data = self.sock.recvfrom(65535)[0]
            except (BlockingIOError, OSError):
                break
            self._parse(data)

    def close(self) -> None:
        self.sock.close()

