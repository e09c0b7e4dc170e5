"""The mission capability, as much as a GCS asks on connecting: the stub holds no mission, fence or rally points,
so MISSION_REQUEST_LIST is answered with MISSION_COUNT 0 of the type asked for (MAVProxy and QGC ask for all three)."""

from __future__ import annotations

from gsrc_mav.mavlink.frames import mavlink2 as m


def request_list(msg) -> list:
    mission_type = getattr(msg, "mission_type", m.MAV_MISSION_TYPE_MISSION)
    return [m.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type)]


def register(dispatch, vehicle) -> None:
    """MISSION_REQUEST_LIST, answered with MISSION_COUNT 0 (``vehicle.send``)."""
    def answer(_stamp: float, msg) -> None:
        for reply in request_list(msg):
            vehicle.send(reply)

    dispatch.register("MISSION_REQUEST_LIST", answer)
