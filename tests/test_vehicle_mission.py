"""The vehicle's missions as a GCS meets them: upload and download item for item, the vehicle re-requesting an
item withheld and cancelling the upload after its timeout (ArduPilot's 1 s and 8 s, on an injected clock; scaled
down over a socket), clear and set-current, the three mission types, and AUTO flying the mission to
MISSION_ITEM_REACHED for each item. Loopback, free ports, counts and hand-computed positions, no durations."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

os.environ.setdefault("MAVLINK20", "1")

from gsrc_mav.mavlink.frames import mavlink2 as m  # noqa: E402
from tests.vehicle_thread import offline, running, wire  # noqa: E402
from vehicle_sim.mission import CHANGED, REACHED, Missions  # noqa: E402
from vehicle_sim.telemetry import Home  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("upload_plan", ROOT / "examples" / "upload_plan.py")
upload_plan = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(upload_plan)

WAIT = 30.0          # wall seconds before a test gives up on what must come (a hang, not a slow machine)
GCS = SimpleNamespace(srcSystem=255, srcComponent=190)
HOME = Home()
ARDU_AUTO, PX4_MISSION = 3, (4 << 16) | (4 << 24)


def from_gcs(msg, src=GCS):
    msg._header = SimpleNamespace(srcSystem=src.srcSystem, srcComponent=src.srcComponent)
    return msg


def item(seq, lat=47.4, lon=8.5, alt=20.0, command=m.MAV_CMD_NAV_WAYPOINT, kind=m.MAV_MISSION_TYPE_MISSION,
         frame=m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, param2=0.0):
    return m.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, 0.0, param2, 0.0, math.nan,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), alt, kind)


def kinds(replies):
    return [(r.get_type(), getattr(r, "seq", getattr(r, "type", None))) for r in replies]


# ---- the protocol on an injected clock ---------------------------------------------------------------------
def test_an_upload_is_requested_item_by_item_and_acked_and_a_duplicate_is_not_stored():
    ms = Missions()
    assert kinds(ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 3)))) == [("MISSION_REQUEST_INT", 0)]
    assert kinds(ms.item(0.1, from_gcs(item(0)))) == [("MISSION_REQUEST_INT", 1)]
    # Item 0 again (our request for 1 crossed it): not stored, item 1 asked for again.
    assert kinds(ms.item(0.2, from_gcs(item(0)))) == [("MISSION_REQUEST_INT", 1)]
    assert kinds(ms.item(0.3, from_gcs(item(1)))) == [("MISSION_REQUEST_INT", 2)]
    assert ms.items == [] and kinds(ms.item(0.4, from_gcs(item(2)))) == [("MISSION_ACK", m.MAV_MISSION_ACCEPTED)]
    assert [i.seq for i in ms.items] == [0, 1, 2] and ms.counts["mission_items_out_of_sequence"] == 1
    # The last item again (our ACK was lost): ACCEPTED again; an item out of the blue: ERROR.
    assert kinds(ms.item(0.5, from_gcs(item(2)))) == [("MISSION_ACK", m.MAV_MISSION_ACCEPTED)]
    assert kinds(ms.item(0.6, from_gcs(item(1)))) == [("MISSION_ACK", m.MAV_MISSION_ERROR)]


def test_a_withheld_item_is_re_requested_every_second_and_the_upload_cancelled_after_eight():
    # ArduPilot's MissionItemProtocol numbers: a request again after 1000 ms without an item, and after 8000 ms
    # MISSION_ACK OPERATION_CANCELLED. Item 0 comes at t = 0.5; item 1 never.
    ms = Missions(first_item=1)
    old = [item(0), item(1)]
    ms.count(-10.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 2)))
    for k, msg in enumerate(old):
        ms.item(-10.0 + k, from_gcs(msg))
    before = list(ms.items)
    assert kinds(ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 3)))) == [("MISSION_REQUEST_INT", 0)]
    ms.item(0.5, from_gcs(item(0, lat=47.5)))
    fired = []
    while (due := ms.next_wall()) is not None:
        fired += [(due, *k) for k in kinds(ms.fire(due))]
    assert fired == [(0.5 + k, "MISSION_REQUEST_INT", 1) for k in range(1, 8)] + \
        [(8.5, "MISSION_ACK", m.MAV_MISSION_OPERATION_CANCELLED)]
    assert ms.counts["mission_rerequests"] == 7 and ms.counts["mission_uploads_cancelled"] == 1
    assert ms.items == before                               # the old mission, whole
    assert kinds(ms.item(9.0, from_gcs(item(1)))) == [("MISSION_ACK", m.MAV_MISSION_ERROR)]


def test_posing_as_ardupilot_items_are_written_as_they_come_and_one_out_of_sequence_is_invalid_sequence():
    # ArduPilot's MissionItemProtocol: truncate to the count, replace or append each item as it arrives; an item
    # out of sequence answered INVALID_SEQUENCE, the upload going on; a clear while receiving is an ERROR.
    ms = Missions(first_item=1, in_place=True)
    ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 4)))
    for k in range(4):
        ms.item(0.1 * k, from_gcs(item(k, lat=47.0)))
    assert [i.x for i in ms.items] == [470000000] * 4
    assert kinds(ms.count(1.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 3)))) == [("MISSION_REQUEST_INT", 0)]
    assert len(ms.items) == 3                                  # truncated at once
    ms.item(1.1, from_gcs(item(0, lat=48.0)))
    assert kinds(ms.item(1.2, from_gcs(item(0, lat=48.0)))) == [("MISSION_ACK", m.MAV_MISSION_INVALID_SEQUENCE)]
    assert kinds(ms.clear_all(1.3, from_gcs(m.MAVLink_mission_clear_all_message(1, 1)))) == \
        [("MISSION_ACK", m.MAV_MISSION_ERROR)]
    assert kinds(ms.item(1.4, from_gcs(item(1, lat=48.0)))) == [("MISSION_REQUEST_INT", 2)]   # it went on
    while (due := ms.next_wall()) is not None:                # item 2 never comes: cancelled after 8 s
        ms.fire(due)
    assert ms.counts["mission_uploads_cancelled"] == 1
    assert [i.x for i in ms.items] == [480000000, 480000000, 470000000]   # two new, then the old one


def test_another_gcs_is_denied_while_an_upload_runs_and_a_bad_item_ends_it_with_its_error_code():
    ms = Missions()
    other = SimpleNamespace(srcSystem=254, srcComponent=190)
    ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 2)))
    assert kinds(ms.count(0.1, from_gcs(m.MAVLink_mission_count_message(1, 1, 5), other))) == \
        [("MISSION_ACK", m.MAV_MISSION_DENIED)]
    assert kinds(ms.request_list(0.1, from_gcs(m.MAVLink_mission_request_list_message(1, 1), other))) == \
        [("MISSION_ACK", m.MAV_MISSION_DENIED)]
    assert kinds(ms.item(0.2, from_gcs(item(0, lat=91.0)))) == [("MISSION_ACK", m.MAV_MISSION_INVALID_PARAM5_X)]
    assert ms.uploads == {}
    for bad, code in ((item(0, lon=-181.0), m.MAV_MISSION_INVALID_PARAM6_Y),
                      (item(0, alt=math.inf), m.MAV_MISSION_INVALID_PARAM7),
                      (item(0, frame=m.MAV_FRAME_LOCAL_NED), m.MAV_MISSION_UNSUPPORTED_FRAME)):
        ms.count(1.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 1)))
        assert kinds(ms.item(1.1, from_gcs(bad))) == [("MISSION_ACK", code)]
    assert kinds(ms.count(2.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 1001)))) == \
        [("MISSION_ACK", m.MAV_MISSION_NO_SPACE)]
    assert ms.items == [] and ms.counts["mission_uploads_refused"] == 6


def test_the_old_protocol_mission_item_is_answered_with_mission_request_and_stored_as_int():
    ms = Missions()
    ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 2)))
    old = m.MAVLink_mission_item_message(1, 1, 0, m.MAV_FRAME_GLOBAL_RELATIVE_ALT, m.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                         0, 0, 0, 0, 47.3977421, 8.5455941, 30.0)
    assert kinds(ms.item(0.1, from_gcs(old))) == [("MISSION_REQUEST", 1)]
    ms.item(0.2, from_gcs(item(1)))
    assert (ms.items[0].x, ms.items[0].y, ms.items[0].z) == (473977421, 85455941, 30.0)
    (back,) = ms.request(0.3, from_gcs(m.MAVLink_mission_request_message(1, 1, 0)))
    assert back.get_type() == "MISSION_ITEM" and back.x == pytest.approx(47.3977421, abs=1e-7)


def test_fence_and_rally_are_stores_of_their_own_and_clear_all_clears_one_type_or_every_type():
    ms = Missions()
    fence = m.MAV_MISSION_TYPE_FENCE
    ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 1, m.MAV_MISSION_TYPE_MISSION)))
    ms.item(0.0, from_gcs(item(0)))
    assert kinds(ms.count(0.1, from_gcs(m.MAVLink_mission_count_message(1, 1, 2, fence)))) == \
        [("MISSION_REQUEST_INT", 0)]
    for k in range(2):
        (r,) = ms.item(0.2, from_gcs(item(k, command=m.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, kind=fence)))
    assert r.get_type() == "MISSION_ACK" and r.mission_type == fence
    counts = {kind: ms.request_list(0.3, from_gcs(m.MAVLink_mission_request_list_message(1, 1, kind)))[0].count
              for kind in (0, 1, 2)}
    assert counts == {0: 1, 1: 2, 2: 0}
    assert kinds(ms.clear_all(0.4, from_gcs(m.MAVLink_mission_clear_all_message(1, 1, fence)))) == \
        [("MISSION_ACK", m.MAV_MISSION_ACCEPTED)]
    assert len(ms.stores[fence]) == 0 and len(ms.items) == 1
    ms.clear_all(0.5, from_gcs(m.MAVLink_mission_clear_all_message(1, 1, m.MAV_MISSION_TYPE_ALL)))
    assert ms.items == []
    assert kinds(ms.request_list(0.6, from_gcs(m.MAVLink_mission_request_list_message(1, 1, 7)))) == \
        [("MISSION_ACK", m.MAV_MISSION_UNSUPPORTED)]


def test_a_second_listener_is_told_beside_the_first_and_advance_moves_the_current_item_on():
    ms = Missions(first_item=1)
    first, second = [], []

    def tell_first(change, seq):
        first.append((change, seq))

    def tell_second(change, seq):
        second.append((change, seq))

    ms.listeners.subscribe(tell_first)
    ms.listeners.subscribe(tell_second)
    ms.count(0.0, from_gcs(m.MAVLink_mission_count_message(1, 1, 3)))
    for k in range(3):
        ms.item(0.1 * k, from_gcs(item(k)))
    # The upload's commit makes the first item flown current (ArduPilot: seq 1, seq 0 being home).
    assert first == second == [(CHANGED, 1)] and ms.current == 1 and not ms.complete
    assert ms.advance(1) is True and (ms.current, ms.complete) == (2, False)
    assert ms.advance(2) is False and (ms.current, ms.complete) == (2, True)     # the last: it stays current
    assert ms.counts["mission_items_reached"] == 2
    assert first == second == [(CHANGED, 1), (REACHED, 1), (REACHED, 2)]
    ms.listeners.unsubscribe(tell_second)
    assert ms.set_current_message(0.5, from_gcs(m.MAVLink_mission_set_current_message(1, 1, 2)))
    assert first[-1] == (CHANGED, 2) and len(second) == 3 and not ms.complete
    with pytest.raises(ValueError):
        ms.listeners.unsubscribe(tell_second)


class FakeWall:
    """A wall clock the test moves by hand, far from this machine's (1000 s after 1970)."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_the_navigator_times_auto_on_the_vehicles_injected_clock_not_the_machines():
    wall = FakeWall()
    north = HOME.geodetic((180.0, 80.0, 0.0))[:2]          # 100 m north of p_0 = (80, 80, 20)
    with offline("realistic", wall_now=wall, failsafe_timeout=None) as v:
        for msg in (m.MAVLink_mission_count_message(1, 1, 2), item(0, lat=HOME.lat, lon=HOME.lon, alt=0.0),
                    item(1, lat=north[0], lon=north[1], alt=20.0),
                    m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
                    m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                   ARDU_AUTO, 0, 0, 0, 0, 0)):
            v.dispatch(wall(), wire(msg))
        # No epoch yet: AUTO takes t = 0 at the injected clock's now, and starts item 1 then.
        assert (v.epoch_source, v.clock.epoch) == ("AUTO", 1000.0) and v.navigator.next_deadline() == 0.0

        def run_to(wall_t):
            wall.t = wall_t
            v.scheduler.run_until(v.clock.emulated(wall_t), inclusive=True)

        run_to(1001.0)
        stored = v.missions.items[1]
        x, y = HOME.local(stored.x / 1e7, stored.y / 1e7)
        dist, speed = math.hypot(x - 80.0, y - 80.0), math.hypot(10, 10)     # realistic: 20 m, 14.1 m/s
        t_reach = (dist - 2.0) / speed                         # reached at WPNAV_RADIUS, 2 m
        assert v.navigator.leg.seq == 1 and v.navigator.leg.t_reach == pytest.approx(t_reach, rel=1e-9)
        # MISSION_SET_CURRENT 1 at wall 1002: the leg is planned again at emulated 2 s, from where the UAV is; on
        # the same straight line it ends when it would have.
        v.sent.clear()
        wall.t = 1002.0
        v.dispatch(wall(), wire(m.MAVLink_mission_set_current_message(1, 1, 1)))
        assert [s.get_type() for s in v.sent] == ["MISSION_CURRENT"]
        assert v.navigator.next_deadline() == 2.0
        run_to(1002.0)
        assert v.navigator.leg.t_reach == pytest.approx(t_reach, rel=1e-9)
        v.sent.clear()
        run_to(1000.0 + t_reach - 0.01)
        assert "MISSION_ITEM_REACHED" not in [s.get_type() for s in v.sent]
        run_to(1000.0 + t_reach + 0.01)
        told = [s for s in v.sent if s.get_type() in ("MISSION_ITEM_REACHED", "MISSION_CURRENT")]
        assert [(s.get_type(), s.seq) for s in told] == [("MISSION_ITEM_REACHED", 1), ("MISSION_CURRENT", 1)]
        assert told[1].mission_state == m.MISSION_STATE_COMPLETE and v.missions.complete
        assert v.summary()["mission_items_reached"] == 1


# ---- over a socket ----------------------------------------------------------------------------------------


def until(master, types, done, seconds=WAIT) -> list:
    got = []
    end = time.time() + seconds
    while time.time() < end and not done(got):
        msg = master.recv_match(type=types, blocking=True, timeout=0.2)
        if msg is not None:
            got.append(msg)
    return got


def fifty_items():
    """A takeoff, 47 waypoints on a spiral with varied params, a do-command and a return: 50 items."""
    out = [item(0, command=m.MAV_CMD_NAV_TAKEOFF, alt=25.0)]
    for k in range(1, 48):
        lat, lon = HOME.geodetic((10.0 * k * math.cos(k), 10.0 * k * math.sin(k), 0.0))[:2]
        msg = item(k, lat=lat, lon=lon, alt=20.0 + k / 4, param2=float(k % 3))
        msg.param1 = float(k % 5)
        out.append(msg)
    out.append(m.MAVLink_mission_item_int_message(1, 1, 48, m.MAV_FRAME_MISSION, m.MAV_CMD_DO_CHANGE_SPEED, 0, 1,
                                                  1.0, 8.0, -1.0, 0.0, 0, 0, 0.0))
    out.append(item(49, command=m.MAV_CMD_NAV_RETURN_TO_LAUNCH, lat=0.0, lon=0.0, alt=0.0))
    return out


@pytest.mark.timeout(120)
def test_a_fifty_item_mission_uploaded_with_pymavlink_downloads_equal_item_for_item():
    items = fifty_items()
    with running() as (v, master):
        assert upload_plan.upload(master, items) == m.MAV_MISSION_ACCEPTED
        back = upload_plan.download(master)
        # One more exchange: the vehicle has read the download's closing MISSION_ACK (one socket, in order).
        master.mav.send(m.MAVLink_mission_request_list_message(1, 1))
        assert until(master, ["MISSION_COUNT"], lambda got: len(got) >= 1)[0].count == 50
        summary = v.summary()
    assert back is not None and len(back) == 50
    assert all(upload_plan.same(a, b) for a, b in zip(items, back)), \
        next((a, b) for a, b in zip(items, back) if not upload_plan.same(a, b))
    assert summary["mission_uploads"] == 1 and summary["mission_items_received"] == 50
    assert summary["mission_items_sent"] == 50 and summary["mission_downloads_acked"] == 1


@pytest.mark.timeout(120)
def test_over_a_socket_a_withheld_item_is_re_requested_and_an_abandoned_upload_cancelled():
    with running(mission_retry=0.2, mission_timeout=1.0) as (v, master):
        master.mav.send(m.MAVLink_mission_count_message(1, 1, 2))
        first = until(master, ["MISSION_REQUEST_INT"], lambda got: len(got) >= 1)
        master.mav.send(item(0))
        # Item 1 withheld: asked for again, by the vehicle's own timer.
        again = until(master, ["MISSION_REQUEST_INT"], lambda got: sum(g.seq == 1 for g in got) >= 2)
        master.mav.send(item(1))
        ack = until(master, ["MISSION_ACK"], lambda got: len(got) >= 1)
        # Now a count and nothing more: re-requests of item 0, then the upload is cancelled.
        master.mav.send(m.MAVLink_mission_count_message(1, 1, 4))
        tail = until(master, ["MISSION_REQUEST_INT", "MISSION_ACK"],
                     lambda got: bool(got) and got[-1].get_type() == "MISSION_ACK")
        summary = v.summary()
    # (Item 0 itself may be asked for again too, should this process be slower than the retry to answer.)
    assert [r.seq for r in first] == [0] and set(r.seq for r in again) <= {0, 1}
    assert [(a.type, a.mission_type) for a in ack] == [(m.MAV_MISSION_ACCEPTED, 0)]
    requests = [r.seq for r in tail if r.get_type() == "MISSION_REQUEST_INT"]
    assert tail[-1].type == m.MAV_MISSION_OPERATION_CANCELLED
    # At most timeout / retry = 5 requests of item 0 (fewer when the machine wakes the vehicle late).
    assert set(requests) == {0} and 1 <= len(requests) <= 5
    assert summary["mission_uploads_cancelled"] == 1 and len(v.missions.items) == 2   # the old one, whole
    assert summary["mission_rerequests"] >= 1 + len(requests) - 1


@pytest.mark.timeout(120)
def test_set_current_is_answered_with_mission_current_and_clear_all_empties_the_mission():
    with running() as (v, master):
        assert upload_plan.upload(master, [item(k) for k in range(4)]) == m.MAV_MISSION_ACCEPTED
        master.mav.send(m.MAVLink_mission_set_current_message(1, 1, 2))
        (cur,) = until(master, ["MISSION_CURRENT"], lambda got: any(g.seq == 2 for g in got))[-1:]
        master.mav.send(m.MAVLink_mission_set_current_message(1, 1, 9))      # no such item: ignored
        master.mav.send(m.MAVLink_mission_clear_all_message(1, 1, m.MAV_MISSION_TYPE_MISSION))
        ack = until(master, ["MISSION_ACK"], lambda got: len(got) >= 1)
        streamed = until(master, ["MISSION_CURRENT"], lambda got: len(got) >= 2)
        master.mav.send(m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_MISSION))
        (count,) = until(master, ["MISSION_COUNT"], lambda got: len(got) >= 1)
    assert (cur.seq, cur.total) == (2, 3)            # ArduPilot: seq 0 is home, not counted in total
    assert [a.type for a in ack] == [m.MAV_MISSION_ACCEPTED]
    assert streamed[-1].mission_state == m.MISSION_STATE_NO_MISSION and streamed[-1].seq == 1   # reset
    assert count.count == 0 and v.missions.items == []


def _square(alt=20.0):
    """Home, a takeoff to 30 m, three waypoints 60 m apart and a landing at the last (paper frame, m)."""
    corners = [(140.0, 80.0), (140.0, 140.0), (80.0, 140.0)]
    return corners, [HOME.geodetic((x, y, 0.0))[:2] for x, y in corners]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_auto_flies_takeoff_three_waypoints_and_a_landing_to_mission_item_reached_for_each(autopilot, tmp_path):
    corners, geo = _square()
    first = 1 if autopilot == "ardupilot" else 0
    items = [item(0, lat=HOME.lat, lon=HOME.lon, alt=0.0)] if first else []
    items.append(item(0, command=m.MAV_CMD_NAV_TAKEOFF, lat=0.0, lon=0.0, alt=30.0))
    items += [item(0, lat=lat, lon=lon, alt=30.0) for lat, lon in geo]
    items.append(item(0, command=m.MAV_CMD_NAV_LAND, lat=0.0, lon=0.0, alt=0.0))
    for k, msg in enumerate(items):
        msg.seq = k
    track = tmp_path / "track.jsonl"
    # 50 emulated seconds per wall second: the ~25 s flight takes half a wall second.
    with running(autopilot, overrides=["emulation.time_scale=0.02"], track=str(track)) as (v, master):
        assert upload_plan.upload(master, items) == m.MAV_MISSION_ACCEPTED
        master.arducopter_arm()
        master.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                     *((ARDU_AUTO, 0) if first else (4, 4)), 0, 0, 0, 0)
        reached = until(master, ["MISSION_ITEM_REACHED"], lambda got: len(got) >= len(items) - first)
        time.sleep(0.2)
        armed, mode = v.action.armed, v.action.mode_name
    assert [r.seq for r in reached] == list(range(first, len(items)))
    assert mode == ("AUTO" if first else "AUTO.MISSION") and armed is False      # disarmed on touchdown
    legs = [r for r in map(json.loads, track.read_text().splitlines()) if r.get("event") == "auto"]
    # A leg starts where the one before ended: the takeoff straight up from p_0 = (80, 80, 20) to 30 m; each
    # waypoint within the acceptance radius (ArduPilot WPNAV_RADIUS 200 cm, PX4 NAV_ACC_RAD 2 m); the landing
    # straight down from there.
    by_seq = {}
    for r in legs:
        by_seq.setdefault(r["seq"], []).append(r)
    takeoff, wp = by_seq[first][0], [by_seq[first + k][0] for k in (1, 2, 3)]
    assert takeoff["p"] == [80.0, 80.0, 20.0] and takeoff["v"][:2] == [0.0, 0.0]
    up = 2.5 if first else 3.0                           # WPNAV_SPEED_UP 250 cm/s; MPC_Z_VEL_MAX_UP 3 m/s
    assert takeoff["v"][2] == pytest.approx(up)
    assert wp[0]["p"] == pytest.approx([80.0, 80.0, 30.0], abs=1e-6)
    speed = math.hypot(10, 10)                           # the realistic scenario's horizontal limit, m/s
    # The targets as uploaded, to 1e-7 degree (~1 cm), back in metres by the flat-earth formula.
    r = 6378137.0
    targets = [(math.radians(i.x / 1e7 - HOME.lat) * r,
                math.radians(i.y / 1e7 - HOME.lon) * r * math.cos(math.radians(HOME.lat))) for i in items[first + 1:-1]]
    assert all(math.dist(t, c) < 0.02 for t, c in zip(targets, corners))
    for k, (x, y) in enumerate(targets):
        end = (by_seq[first + k + 2] if k < 2 else by_seq[first + 4])[0]
        assert math.dist(end["p"][:2], (x, y)) == pytest.approx(2.0, abs=1e-6)      # reached at the radius
        assert math.hypot(*wp[k]["v"][:2]) == pytest.approx(speed, rel=1e-9)
        # Straight at the limit: the leg took (distance - radius) / speed emulated seconds.
        assert end["t"] - wp[k]["t"] == pytest.approx((math.dist(wp[k]["p"][:2], (x, y)) - 2.0) / speed, rel=1e-6)
    landing = by_seq[first + 4]
    down = landing[-1]
    assert down["v"][:2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert -down["v"][2] == pytest.approx(0.5 if first else 0.7)      # LAND_SPEED 50 cm/s; MPC_LAND_SPEED


@pytest.mark.timeout(120)
def test_leaving_auto_or_disarming_stops_the_leg_and_auto_again_resumes_the_current_item(tmp_path):
    far = HOME.geodetic((5000.0, 80.0, 0.0))[:2]            # 350 emulated s away at 14 m/s: never reached here
    items = [item(0, lat=HOME.lat, lon=HOME.lon, alt=0.0), item(1, lat=far[0], lon=far[1], alt=20.0)]
    track = tmp_path / "track.jsonl"

    def mode(custom):
        master.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom,
                                     0, 0, 0, 0, 0)
        until(master, ["COMMAND_ACK"], lambda got: any(g.command == m.MAV_CMD_DO_SET_MODE for g in got))

    with running(overrides=["emulation.time_scale=0.1"], track=str(track)) as (v, master):
        assert upload_plan.upload(master, items) == m.MAV_MISSION_ACCEPTED
        master.arducopter_arm()
        mode(ARDU_AUTO)
        until(master, ["MISSION_CURRENT"], lambda got: any(g.mission_state == m.MISSION_STATE_ACTIVE for g in got))
        mode(4)                                               # GUIDED: the leg stops
        mode(ARDU_AUTO)                                       # AUTO again: item 1 from where it is
        master.arducopter_disarm()
        until(master, ["COMMAND_ACK"], lambda got: any(g.command == 400 for g in got))
        time.sleep(0.2)                                       # the ACK goes out before the hold it reports
    records = [r for r in map(json.loads, track.read_text().splitlines())
               if r["event"] in ("auto", "mode_change", "disarm")]
    assert [r["event"] for r in records] == ["auto", "mode_change", "auto", "disarm"]
    north = [math.hypot(10, 10), 0.0, 0.0]                    # item 1 is due north, at the speed limit
    assert records[0]["v"] == pytest.approx(north, abs=1e-3) and records[2]["v"] == pytest.approx(north, abs=1e-3)
    assert records[1]["v"] == records[3]["v"] == [0.0, 0.0, 0.0]
    assert records[1]["t"] < records[2]["t"] < records[3]["t"]
    assert records[2]["p"] == pytest.approx(records[1]["p"], abs=1e-9)   # resumed where it stopped (hovered)


def test_a_plan_becomes_mission_items_with_the_plans_home_first_for_ardupilot():
    plan = json.loads((ROOT / "examples" / "square.plan").read_text())["mission"]
    items = upload_plan.mission_from_plan(ROOT / "examples" / "square.plan", home_first=True)
    assert [i.seq for i in items] == list(range(6))
    home = plan["plannedHomePosition"]
    assert (items[0].x, items[0].y, items[0].frame) == (round(home[0] * 1e7), round(home[1] * 1e7),
                                                       m.MAV_FRAME_GLOBAL)
    for msg, p in zip(items[1:], plan["items"]):
        assert (msg.command, msg.frame, msg.x, msg.y, msg.z) == (p["command"], p["frame"],
                                                                 round(p["params"][4] * 1e7),
                                                                 round(p["params"][5] * 1e7), p["params"][6])
        assert math.isnan(msg.param4)                         # QGC's null yaw: unset
    assert len(upload_plan.mission_from_plan(ROOT / "examples" / "square.plan", home_first=False)) == 5
