"""GCS operations through the radio: parameter download, mission upload/download, command round trips, per link.

Each link (a radio preset, or SiK with the A2G channel on its air packets at p_0 and near the disk's edge) gets a
fresh ``gsrc-mav vehicle`` (posing as ArduPilot, 1059 parameters streamed at 200/s) and a ``gsrc-mav proxy`` with
that radio in front of it, the ``realistic`` scenario at time_scale 1: a GCS scenario, not the paper's C&C (no
setpoint is sent, so Alg. 3 carries nothing and the proxy only forwards, every frame through the radio). A ground
station in this process (pymavlink's MAVLink over a UDP socket, sending a HEARTBEAT a second as a GCS does) runs
each operation with the timeouts and retries of a real one, a *profile*:

- ``qgc`` (QGroundControl): parameters 5 s x 4 retries for the list, then the missing indices re-requested 10 at a
  time after 3 s without a PARAM_VALUE, at most 5 times each (``ParameterManager``; the next 10 as soon as a batch
  is answered is ours); missions 1.5 s per step, 5 retries (``PlanManager``): a download re-requests the item (or
  the list), an upload resends only the count -- once items flow the vehicle drives the upload, and a timeout is
  QGC's "Vehicle did not request all items" (our reading of ``PlanManager::_ackTimeout``); commands 3 tries, 3 s
  each (``Vehicle``).
- ``mavsdk`` (MAVSDK): 0.5 s everywhere (``DEFAULT_TIMEOUT_S``); parameters: the list asked 1 + 3 times, then the
  missing indices one at a time, 3 re-requests each (one at a time is ours); missions 5 retries per step, an upload
  resending its last message (the count or the item); commands 1 + 3 tries.

With ``--peers pymavlink,mavsdk``, MAVSDK itself too (``mavsdk-lib``: its Param and MissionRaw plugins, with its
own timeouts and retries, in a process of its own on the same port).

A transfer *fails* when its profile gives up (a step out of retries, or the vehicle's MISSION_ACK with an error: an
item sent again and received twice is ArduPilot's INVALID_SEQUENCE, which ends the transfer for both), and is
*capped* when it outlives ``--max-op-s`` (the bench's bound, not the peer's). The profiles are pure state machines
(``start``/``handle``/``poll`` on a ``now`` passed in), so their give-up logic is tested on an injected clock.

Beside each time, a lower bound from bytes and air rate (:func:`lower_bound`): the operation's frames in each
direction (the bytes of every PARAM_VALUE of the list; a mission's count, items, requests and ack), each direction
divided by its one-way rate (:func:`one_way_rate`: min(serial baud / 10, air); SiK's air: the bytes one TDM window
carries over a round with the other side idle, window + silence + the other's empty packet + silence; a full-duplex
radio: air rate / 8). The two directions add (a lock-step exchange never carries both at once). 0 for ``clean``.

After the operations the proxy is stopped, and its ``radio`` accounts must add up per direction (offered =
delivered + dropped_full + dropped_out + lost + pending), the frames this GCS sent must be the GCS side's offered,
and the frames it received from the vehicle the vehicle side's delivered.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..mavlink.frames import mavlink2 as m
from .harness import bound_port, free_port, processes, read_json, start_proxy, start_vehicle, udp_socket

VEHICLE = (1, 1)                     # the stub's system and component
GCS_ID = (255, 190)
RADIO_SYSID = 51                     # SiK's RADIO_STATUS source ('3'): the radio's own frames, not the vehicle's
HOME = (47.397742, 8.545594, 488.0)  # the stub's default home (PX4 SITL's)
P0 = (80.0, 80.0, 20.0)              # the paper's p_0
EDGE = (480.0, 0.0, 20.0)            # near the disk's edge (R = 500 m)
N_PARAMS = 1059                      # the stub's list posing as ArduPilot (vehicle_sim/params.py)
UPLOAD_ABORT_S = 8.0                 # ArduPilot's MissionItemProtocol: an upload without an item this long ends
COMMAND = m.MAV_CMD_DO_SET_MODE      # the round trip timed: GUIDED again (accepted, changes nothing while disarmed)

# The links measured side by side: name -> scenario overrides (the realistic scenario, both processes).
CHANNEL_ON_AIR = ("radio.gcs.channel=true", "radio.vehicle.channel=true")
LINKS: dict[str, tuple[str, ...]] = {
    "clean": (),
    "sik": ("radio.preset=sik",),
    "sik-lossy": ("radio.preset=sik-lossy",),
    "elrs": ("radio.preset=elrs",),
    "sik-a2g-p0": ("radio.preset=sik", *CHANNEL_ON_AIR, f"trajectory.p0=[{P0[0]:g}, {P0[1]:g}, {P0[2]:g}]"),
    "sik-a2g-edge": ("radio.preset=sik", *CHANNEL_ON_AIR,
                     f"trajectory.p0=[{EDGE[0]:g}, {EDGE[1]:g}, {EDGE[2]:g}]"),
}
OPS = ("params", "mission50", "mission200", "commands")


# ---- the profiles ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Profile:
    """A ground station's timeouts (seconds) and retry counts (sends after the first)."""

    name: str
    list_timeout: float          # PARAM_REQUEST_LIST unanswered: asked again
    list_retries: int
    read_timeout: float          # no PARAM_VALUE for this long once values flow: the missing ones re-requested
    read_batch: int              # indices per re-request round
    read_retries: int            # re-requests of one index before giving up
    mission_timeout: float       # one step of a mission transfer
    mission_retries: int
    upload_resends_item: bool    # an upload's timeout resends the last item (MAVSDK) or gives up (QGC)
    command_timeout: float
    command_retries: int


PROFILES = {
    "qgc": Profile("qgc", 5.0, 4, 3.0, 10, 5, 1.5, 5, False, 3.0, 2),
    "mavsdk": Profile("mavsdk", 0.5, 3, 0.5, 1, 3, 0.5, 5, True, 0.5, 3),
}


class Transfer:
    """One operation as a state machine on an injected clock: ``start(now)``, ``handle(msg, now)`` and
    ``poll(now)`` return the messages to send; ``deadline`` is when ``poll`` next has something to do. It ends
    ``done`` or ``failed`` (why); ``retries`` counts the messages sent again."""

    def __init__(self, profile: Profile):
        self.p = profile
        self.done = False
        self.failed: str | None = None
        self.retries = 0
        self.deadline = math.inf

    @property
    def finished(self) -> bool:
        return self.done or self.failed is not None

    def fail(self, why: str) -> list:
        self.failed = why
        self.deadline = math.inf
        return []

    def finish(self) -> None:
        self.done = True
        self.deadline = math.inf


class ParamDownload(Transfer):
    """PARAM_REQUEST_LIST, the stream of PARAM_VALUE, then PARAM_REQUEST_READ of the indices missed."""

    def __init__(self, profile: Profile):
        super().__init__(profile)
        self.values: dict[int, float] = {}
        self.count: int | None = None
        self.tries_list = 0
        self.asked: dict[int, int] = {}       # index -> re-requests so far
        self.in_flight: set[int] = set()      # re-requested, not yet answered

    def _list(self, now: float) -> list:
        self.tries_list += 1
        self.deadline = now + self.p.list_timeout
        return [m.MAVLink_param_request_list_message(*VEHICLE)]

    def start(self, now: float) -> list:
        return self._list(now)

    def handle(self, msg, now: float) -> list:
        if self.finished or msg.get_type() != "PARAM_VALUE" or msg.param_index >= 65535:
            return []
        self.count = msg.param_count
        self.values[msg.param_index] = msg.param_value
        self.deadline = now + self.p.read_timeout       # QGC restarts its waiting timer on every value
        if len(self.values) >= self.count:
            self.finish()
            return []
        self.in_flight.discard(msg.param_index)
        if self.asked and not self.in_flight:
            return self._reread(now)                    # the batch answered: the next one at once (ours)
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        if self.count is None:
            if self.tries_list > self.p.list_retries:
                return self.fail(f"no PARAM_VALUE after {self.tries_list} PARAM_REQUEST_LIST")
            self.retries += 1
            return self._list(now)
        return self._reread(now)

    def _reread(self, now: float) -> list:
        """PARAM_REQUEST_READ of the first ``read_batch`` indices still missing; give up on one asked too often."""
        missing = [k for k in range(self.count) if k not in self.values][:self.p.read_batch]
        for k in missing:
            if self.asked.get(k, 0) >= self.p.read_retries:
                return self.fail(f"index {k} missing after {self.asked[k]} re-requests")
        out = []
        for k in missing:
            self.asked[k] = self.asked.get(k, 0) + 1
            self.retries += 1
            out.append(m.MAVLink_param_request_read_message(*VEHICLE, b"", k))
        self.in_flight = set(missing)
        self.deadline = now + self.p.read_timeout
        return out


def mission_items(n: int, home=HOME) -> list:
    """n MISSION_ITEM_INT: item 0 the home (ArduPilot's seq 0; current, as QGC and MAVSDK want one item to be), then
    waypoints 20 m up, 1e-5 degrees apart."""
    lat, lon, alt = (int(round(home[0] * 1e7)), int(round(home[1] * 1e7)), home[2])
    items = [m.MAVLink_mission_item_int_message(*VEHICLE, 0, m.MAV_FRAME_GLOBAL_INT, m.MAV_CMD_NAV_WAYPOINT, 1, 1,
                                                0, 0, 0, 0, lat, lon, alt, m.MAV_MISSION_TYPE_MISSION)]
    for k in range(1, n):
        items.append(m.MAVLink_mission_item_int_message(
            *VEHICLE, k, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 2.0, 0, 0,
            lat + 100 * (k % 50), lon + 100 * (k // 50), 20.0, m.MAV_MISSION_TYPE_MISSION))
    return items


def item_key(msg) -> tuple:
    return (msg.seq, msg.frame, msg.command, msg.x, msg.y, msg.z)


class MissionStep(Transfer):
    """A mission transfer's timer: each step waits ``mission_timeout``; a step out of retries gives up."""

    def __init__(self, profile: Profile):
        super().__init__(profile)
        self.step_retries = 0
        self.last: list = []                # what a retry sends again

    def _wait(self, now: float, out: list) -> list:
        self.deadline = now + self.p.mission_timeout
        self.last = out
        return out

    def _progress(self, now: float, out: list) -> list:
        self.step_retries = 0
        return self._wait(now, out)

    def _retry(self, now: float, what: str) -> list:
        if self.step_retries >= self.p.mission_retries:
            return self.fail(f"{what}: no answer after {self.step_retries} retries")
        self.step_retries += 1
        self.retries += 1
        return self._wait(now, self.last)


class MissionUpload(MissionStep):
    """MISSION_COUNT, then each MISSION_ITEM_INT the vehicle requests, until its MISSION_ACK ACCEPTED."""

    def __init__(self, profile: Profile, items: list):
        super().__init__(profile)
        self.items = items
        self.next_seq = -1                  # the highest item requested so far

    def start(self, now: float) -> list:
        return self._wait(now, [m.MAVLink_mission_count_message(*VEHICLE, len(self.items),
                                                                m.MAV_MISSION_TYPE_MISSION)])

    def handle(self, msg, now: float) -> list:
        kind = msg.get_type()
        if self.finished or getattr(msg, "mission_type", 0) != m.MAV_MISSION_TYPE_MISSION:
            return []
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(self.items):
                return []
            out = [self.items[msg.seq]]
            if msg.seq > self.next_seq:
                self.next_seq = msg.seq
                return self._progress(now, out)
            self.last = out                 # a re-request: answered, the step's timer runs on
            return out
        if kind == "MISSION_ACK":
            if msg.type == m.MAV_MISSION_ACCEPTED and self.next_seq == len(self.items) - 1:
                self.finish()
                return []
            return self.fail(f"MISSION_ACK {msg.type} at item {self.next_seq}")
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        if self.next_seq >= 0 and not self.p.upload_resends_item:
            if self.next_seq == len(self.items) - 1:
                return self.fail("no MISSION_ACK after the last item")
            return self.fail(f"vehicle did not request all items (stopped after item {self.next_seq})")
        return self._retry(now, "MISSION_COUNT" if self.next_seq < 0 else f"item {self.next_seq}")


class MissionDownload(MissionStep):
    """MISSION_REQUEST_LIST, MISSION_COUNT, then MISSION_REQUEST_INT k for each item, then MISSION_ACK."""

    def __init__(self, profile: Profile, expect: list | None = None):
        super().__init__(profile)
        self.count: int | None = None
        self.items: list = []
        self.expect = expect

    def start(self, now: float) -> list:
        return self._wait(now, [m.MAVLink_mission_request_list_message(*VEHICLE, m.MAV_MISSION_TYPE_MISSION)])

    def _request(self, now: float) -> list:
        k = len(self.items)
        if k == self.count:
            self.finish()
            if self.expect is not None and [item_key(a) for a in self.items] != [item_key(b) for b in self.expect]:
                self.done, self.failed = False, "downloaded items differ from those uploaded"
            return [m.MAVLink_mission_ack_message(*VEHICLE, m.MAV_MISSION_ACCEPTED, m.MAV_MISSION_TYPE_MISSION)]
        return self._progress(now, [m.MAVLink_mission_request_int_message(*VEHICLE, k,
                                                                          m.MAV_MISSION_TYPE_MISSION)])

    def handle(self, msg, now: float) -> list:
        kind = msg.get_type()
        if self.finished or getattr(msg, "mission_type", 0) != m.MAV_MISSION_TYPE_MISSION:
            return []
        if kind == "MISSION_COUNT" and self.count is None:
            self.count = msg.count
            return self._request(now)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None and msg.seq == len(self.items):
            self.items.append(msg)
            return self._request(now)
        if kind == "MISSION_ACK" and msg.type != m.MAV_MISSION_ACCEPTED:
            return self.fail(f"MISSION_ACK {msg.type}")
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        return self._retry(now, "MISSION_REQUEST_LIST" if self.count is None else f"item {len(self.items)}")


class CommandRoundTrip(Transfer):
    """COMMAND_LONG until its COMMAND_ACK, sent again (confirmation + 1) after each timeout."""

    def __init__(self, profile: Profile, command: int = COMMAND, params=(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)):
        super().__init__(profile)
        self.command, self.params = command, tuple(params) + (0.0,) * (7 - len(params))
        self.t0: float | None = None
        self.rtt: float | None = None
        self.result: int | None = None

    def _send(self, now: float) -> list:
        self.deadline = now + self.p.command_timeout
        return [m.MAVLink_command_long_message(*VEHICLE, self.command, self.retries, *self.params)]

    def start(self, now: float) -> list:
        self.t0 = now
        return self._send(now)

    def handle(self, msg, now: float) -> list:
        if not self.finished and msg.get_type() == "COMMAND_ACK" and msg.command == self.command:
            self.rtt, self.result = now - self.t0, msg.result
            self.finish()
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        if self.retries >= self.p.command_retries:
            return self.fail(f"no COMMAND_ACK after {self.retries + 1} tries")
        self.retries += 1
        return self._send(now)


# ---- the lower bound ------------------------------------------------------------------------------------------
def frame_bytes(msg) -> int:
    """Wire bytes of one MAVLink 2 frame of ``msg`` (unsigned; trailing zero bytes of its payload truncated)."""
    return len(msg.pack(m.MAVLink(None, *GCS_ID)))


def one_way_rate(radio) -> float | None:
    """Bytes per second one direction of ``radio`` carries at best (None: no radio, no limit): the serial line's
    baud / 10 (8N1) and the air's, whichever is less. SiK's TDM air: the data bytes of one transmit window (whole
    packets of up to packet - 2 bytes, the last cut to fit) over a round with the other side idle (window + silence
    + its empty packet + silence); a radio without TDM: air rate / 8."""
    if not radio.enabled:
        return None
    from ..model.radio.timing import sik_tdm

    serial = radio.serial_baud / 10.0 if radio.serial_baud else math.inf
    if radio.tdm:
        tdm = sik_tdm(radio.air_rate_bps, radio.packet_bytes, radio.max_window_s)
        air, payload = tdm.air, radio.packet_bytes - tdm.air.trailer_bytes
        left, window_bytes = tdm.window, 0
        while (n := min(payload, air.fits(left))) > 0:
            window_bytes += n
            left -= air.airtime(n)
        rate = window_bytes / (tdm.window + tdm.silence + tdm.yield_time + tdm.silence)
    else:
        rate = radio.air_rate_bps / 8.0
    return min(serial, rate)


def op_bytes(op: str, items: list | None = None) -> tuple[int, int]:
    """(bytes GCS -> vehicle, bytes vehicle -> GCS) that ``op`` needs at the least, each frame once."""
    t = m.MAV_MISSION_TYPE_MISSION
    if op == "params":
        from vehicle_sim.params import Params, default_params

        values = Params(default_params("ardupilot", 1, 0.0, 10.0))
        down = sum(frame_bytes(values.value_message(k)) for k in range(len(values.names)))
        return frame_bytes(m.MAVLink_param_request_list_message(*VEHICLE)), down
    if op == "command":
        return (frame_bytes(m.MAVLink_command_long_message(*VEHICLE, COMMAND, 0, 1, 4, 0, 0, 0, 0, 0)),
                frame_bytes(m.MAVLink_command_ack_message(COMMAND, 0)))
    n = len(items)
    item_b = sum(frame_bytes(i) for i in items)
    requests = sum(frame_bytes(m.MAVLink_mission_request_int_message(*VEHICLE, k, t)) for k in range(n))
    count = frame_bytes(m.MAVLink_mission_count_message(*VEHICLE, n, t))
    ack = frame_bytes(m.MAVLink_mission_ack_message(*VEHICLE, 0, t))
    if op == "upload":
        return count + item_b, requests + ack
    if op == "download":
        return frame_bytes(m.MAVLink_mission_request_list_message(*VEHICLE, t)) + requests + ack, count + item_b
    raise ValueError(op)


def lower_bound(up_bytes: int, down_bytes: int, rate: float | None) -> float:
    """Seconds at the least: up / rate + down / rate (the same radio both ways); 0 without a radio."""
    return 0.0 if rate is None else (up_bytes + down_bytes) / rate


# ---- the ground station on a socket ----------------------------------------------------------------------------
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
        self.mav = m.MAVLink(None, *GCS_ID)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent = 0
        self.received = 0               # frames from the vehicle (system 1), every type
        self.radio_frames = 0           # RADIO_STATUS from the radios (system 51)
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


# ---- MAVSDK itself --------------------------------------------------------------------------------------------
# MAVSDK's own Param.get_all_params and MissionRaw.upload_mission / download_mission, in a process of their own
# (MAVSDK's C++ threads stay out of this one), with MAVSDK's own timeouts and retries: the ``mavsdk-lib`` column.
MAVSDK_WORKER = r"""
import json, sys, time
from mavsdk import ComponentType, Configuration, Mavsdk
url, op, n, items = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
rows = []
def row(name, t0, ok, why=None):
    rows.append({"op": name, "outcome": "done" if ok else "gave_up", "seconds": time.monotonic() - t0,
                 "retries": None, **({"why": why} if why else {})})
sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
try:
    sdk.add_any_connection(url)
    system = sdk.first_autopilot(15.0)
    if system is None:
        raise RuntimeError("MAVSDK heard no autopilot in 15 s")
    if op == "params":
        from mavsdk.plugins.param import Param
        t0 = time.monotonic()
        try:
            p = Param(system).get_all_params()
            got = len(p.int_params) + len(p.float_params) + len(p.custom_params)
            row("params", t0, got >= n, None if got >= n else f"{got}/{n} values")
        except Exception as e:
            row("params", t0, False, f"{type(e).__name__}: {str(e).split(';')[0]}")
    else:
        from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
        mission = MissionRaw(system)
        t0 = time.monotonic()
        try:
            mission.upload_mission([MissionItem(*i) for i in items])
            row(op + " up", t0, True)
        except Exception as e:
            row(op + " up", t0, False, f"{type(e).__name__}: {str(e).split(';')[0]}")
        t0 = time.monotonic()
        try:
            back = mission.download_mission()
            same = [(b.seq, b.frame, b.command, b.x, b.y) for b in back] == [tuple(i[:3]) + tuple(i[9:11])
                                                                           for i in items]
            row(op + " down", t0, same, None if same else f"{len(back)} items, not those uploaded")
        except Exception as e:
            row(op + " down", t0, False, f"{type(e).__name__}: {str(e).split(';')[0]}")
except Exception as e:
    rows.append({"op": op, "outcome": "gave_up", "seconds": 0.0, "retries": None,
                 "why": f"{type(e).__name__}: {str(e).split(';')[0]}"})
finally:
    sdk.destroy()
print(json.dumps(rows))
"""
MAVSDK_LIB = "mavsdk-lib"


def run_mavsdk(gcs: GroundStation, op: str, max_op_s: float) -> list[dict]:
    """One operation by MAVSDK itself on the proxy's GCS port, beside this GCS (which keeps reading: the proxy's
    GCS side sends to every peer it heard). Killed, and ``capped``, past ``max_op_s`` + 15 s (its start, its
    connection)."""
    import subprocess
    import sys

    items = [] if op == "params" else [
        [i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1, i.param2, i.param3, i.param4, i.x, i.y,
         i.z, i.mission_type] for i in mission_items(int(op[len("mission"):]))]
    url = f"udpout://{gcs.dest[0]}:{gcs.dest[1]}"
    proc = subprocess.Popen([sys.executable, "-c", MAVSDK_WORKER, url, op, str(N_PARAMS), json.dumps(items)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    t0 = gcs.clock()
    try:
        while proc.poll() is None and gcs.clock() - t0 < max_op_s + 15.0:
            gcs.idle(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
            rows = [{"op": op, "outcome": "capped", "seconds": gcs.clock() - t0, "retries": None,
                     "why": f"capped at {max_op_s + 15.0:.0f} s"}]
        else:
            out = proc.stdout.read().strip().splitlines()
            rows = json.loads(out[-1]) if out else [{"op": op, "outcome": "gave_up", "seconds": 0.0,
                                                     "retries": None, "why": f"MAVSDK exited {proc.returncode}"}]
        proc.stdout.close()
    return rows


# ---- one link -------------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    outcome: str                         # done, gave_up, capped; short: a download after a failed upload
    seconds: float
    retries: int
    why: str | None = None
    rtt: float | None = None

    def as_dict(self) -> dict:
        return {k: v for k, v in vars(self).items() if v is not None}


@dataclass
class LinkSpec:
    name: str
    overrides: tuple[str, ...]
    radio: object = field(default=None)


def link_spec(name: str, extra: tuple[str, ...] = ()) -> LinkSpec:
    from ..model.scenario import load_scenario

    overrides = LINKS[name] + tuple(extra)
    return LinkSpec(name, overrides, load_scenario("realistic", list(overrides)).radio)


def _outcome(tr: Transfer, seconds: float) -> Outcome:
    kind = "done" if tr.done else "gave_up" if tr.failed is not None else "capped"
    return Outcome(kind, seconds, tr.retries, tr.failed if kind == "gave_up" else None if tr.done else
                   f"capped at {seconds:.0f} s", getattr(tr, "rtt", None))


def run_link(spec: LinkSpec, out: Path, ops=OPS, profiles=tuple(PROFILES), trials: int = 3, commands: int = 20,
             max_op_s: float = 60.0, seed: int = 1, param_rate: float = 200.0, progress=None) -> dict:
    """Every operation of ``ops``, ``trials`` times per profile, through one fresh vehicle and proxy; the outcomes,
    the radio's accounts and whether they add up."""
    rate = one_way_rate(spec.radio)
    # between operations, long enough for a full air queue to empty: what is left of one is not the next one's
    drain_s = 0.5 if rate is None else 0.5 + max(spec.radio.gcs.buffer_bytes, spec.radio.vehicle.buffer_bytes) / rate
    stream_s = 1.1 * N_PARAMS / param_rate            # the stub's PARAM_VALUE stream, start to end
    sets = [x for o in spec.overrides for x in ("--set", o)]
    common = ("--scenario", "realistic", *sets)
    results: dict[str, dict] = {}
    with processes() as procs:
        vport = free_port()
        veh = start_vehicle(out, vport, *common, "--autopilot", "ardupilot", "--failsafe-timeout", "0",
                            "--param-rate", f"{param_rate:g}")
        procs.append(veh)
        proxy = start_proxy(out, "udpin:127.0.0.1:0", f"udpout:127.0.0.1:{vport}", *common, "--seed", str(seed))
        procs.append(proxy)
        gcs = GroundStation(("127.0.0.1", bound_port(proxy)))
        try:
            gcs.idle(1.5)                       # the proxy learns this GCS; the first telemetry comes through
            for op in ops:
                for name in profiles:
                    if name == MAVSDK_LIB and op == "commands":
                        continue             # MAVSDK's Action has no plain COMMAND_LONG to time; pymavlink's is
                    rows = []
                    for trial in range(trials):
                        if progress is not None:
                            progress(spec.name, op, name, trial)
                        if name == MAVSDK_LIB:
                            got = run_mavsdk(gcs, op, max_op_s)
                            rows.extend(got)
                            ended_early = op == "params" and got[0]["outcome"] != "done"
                            failed_upload = op != "params" and got[0]["outcome"] != "done"
                            gcs.idle(drain_s + (stream_s if ended_early else 0.0)
                                     + (UPLOAD_ABORT_S if failed_upload else 0.0))   # as after _run_op's
                        else:
                            rows.extend(_run_op(gcs, op, PROFILES[name], commands, max_op_s, drain_s, stream_s))
                    results.setdefault(op, {})[name] = rows
            gcs.idle(drain_s)
            proxy.stop(signal.SIGTERM)
            gcs.drain()
            veh.stop(signal.SIGTERM)
        finally:
            gcs.close()
    px = read_json(out / "proxy.json") or {}
    radio = px.get("radio")
    if spec.radio.enabled and not radio:
        raise RuntimeError(f"{spec.name}: the proxy left no radio accounts ({out / 'proxy.stderr'})")
    return {"overrides": list(spec.overrides), "one_way_rate_Bps": rate, "ops": results,
            "bounds_s": bounds(rate, ops), "radio": radio, "gcs_sent": gcs.sent, "gcs_received": gcs.received,
            "radio_status_received": gcs.radio_frames,
            **accounts_check(radio, gcs.sent, gcs.received, other_peer=MAVSDK_LIB in profiles)}


def _run_op(gcs: GroundStation, op: str, prof: Profile, commands: int, max_op_s: float, drain_s: float,
            stream_s: float) -> list:
    """One trial of ``op``: its outcome rows (a mission: upload then download; commands: one row each)."""
    if op == "params":
        t0 = gcs.clock()
        tr = ParamDownload(prof)
        row = _outcome(tr, gcs.run(tr, max_op_s))
        if not tr.done:
            row.why = f"{row.why}, {len(tr.values)}/{tr.count} values"
        # the stub's stream runs on (5.3 s at 200/s) after a transfer that ended early: let it end, then the queues
        gcs.idle(max(0.0, t0 + stream_s - gcs.clock()) + drain_s)
        return [{"op": "params", **row.as_dict()}]
    if op.startswith("mission"):
        items = mission_items(int(op[len("mission"):]))
        up = MissionUpload(prof, items)
        r_up = _outcome(up, gcs.run(up, max_op_s))
        if not up.done:
            # The bench's own clean-up, not the profile's: the vehicle's upload may still run and would refuse the
            # download (DENIED). This GCS's MISSION_ACK cancels it if it gets through; ArduPilot's own abort, 8 s
            # after the last item it got, ends it in any case (a lossy radio can lose the cancel).
            gcs.send([m.MAVLink_mission_ack_message(*VEHICLE, m.MAV_MISSION_OPERATION_CANCELLED,
                                                    m.MAV_MISSION_TYPE_MISSION)])
            gcs.idle(UPLOAD_ABORT_S)
        gcs.idle(drain_s)
        down = MissionDownload(prof, items if up.done else None)
        r_down = _outcome(down, gcs.run(down, max_op_s))
        if down.done and not up.done:
            # after a failed upload the vehicle holds what it got of it (ArduPilot writes items as they come): the
            # download of that is no download of the N-item mission
            r_down.outcome, r_down.why = "short", f"{len(down.items)} of {len(items)} items: the upload failed"
        gcs.idle(drain_s)
        return [{"op": f"{op} up", **r_up.as_dict()}, {"op": f"{op} down", **r_down.as_dict()}]
    if op == "commands":
        rows = []
        for _ in range(commands):
            tr = CommandRoundTrip(prof)
            rows.append({"op": "command", **_outcome(tr, gcs.run(tr, max_op_s)).as_dict()})
            gcs.idle(0.1)
        return rows
    raise ValueError(op)


def bounds(rate: float | None, ops) -> dict[str, float]:
    out = {}
    for op in ops:
        if op == "params":
            out["params"] = lower_bound(*op_bytes("params"), rate)
        elif op.startswith("mission"):
            items = mission_items(int(op[len("mission"):]))
            out[f"{op} up"] = lower_bound(*op_bytes("upload", items=items), rate)
            out[f"{op} down"] = lower_bound(*op_bytes("download", items=items), rate)
        elif op == "commands":
            out["command"] = lower_bound(*op_bytes("command"), rate)
    return out


def accounts_check(radio: dict | None, sent: int, received: int, other_peer: bool = False) -> dict:
    """Whether the radio's accounts add up per direction, and agree with what this GCS sent and received (with
    another peer on the GCS side too, its frames are in the GCS side's offered: at least this GCS's, then)."""
    if not radio:
        return {"accounts_add_up": None, "gcs_counts_agree": None}
    add_up = all(a["offered"] == a["delivered"] + a["dropped_full"] + a["dropped_out"] + sum(a["lost"].values())
                 + a["pending"] for a in (radio["gcs"], radio["vehicle"]))
    offered = radio["gcs"]["offered"] + radio["gcs"]["malformed"]
    agree = (offered >= sent if other_peer else offered == sent) and radio["vehicle"]["delivered"] == received
    return {"accounts_add_up": add_up, "gcs_counts_agree": agree}


# ---- the command line -----------------------------------------------------------------------------------------
def _names(choices) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in names if x not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(choices)}, got {text!r}")
        return names
    return parse


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--presets", type=_names(tuple(LINKS)), default=tuple(LINKS), metavar="NAME[,NAME...]",
                   help=f"links, side by side: {', '.join(LINKS)} (sik-a2g-*: SiK with the A2G channel on its air "
                        "packets, the UAV at p_0 = (80, 80, 20) m or at (480, 0, 20) m; default all)")
    p.add_argument("--ops", type=_names(OPS), default=None, metavar="OP[,OP...]",
                   help=f"operations: {', '.join(OPS)} (missionN: an N-item upload, then its download; default all, "
                        "--quick: params,mission50,commands)")
    p.add_argument("--profiles", type=_names(tuple(PROFILES)), default=tuple(PROFILES), metavar="NAME[,NAME...]",
                   help="the ground stations' timeouts and retries: qgc, mavsdk (default both)")
    p.add_argument("--peers", type=_names(("pymavlink", "mavsdk")), default=("pymavlink",),
                   metavar="pymavlink[,mavsdk]",
                   help="pymavlink: the profiles (QGC's and MAVSDK's timeouts and retries); mavsdk: MAVSDK itself "
                        "too (Param.get_all_params, MissionRaw upload and download; the mavsdk-lib column; needs "
                        "the mavsdk package)")
    p.add_argument("--trials", type=int, default=None, help="trials per operation and profile (default 3; --quick 1)")
    p.add_argument("--commands", type=int, default=None, help="command round trips per trial (default 20; --quick 5)")
    p.add_argument("--max-op-s", type=float, default=60.0,
                   help="the bench's bound on one operation, wall s: past it the operation is 'capped' (default 60)")
    p.add_argument("--quick", action="store_true", help="one trial, 50 items only, 5 commands (for CI)")
    p.add_argument("--param-rate", type=float, default=200.0, metavar="N",
                   help="the vehicle's PARAM_VALUE stream, per s (default 200, the stub's; ArduPilot's own budget, "
                        "30 %% of a 57 600 baud link, is ~47)")
    p.add_argument("--jobs", type=int, default=1,
                   help="links measured at once, each with its own vehicle and proxy (default 1)")
    p.add_argument("--seed", type=int, default=1, help="the proxy's seed (the radio's draws)")
    p.add_argument("--out", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from ..cli.commands.common import print_json
    from ..cli.main import CliError

    trials = args.trials if args.trials is not None else (1 if args.quick else 3)
    commands = args.commands if args.commands is not None else (5 if args.quick else 20)
    ops = args.ops or (("params", "mission50", "commands") if args.quick else OPS)
    if not 1 <= trials <= 100 or not 1 <= commands <= 1000 or not 0 < args.max_op_s <= 3600 \
            or not 1 <= args.param_rate <= 10_000 or not 1 <= args.jobs <= 8:
        raise CliError("--trials in [1, 100], --commands in [1, 1000], --max-op-s in (0, 3600], --param-rate in "
                       "[1, 10000], --jobs in [1, 8]")
    specs = [link_spec(name) for name in args.presets]
    profiles = tuple(args.profiles) if "pymavlink" in args.peers else ()
    if "mavsdk" in args.peers:
        import importlib.util

        if importlib.util.find_spec("mavsdk") is None:
            raise CliError("--peers mavsdk needs the mavsdk package (pip install mavsdk)")
        profiles += (MAVSDK_LIB,)
    args.profiles = profiles
    err = Console(stderr=True)

    def progress(link, op, profile, trial):
        err.print(f"bench gcs: {link} {op} {profile} trial {trial + 1}/{trials}", highlight=False)

    doc = {"scenario": "realistic", "autopilot": "ardupilot", "peers": list(args.peers), "trials": trials,
           "commands": commands, "max_op_s": args.max_op_s, "seed": args.seed, "param_rate": args.param_rate,
           "jobs": args.jobs,
           "profiles": {k: vars(PROFILES[k]) if k in PROFILES else "MAVSDK's own" for k in args.profiles},
           "links": {}}
    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, interrupt)      # a SIGTERM (timeout, kill) stops it as Ctrl-C does
    try:
        _run_links(args, specs, ops, trials, commands, progress, doc)
    except KeyboardInterrupt:        # every process was stopped on the way out (harness.processes)
        err.print("bench gcs: interrupted; every process it started is stopped", highlight=False)
        return 130
    finally:
        signal.signal(signal.SIGTERM, before)
    ok = all(r["accounts_add_up"] is not False and r["gcs_counts_agree"] is not False for r in doc["links"].values())
    if args.json:
        print_json(doc)
    else:
        for line in table(doc):
            print(line)
    return 0 if ok else 1


def _run_links(args, specs, ops, trials, commands, progress, doc) -> None:
    """Each link in a thread of its own, ``--jobs`` at once (their processes and ports are their own; the threads
    wait on sockets). Ctrl-C stops them all: each unwinds at its next socket wait and stops its processes."""
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    with tempfile.TemporaryDirectory(prefix="gsrc-gcs-") as tmp:
        root = Path(args.out) if args.out else Path(tmp)

        def one(spec: LinkSpec) -> dict:
            d = root / spec.name
            d.mkdir(parents=True, exist_ok=True)
            r = run_link(spec, d, ops, args.profiles, trials, commands, args.max_op_s, args.seed, args.param_rate,
                         progress)
            if args.out:        # each link's result as it comes: a long run stopped early keeps what it measured
                (d / "result.json").write_text(json.dumps(r, indent=1))
            return r

        STOP.clear()
        pool = ThreadPoolExecutor(max_workers=args.jobs)
        futures = {spec.name: pool.submit(one, spec) for spec in specs}
        try:
            pending = set(futures.values())
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_EXCEPTION)
                for f in done:
                    f.result()            # a link's error ends the run (the others are stopped below)
        except BaseException:
            STOP.set()
            for f in futures.values():
                f.cancel()
            raise
        finally:
            pool.shutdown(wait=True)
        for name, f in futures.items():     # in the order asked for, whichever finished first
            doc["links"][name] = f.result()


def summarise(rows: list[dict]) -> dict:
    """A profile's trials of one operation: done of all, the median seconds of those done, retries in all."""
    done = [r for r in rows if r["outcome"] == "done"]
    times = [r["rtt"] if r["op"] == "command" else r["seconds"] for r in done]
    known = [r["retries"] for r in rows if r.get("retries") is not None]
    out = {"done": len(done), "n": len(rows), "retries": sum(known) if known else None,
           "gave_up": sum(r["outcome"] == "gave_up" for r in rows),
           "capped": sum(r["outcome"] == "capped" for r in rows),
           "median_s": statistics.median(times) if times else None}
    if rows and rows[0]["op"] == "command" and times:
        s = sorted(times)
        out["p50_s"] = s[len(s) // 2] if len(s) % 2 else statistics.median(s)
        out["p99_s"] = s[min(len(s) - 1, math.ceil(0.99 * len(s)) - 1)]
    return out


def table(doc: dict) -> list[str]:
    """The table, 76 columns: per link and operation, the lower bound and, per profile, done of trials, the median
    seconds of those done (commands: the round trip's p50 and p99) and the retries of all trials."""
    profiles = list(doc["profiles"])
    top = f"{'':<36}" + "".join(f" {p:-^19}" for p in profiles)
    head = f"{'link':<13}{'operation':<16}{'bound s':>7}" + f" {'ok':>6} {'s':>6} {'retry':>5}" * len(profiles)
    lines = [f"bench gcs: realistic scenario, ArduPilot stub ({N_PARAMS} parameters at {doc['param_rate']:g}/s),",
             f"  pymavlink with each profile's timeouts and retries; {doc['trials']} trial(s), {doc['commands']} "
             f"commands a trial,", f"  an operation capped at {doc['max_op_s']:g} s; ok = done / tried, s = median "
             f"of those done (commands: ms)", top, head, "-" * len(head)]
    for name, link in doc["links"].items():
        for by_profile in link["ops"].values():
            labels = sorted({r["op"] for rows in by_profile.values() for r in rows},
                            key=lambda x: (not x.endswith("up"), x))
            for label in labels:
                sums = {p: summarise([r for r in by_profile.get(p, []) if r["op"] == label]) for p in profiles}
                # a command's round trip in ms (bound included), the rest in s
                rows = [("", "median_s")] if label != "command" else [(" p50 ms", "p50_s"), (" p99 ms", "p99_s")]
                unit = 1e3 if label == "command" else 1.0
                for suffix, key in rows:
                    line = f"{name:<13}{label + suffix:<16}{unit * link['bounds_s'].get(label, 0.0):>7.2f}"
                    for p in profiles:
                        sm = sums[p]
                        t = None if sm.get(key) is None else unit * sm[key]
                        ok = f"{sm['done']}/{sm['n']}" if sm["n"] else "-"
                        retries = "-" if sm["retries"] is None else sm["retries"]
                        line += f" {ok:>6} {'-' if t is None else f'{t:.2f}':>6} {retries:>5}"
                    lines.append(line)
        whys = {}
        for op_rows in link["ops"].values():
            for p, rows in op_rows.items():
                for r in rows:
                    if r["outcome"] != "done":
                        whys.setdefault((r["op"], p), []).append(r.get("why") or r["outcome"])
        for (op, p), why in whys.items():
            lines.append(f"{name:<13}{op} {p}: {len(why)} not done: " + "; ".join(dict.fromkeys(why))[:200])
        check = link["accounts_add_up"]
        lines.append(f"{name:<13}radio accounts add up: "
                     + ("- (no radio)" if check is None else f"{'yes' if check else 'NO'}; GCS counts agree: "
                        f"{'yes' if link['gcs_counts_agree'] else 'NO'}"))
    return lines
