"""The mission capability: the MAVLink mission protocol as an autopilot serves it, for its three mission types
(mission, fence, rally; each a store of its own with a transfer of its own, as ArduPilot keeps one protocol object
per type). The mission is flown in AUTO by :mod:`.auto`, which the runtime registers beside this module: it
subscribes to the mission's changes (:attr:`Missions.listeners`) and reports each item it completes with
:meth:`Missions.advance`; this module knows nothing of it. Fence and rally points are stored and served, not flown.

Upload (GCS -> vehicle), per type::

    MISSION_COUNT n  ->  MISSION_REQUEST_INT 0  ->  MISSION_ITEM_INT 0  ->  MISSION_REQUEST_INT 1  -> ...
                     ->  MISSION_ITEM_INT n-1   ->  MISSION_ACK ACCEPTED (the new items replace the old ones)

- The vehicle drives it: with no item for ``retry`` wall seconds it requests the item again (ArduPilot: every
  1000 ms), and with none for ``timeout`` (ArduPilot: 8000 ms, counted from the last item or the count) it gives
  up as ArduPilot does: MISSION_ACK OPERATION_CANCELLED to the uploader (``MissionItemProtocol::update``).
- Posing as ArduPilot, the mission is written as ArduPilot writes it: truncated to the count when the count comes,
  each item stored as it arrives (``replace_item`` / ``append_item``), so a cancelled upload leaves the new items
  received and the old ones after them; an item out of sequence (a duplicate, one ahead) is answered MISSION_ACK
  INVALID_SEQUENCE and the upload goes on. Posing as PX4 (and for fence and rally points either way), the new
  items replace the old ones only when the upload completes, and an item out of sequence is not stored: the item
  wanted is requested again (the stub's choice, not checked against PX4's code).
- A GCS that sends MISSION_ITEM (float) is answered with MISSION_REQUEST from then on (the old protocol); the item
  is stored as the INT form. MISSION_COUNT 0 clears the type; more than :data:`MAX_ITEMS` is NO_SPACE.
- An invalid item (an unsupported frame; a latitude, longitude or altitude that is no number or out of range)
  ends the upload with the MISSION_ACK error code that names it (MAV_MISSION_UNSUPPORTED_FRAME, INVALID_PARAM5_X,
  _PARAM6_Y, _PARAM7). Another GCS's count or item while an upload runs is DENIED; so is a download of the type
  being uploaded, and a clear of it is an ERROR (ArduPilot). The uploader's own new count restarts its upload;
  its MISSION_ACK cancels it.
- After an upload, the last item again (its MISSION_ACK was lost) is answered with MISSION_ACK ACCEPTED again.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT n; MISSION_REQUEST_INT k -> MISSION_ITEM_INT k (MISSION_REQUEST
-> MISSION_ITEM), a k beyond the count -> MISSION_ACK INVALID_SEQUENCE; the GCS's closing MISSION_ACK is counted.
MISSION_CLEAR_ALL (of one type, or MAV_MISSION_TYPE_ALL) -> MISSION_ACK ACCEPTED. MISSION_SET_CURRENT k ->
MISSION_CURRENT k (in AUTO the vehicle turns to item k at once); MISSION_CURRENT is also a telemetry stream
(1 Hz, REQUEST_DATA_STREAM's EXTENDED_STATUS group, as ArduPilot) and is sent whenever the current item changes
(both by :mod:`.auto`, whose state the message reports).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from gsrc_mav.mavlink.frames import mavlink2 as m

from .dispatch import Listeners, Timer

TYPES = (m.MAV_MISSION_TYPE_MISSION, m.MAV_MISSION_TYPE_FENCE, m.MAV_MISSION_TYPE_RALLY)
MAX_ITEMS = 1000             # the stub's store per type: a larger count is refused with NO_SPACE
RETRY = 1.0                  # wall s without an item: requested again (ArduPilot MissionItemProtocol)
TIMEOUT = 8.0                # wall s without an item: the upload is cancelled (ArduPilot)
# Frames an item may use: global (AMSL), relative to home, above terrain (flat here: as relative), their _INT
# twins, and MAV_FRAME_MISSION for items without a position.
GLOBAL_FRAMES = (m.MAV_FRAME_GLOBAL, m.MAV_FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (m.MAV_FRAME_GLOBAL_RELATIVE_ALT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                   m.MAV_FRAME_GLOBAL_TERRAIN_ALT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
FRAMES = GLOBAL_FRAMES + RELATIVE_FRAMES + (m.MAV_FRAME_MISSION,)
# What a listener of Missions is told, as listener(change, seq): the mission or its current item was set from
# outside (an upload, a clear, MISSION_SET_CURRENT: what AUTO flies must be planned again; seq: the current item),
# or item seq was flown to completion (advance).
CHANGED, REACHED = "changed", "reached"


@dataclass(frozen=True)
class Item:
    """One mission item as MISSION_ITEM_INT carries it (x, y: degrees * 1e7 in a global frame)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = m.MAV_MISSION_TYPE_MISSION

    @classmethod
    def of(cls, msg) -> Item:
        """From MISSION_ITEM_INT, or from MISSION_ITEM (float degrees, converted; NaN or out of range: left for
        :func:`invalid` to refuse)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            x, y = (int(round(v * 1e7)) if math.isfinite(v) and abs(v) < 214 else 2**31 for v in (x, y))
        return cls(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                   msg.param3, msg.param4, x, y, msg.z, getattr(msg, "mission_type", m.MAV_MISSION_TYPE_MISSION))

    def message(self, target: tuple[int, int], as_int: bool = True):
        fields = (self.seq, self.frame, self.command, self.current, self.autocontinue, self.param1, self.param2,
                  self.param3, self.param4)
        if as_int:
            return m.MAVLink_mission_item_int_message(*target, *fields, self.x, self.y, self.z, self.mission_type)
        return m.MAVLink_mission_item_message(*target, *fields, self.x / 1e7, self.y / 1e7, self.z,
                                              self.mission_type)

    @property
    def located(self) -> bool:
        """Whether x, y name a position (lat = lon = 0 means "here", as ArduPilot reads it)."""
        return self.frame != m.MAV_FRAME_MISSION and (self.x, self.y) != (0, 0)


def invalid(item: Item) -> int | None:
    """The MAV_MISSION_RESULT that refuses ``item``, or None."""
    if item.frame not in FRAMES:
        return m.MAV_MISSION_UNSUPPORTED_FRAME
    # x, y must fit MISSION_ITEM_INT's int32 (a MISSION_ITEM's float that does not, or is NaN, cannot be stored).
    if not -2**31 <= item.x < 2**31:
        return m.MAV_MISSION_INVALID_PARAM5_X
    if not -2**31 <= item.y < 2**31:
        return m.MAV_MISSION_INVALID_PARAM6_Y
    if item.frame != m.MAV_FRAME_MISSION:
        if not -900_000_000 <= item.x <= 900_000_000:
            return m.MAV_MISSION_INVALID_PARAM5_X
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return m.MAV_MISSION_INVALID_PARAM6_Y
        if not (math.isfinite(item.z) and abs(item.z) <= 100_000.0):
            return m.MAV_MISSION_INVALID_PARAM7
    return None


@dataclass
class Upload:
    """One upload under way: who sends it, how many items, those received, and the wall times the timer reads."""

    peer: tuple[int, int]
    count: int
    last_receive: float
    last_request: float
    items: list[Item] = field(default_factory=list)
    as_int: bool = True           # MISSION_REQUEST_INT, or MISSION_REQUEST once the GCS sent a MISSION_ITEM


class Missions:
    """The stores, the uploads under way and the current item; each handler returns the messages to send."""

    def __init__(self, first_item: int = 0, retry: float = RETRY, timeout: float = TIMEOUT,
                 in_place: bool = False):
        self.first_item = first_item
        self.in_place = in_place      # ArduPilot's way (modes.Flavour.mission_in_place), for the mission type
        self.retry = retry
        self.timeout = timeout
        self.stores: dict[int, list[Item]] = {t: [] for t in TYPES}
        self.uploads: dict[int, Upload] = {}
        self.completed: dict[int, tuple[tuple[int, int], int]] = {}   # type -> (uploader, count) of the last one
        self.current = first_item     # the mission item flown (or to be flown) in AUTO
        self.complete = False         # the last item was flown to completion (and none set current since)
        self.listeners = Listeners()  # told listener(CHANGED or REACHED, seq)
        self.counts = {"mission_uploads": 0, "mission_uploads_cancelled": 0, "mission_uploads_refused": 0,
                       "mission_items_received": 0, "mission_items_out_of_sequence": 0, "mission_rerequests": 0,
                       "mission_downloads_acked": 0, "mission_items_sent": 0, "mission_items_reached": 0}

    @property
    def items(self) -> list[Item]:
        return self.stores[m.MAV_MISSION_TYPE_MISSION]

    def set_current(self, seq: int) -> None:
        """Item ``seq`` is flown next, the mission as new (not complete); listeners told CHANGED."""
        self.current = seq
        self.complete = False
        self.listeners.notify(CHANGED, seq)

    def advance(self, seq: int) -> bool:
        """Item ``seq`` was flown to completion: counted, the next item made current, or the mission complete if it
        was the last; listeners told REACHED. True if an item follows."""
        self.counts["mission_items_reached"] += 1
        more = seq + 1 < len(self.items)
        if more:
            self.current = seq + 1
        else:
            self.complete = True
        self.listeners.notify(REACHED, seq)
        return more

    # ---- upload ----------------------------------------------------------------------------------------
    def count(self, stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        if kind not in TYPES:
            return [_ack(peer, m.MAV_MISSION_UNSUPPORTED, kind)]
        up = self.uploads.get(kind)
        if up is not None and up.peer != peer:
            self.counts["mission_uploads_refused"] += 1
            return [_ack(peer, m.MAV_MISSION_DENIED, kind)]
        self.uploads.pop(kind, None)          # the uploader's own new count restarts it
        self.completed.pop(kind, None)        # and supersedes the last upload (no ACK of its last item again)
        if msg.count > MAX_ITEMS:
            self.counts["mission_uploads_refused"] += 1
            return [_ack(peer, m.MAV_MISSION_NO_SPACE, kind)]
        if msg.count == 0:
            self._commit(kind, [], peer)
            return [_ack(peer, m.MAV_MISSION_ACCEPTED, kind)]
        if self._in_place(kind):
            del self.stores[kind][msg.count:]          # ArduPilot truncates to the count at once
        self.uploads[kind] = Upload(peer, msg.count, stamp, stamp)
        return [self._request(kind)]

    def item(self, stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        up = self.uploads.get(kind)
        if up is None:
            if self.completed.get(kind) == (peer, msg.seq + 1):
                return [_ack(peer, m.MAV_MISSION_ACCEPTED, kind)]     # the last item again: our ACK was lost
            return [_ack(peer, m.MAV_MISSION_ERROR, kind)]
        if peer != up.peer:
            return [_ack(peer, m.MAV_MISSION_DENIED, kind)]
        up.as_int = msg.get_type() == "MISSION_ITEM_INT"
        if msg.seq != len(up.items):
            self.counts["mission_items_out_of_sequence"] += 1
            if self._in_place(kind):
                return [_ack(peer, m.MAV_MISSION_INVALID_SEQUENCE, kind)]   # ArduPilot; the upload goes on
            up.last_request = stamp
            return [self._request(kind)]
        item = Item.of(msg)
        error = invalid(item)
        if error is not None:
            del self.uploads[kind]
            self.counts["mission_uploads_refused"] += 1
            return [_ack(peer, error, kind)]
        up.items.append(replace(item, mission_type=kind))
        if self._in_place(kind):
            store = self.stores[kind]
            store[msg.seq:msg.seq + 1] = [up.items[-1]]     # replaced, or appended at the end
        up.last_receive = up.last_request = stamp
        self.counts["mission_items_received"] += 1
        if len(up.items) < up.count:
            return [self._request(kind)]
        del self.uploads[kind]
        self._commit(kind, up.items, peer)
        return [_ack(peer, m.MAV_MISSION_ACCEPTED, kind)]

    def _in_place(self, kind: int) -> bool:
        return self.in_place and kind == m.MAV_MISSION_TYPE_MISSION

    def _request(self, kind: int):
        up = self.uploads[kind]
        make = m.MAVLink_mission_request_int_message if up.as_int else m.MAVLink_mission_request_message
        return make(*up.peer, len(up.items), kind)

    def _commit(self, kind: int, items: list[Item], peer: tuple[int, int]) -> None:
        self.stores[kind] = list(items)
        self.completed[kind] = (peer, len(items))
        self.counts["mission_uploads"] += 1
        if kind == m.MAV_MISSION_TYPE_MISSION:
            self.set_current(self.first_item)

    def next_wall(self) -> float | None:
        """The next re-request or timeout of any upload (wall s), or None."""
        due = [min(u.last_request + self.retry, u.last_receive + self.timeout) for u in self.uploads.values()]
        return min(due) if due else None

    def fire(self, now: float) -> list:
        out = []
        for kind, up in list(self.uploads.items()):
            if now >= up.last_receive + self.timeout:
                del self.uploads[kind]
                self.counts["mission_uploads_cancelled"] += 1
                out.append(_ack(up.peer, m.MAV_MISSION_OPERATION_CANCELLED, kind))
            elif now >= up.last_request + self.retry:
                up.last_request = now
                self.counts["mission_rerequests"] += 1
                out.append(self._request(kind))
        return out

    # ---- download, clear, current ----------------------------------------------------------------------
    def request_list(self, _stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        if kind not in TYPES:
            return [_ack(peer, m.MAV_MISSION_UNSUPPORTED, kind)]
        if kind in self.uploads:
            return [_ack(peer, m.MAV_MISSION_DENIED, kind)]
        return [m.MAVLink_mission_count_message(*peer, len(self.stores[kind]), kind)]

    def request(self, _stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        if kind not in TYPES:
            return [_ack(peer, m.MAV_MISSION_UNSUPPORTED, kind)]
        if kind in self.uploads:
            return [_ack(peer, m.MAV_MISSION_DENIED, kind)]
        store = self.stores[kind]
        if not 0 <= msg.seq < len(store):
            return [_ack(peer, m.MAV_MISSION_INVALID_SEQUENCE, kind)]
        self.counts["mission_items_sent"] += 1
        return [store[msg.seq].message(peer, msg.get_type() == "MISSION_REQUEST_INT")]

    def ack(self, _stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        up = self.uploads.get(kind)
        if up is not None and up.peer == peer:        # the uploader gives up
            del self.uploads[kind]
            self.counts["mission_uploads_cancelled"] += 1
        else:
            self.counts["mission_downloads_acked"] += 1
        return []

    def clear_all(self, _stamp: float, msg) -> list:
        kind, peer = _kind(msg), _src(msg)
        kinds = TYPES if kind == m.MAV_MISSION_TYPE_ALL else (kind,)
        if not set(kinds) <= set(TYPES):
            return [_ack(peer, m.MAV_MISSION_UNSUPPORTED, kind)]
        if any(k in self.uploads for k in kinds):
            return [_ack(peer, m.MAV_MISSION_ERROR, kind)]       # ArduPilot: no clear while receiving
        for k in kinds:
            self.stores[k] = []
        if m.MAV_MISSION_TYPE_MISSION in kinds:
            self.set_current(self.first_item)
        return [_ack(peer, m.MAV_MISSION_ACCEPTED, kind)]

    def set_current_message(self, _stamp: float, msg) -> bool:
        """MISSION_SET_CURRENT: True if ``seq`` names an item (the current one changes), else ignored."""
        if not 0 <= msg.seq < len(self.items):
            return False
        self.set_current(max(msg.seq, self.first_item))
        return True


def _kind(msg) -> int:
    return getattr(msg, "mission_type", m.MAV_MISSION_TYPE_MISSION)


def _src(msg) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


def _ack(peer: tuple[int, int], result: int, kind: int):
    return m.MAVLink_mission_ack_message(*peer, result, kind)


def register(dispatch, vehicle) -> Missions:
    """The mission protocol's messages (answered with ``vehicle.send``) and its timer (``vehicle.timers``); the
    runtime keeps the returned store as ``vehicle.missions``."""
    flavour = vehicle.action.flavour
    missions = Missions(flavour.first_item, vehicle.cfg.mission_retry, vehicle.cfg.mission_timeout,
                        flavour.mission_in_place)

    def reply(replies) -> None:
        for r in replies:
            vehicle.send(r)

    def answer(handler):
        return lambda stamp, msg: reply(handler(stamp, msg))

    for kind, handler in (("MISSION_COUNT", missions.count), ("MISSION_ITEM_INT", missions.item),
                          ("MISSION_ITEM", missions.item), ("MISSION_REQUEST_LIST", missions.request_list),
                          ("MISSION_REQUEST_INT", missions.request), ("MISSION_REQUEST", missions.request),
                          ("MISSION_ACK", missions.ack), ("MISSION_CLEAR_ALL", missions.clear_all)):
        dispatch.register(kind, answer(handler))
    # Answered with MISSION_CURRENT (by the mission's listener, vehicle_sim/auto.py); an item that does not exist:
    # ignored.
    dispatch.register("MISSION_SET_CURRENT", missions.set_current_message)
    vehicle.timers.append(Timer("mission protocol", missions.next_wall, lambda now: reply(missions.fire(now))))
    return missions
