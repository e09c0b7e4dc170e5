"""The ground station's operations as state machines on an injected clock, each run with a :class:`Profile`'s
timeouts and retries: ``start(now)``, ``handle(msg, now)`` and ``poll(now)`` return the messages to send, so their
give-up logic is tested without sockets (tests/test_bench_gcs.py) and driven over one by
:class:`~.socket_gcs.GroundStation`."""

from __future__ import annotations

import math

from ...mavlink.frames import mavlink2 as m
from .profiles import Profile
from .vehicle import HOME, VEHICLE

COMMAND = m.MAV_CMD_DO_SET_MODE      # the round trip timed: GUIDED again (accepted, changes nothing while disarmed)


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
        # every value restarts the wait: the stall's before re-requests begin, a round's once they have
        self.deadline = now + (self.p.read_timeout if self.asked else self.p.stall_timeout)
        if len(self.values) >= self.count:
            self.finish()
            return []
        self.in_flight.discard(msg.param_index)
        if self.asked and not self.in_flight:
            return self._reread(now)                    # the batch answered: the next one at once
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
            if self.p.read_retries is not None and self.asked.get(k, 0) >= self.p.read_retries:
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
    lat, lon, alt = int(round(home.lat * 1e7)), int(round(home.lon * 1e7)), home.alt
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

    def _wait(self, now: float, out: list, timeout: float | None = None) -> list:
        self.deadline = now + (self.p.mission_timeout if timeout is None else timeout)
        self.last = out
        return out

    def _progress(self, now: float, out: list, timeout: float | None = None) -> list:
        self.step_retries = 0
        return self._wait(now, out, timeout)

    def _retry(self, now: float, what: str, timeout: float | None = None) -> list:
        if self.step_retries >= self.p.mission_retries:
            return self.fail(f"{what}: no answer after {self.step_retries} retries")
        self.step_retries += 1
        self.retries += 1
        return self._wait(now, self.last, timeout)

    def _ignored(self, msg) -> bool:
        """ArduPilot answers a request it has already answered with INVALID_SEQUENCE; QGC drops that ACK."""
        return msg.type == m.MAV_MISSION_INVALID_SEQUENCE and self.p.ignores_invalid_sequence


class MissionUpload(MissionStep):
    """MISSION_COUNT, then each MISSION_ITEM_INT the vehicle requests, until its MISSION_ACK ACCEPTED."""

    def __init__(self, profile: Profile, items: list):
        super().__init__(profile)
        self.items = items
        self.next_seq = -1                  # the highest item requested so far
        self.waits = 0                      # timeouts since the vehicle's last new request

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
                self.next_seq, self.waits = msg.seq, 0
                return self._progress(now, out)
            return self._wait(now, out)     # a re-request: answered, the wait starts again (both GCSs)
        if kind == "MISSION_ACK" and not self._ignored(msg):
            if msg.type == m.MAV_MISSION_ACCEPTED and self.next_seq == len(self.items) - 1:
                self.finish()
                return []
            return self.fail(f"MISSION_ACK {msg.type} at item {self.next_seq}")
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        if self.next_seq >= 0 and not self.p.upload_resends_item:
            # once items flow the vehicle drives the upload: the station only waits for its next request
            self.waits += 1
            if self.waits < self.p.upload_waits:
                self.deadline = now + self.p.mission_timeout
                return []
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
        return self._progress(now, [m.MAVLink_mission_request_int_message(*VEHICLE, k, m.MAV_MISSION_TYPE_MISSION)],
                              self.p.item_timeout)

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
        if kind == "MISSION_ACK" and msg.type != m.MAV_MISSION_ACCEPTED and not self._ignored(msg):
            return self.fail(f"MISSION_ACK {msg.type}")
        return []

    def poll(self, now: float) -> list:
        if self.finished or now < self.deadline:
            return []
        if self.count is None:
            return self._retry(now, "MISSION_REQUEST_LIST")
        return self._retry(now, f"item {len(self.items)}", self.p.item_timeout)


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
