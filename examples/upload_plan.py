"""Upload a QGroundControl .plan to a vehicle as its mission with pymavlink (the MAVLink mission protocol, as a
GCS runs it), and read it back.

    .venv/bin/gsrc-mav vehicle --scenario realistic --listen udpin:127.0.0.1:14560 &
    .venv/bin/python examples/upload_plan.py --connect udpout:127.0.0.1:14560 --plan examples/square.plan \\
        --fly

The .plan is read by the same reader as the ``plan`` trajectory kind (``gsrc_mav.model.trajectories``). An
ArduPilot vehicle keeps home at seq 0, so for one (its HEARTBEAT says) the plan's home goes first, as
QGroundControl uploads it. ``--fly`` then arms, sets AUTO and prints each MISSION_ITEM_REACHED until the last.
Prints one JSON line: the items uploaded, the upload's MISSION_ACK, and whether the download matched.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink is imported: mavutil speaks MAVLink 2 (mission_type)

from pymavlink import mavutil  # noqa: E402

from gsrc_mav.mavlink.frames import mavlink2 as mav  # noqa: E402
from gsrc_mav.model.trajectories import plan_items  # noqa: E402

TRIES = 5              # re-sends of the last message before giving up (QGC: 5 retries)
WAIT = 1.5             # wall s for an answer before a re-send (QGC: 1500 ms ack timeout)


def mission_from_plan(path, home_first: bool) -> list:
    """MISSION_ITEM_INT messages (target 1, 1) for a .plan, seq from 0; with ``home_first``, its home at seq 0."""
    home, items = plan_items(path)
    rows = [(item.command, item.frame, item.params, item.autocontinue) for item in items]
    if home_first:
        home = home or [items[0].params[4], items[0].params[5], 0.0]
        rows.insert(0, (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL, (0, 0, 0, 0, *home), True))
    out = []
    for seq, (command, frame, p, auto) in enumerate(rows):
        lat, lon = (0 if not math.isfinite(v) else int(round(v * 1e7)) for v in p[4:6])
        out.append(mav.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, int(auto), *p[:4], lat, lon,
                                                        p[6] if math.isfinite(p[6]) else 0.0))
    return out


def _answer(master, types, until: float):
    while time.time() < until:
        msg = master.recv_match(type=types, blocking=True, timeout=0.1)
        if msg is not None:
            return msg
    return None


def upload(master, items: list, mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> int:
    """MISSION_COUNT, then each item the vehicle asks for, until its MISSION_ACK; returns the ACK's type (None if
    none came after TRIES re-sends). Answers MISSION_REQUEST (the old protocol) with the same item as
    MISSION_ITEM_INT."""
    count = mav.MAVLink_mission_count_message(1, 1, len(items), mission_type)
    last, tries = count, 0
    master.mav.send(count)
    while tries <= TRIES:
        msg = _answer(master, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], time.time() + WAIT)
        if msg is None:
            tries += 1
            master.mav.send(last)
            continue
        if msg.mission_type != mission_type:
            continue
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        if 0 <= msg.seq < len(items):
            last, tries = items[msg.seq], 0
            last.mission_type = mission_type
            master.mav.send(last)
    return None


def download(master, mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> list | None:
    """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT for each item, then MISSION_ACK; the items, or None."""
    def ask(request, types, ok):
        for _ in range(TRIES + 1):
            master.mav.send(request)
            until = time.time() + WAIT
            while (msg := _answer(master, types, until)) is not None:
                if ok(msg):
                    return msg
        return None

    count = ask(mav.MAVLink_mission_request_list_message(1, 1, mission_type), ["MISSION_COUNT"],
                lambda msg: msg.mission_type == mission_type)
    if count is None:
        return None
    items = []
    for seq in range(count.count):
        item = ask(mav.MAVLink_mission_request_int_message(1, 1, seq, mission_type), ["MISSION_ITEM_INT"],
                   lambda msg, seq=seq: msg.seq == seq and msg.mission_type == mission_type)
        if item is None:
            return None
        items.append(item)
    master.mav.send(mav.MAVLink_mission_ack_message(1, 1, mav.MAV_MISSION_ACCEPTED, mission_type))
    return items


FIELDS = ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "param4", "x", "y", "z")


def same(a, b) -> bool:
    """Two items equal field for field (NaN equal to NaN: QGC's "unset" yaw)."""
    def eq(u, v):
        return u == v or (isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v))

    return all(eq(getattr(a, f), getattr(b, f)) for f in FIELDS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="udpout:127.0.0.1:14560", help="pymavlink connection string")
    ap.add_argument("--plan", default="examples/square.plan", help="a QGroundControl .plan")
    ap.add_argument("--fly", action="store_true", help="then arm, set AUTO and wait for the last item reached")
    ap.add_argument("--timeout", type=float, default=60.0, help="wall seconds to wait for the flight")
    args = ap.parse_args(argv)
    master = mavutil.mavlink_connection(args.connect, source_system=255, source_component=190)
    master.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = master.wait_heartbeat(timeout=10)
    if hb is None:
        print(f"upload_plan: no HEARTBEAT from {args.connect}", file=sys.stderr)
        return 1
    ardupilot = hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    items = mission_from_plan(args.plan, home_first=ardupilot)
    result = upload(master, items)
    back = download(master) if result == mav.MAV_MISSION_ACCEPTED else None
    out = {"items": len(items), "ack": result, "downloaded_equal": back is not None and len(back) == len(items)
           and all(same(a, b) for a, b in zip(items, back))}
    if args.fly and result == mav.MAV_MISSION_ACCEPTED:
        master.arducopter_arm()
        master.set_mode("AUTO" if ardupilot else "MISSION")
        reached, end = [], time.time() + args.timeout
        while time.time() < end and (not reached or reached[-1] < len(items) - 1):
            msg = master.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=0.5)
            if msg is not None:
                reached.append(msg.seq)
        out["reached"] = reached
    print(json.dumps(out))
    master.close()
    return 0 if out["downloaded_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
