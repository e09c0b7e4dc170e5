"""The parameter capability: a small parameter set in the autopilot's own names, served the MAVLink way
(PARAM_REQUEST_LIST -> every PARAM_VALUE, PARAM_REQUEST_READ by name or index, PARAM_SET -> the new PARAM_VALUE).

The values are the stub's real settings where it has one (its system id, the failsafe silence, the speed limits and
the envelope of :mod:`.limits`) and the autopilot's documented default otherwise. All are sent as REAL32, which reads
the same under ArduPilot's C-cast and PX4's bytewise encodings.

A PARAM_SET with a NaN or infinite value changes nothing and is answered with the unchanged PARAM_VALUE, as
ArduPilot answers it (``AP_Param::set_float`` ignores such a value, then the current value is sent); it is counted.
"""

from __future__ import annotations

import math

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model import limits

REAL32 = m.MAV_PARAM_TYPE_REAL32
PARAM_LIST_GAP = 0.2          # wall seconds: PARAM_REQUEST_LIST answered at most this often (coalesced)


def default_params(flavour: str, sysid: int, failsafe_s: float | None, speed_max: float,
                   speed_up: float = 2.5, speed_down: float = 1.5) -> dict[str, float]:
    """``speed_max`` horizontal, ``speed_up`` / ``speed_down`` vertical, m/s (see :func:`.limits.default_speeds`)."""
    if flavour == "px4":
        return {"MAV_SYS_ID": sysid, "MAV_TYPE": m.MAV_TYPE_QUADROTOR, "SYS_AUTOSTART": 4001,
                "COM_OF_LOSS_T": failsafe_s or 0.0, "COM_OBL_RC_ACT": 0, "MPC_XY_VEL_MAX": speed_max,
                "MPC_Z_VEL_MAX_UP": speed_up, "MPC_Z_VEL_MAX_DN": speed_down, "GF_MAX_HOR_DIST": limits.RADIUS,
                "GF_MAX_VER_DIST": limits.ALT_MAX, "MIS_TAKEOFF_ALT": 2.5, "NAV_ACC_RAD": 2.0}
    return {"SYSID_THISMAV": sysid, "SYSID_MYGCS": 255, "FRAME_CLASS": 1, "FRAME_TYPE": 1,
            "GUID_TIMEOUT": failsafe_s or 0.0, "WPNAV_SPEED": speed_max * 100.0,
            "WPNAV_SPEED_UP": speed_up * 100.0, "WPNAV_SPEED_DN": speed_down * 100.0, "PILOT_SPEED_UP": 250,
            "FENCE_RADIUS": limits.RADIUS, "FENCE_ALT_MAX": limits.ALT_MAX, "FENCE_ALT_MIN": limits.ALT_MIN,
            "ARMING_CHECK": 1, "FS_GCS_ENABLE": 0, "RTL_ALT": 1500}


class Params:
    def __init__(self, values: dict[str, float]):
        self.values = dict(values)
        self.names = list(values)          # the index order
        self.sets = 0
        self.sets_not_finite = 0           # refused, answered with the unchanged value
        self.sets_unknown = 0              # no such parameter: ignored, as the autopilots do

    def _value(self, name: str):
        return m.MAVLink_param_value_message(name.encode(), float(self.values[name]), REAL32, len(self.names),
                                             self.names.index(name))

    def request_list(self, msg) -> list:
        return [self._value(name) for name in self.names]

    def request_read(self, msg) -> list:
        if msg.param_index >= 0:
            return [self._value(self.names[msg.param_index])] if msg.param_index < len(self.names) else []
        name = _name(msg.param_id)
        return [self._value(name)] if name in self.values else []

    def set(self, msg) -> list:
        """An unknown name is ignored, as the autopilots do (the GCS times out); a known one is set and echoed; a
        non-finite value leaves it as it was, and the unchanged value is echoed (ArduPilot)."""
        name = _name(msg.param_id)
        if name not in self.values:
            self.sets_unknown += 1
            return []
        if not math.isfinite(msg.param_value):
            self.sets_not_finite += 1
            return [self._value(name)]
        self.values[name] = float(msg.param_value)
        self.sets += 1
        return [self._value(name)]


def register(dispatch, vehicle) -> None:
    """PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET, answered with PARAM_VALUE (``vehicle.send``)."""
    params = vehicle.params
    list_wall = -math.inf        # wall time of the last PARAM_REQUEST_LIST answered

    def reply(replies) -> None:
        for r in replies:
            vehicle.send(r)
            vehicle.counts["params_sent"] += 1

    def request_list(stamp: float, msg) -> None:
        # One request is answered with every parameter: a flood of requests would be amplified that many times
        # (found by bench load). A request within PARAM_LIST_GAP of the last answered one is covered by that
        # answer and coalesced, as an autopilot restarts its one param stream.
        nonlocal list_wall
        if stamp < list_wall + PARAM_LIST_GAP:
            vehicle.counts["param_lists_coalesced"] += 1
            return
        list_wall = stamp
        reply(params.request_list(msg))

    def set_(_stamp: float, msg) -> None:
        replies = params.set(msg)
        # In effect before the echo says so.
        vehicle.offboard.limits = limits.from_params(vehicle.cfg.autopilot, params.values)
        reply(replies)

    dispatch.register("PARAM_REQUEST_LIST", request_list)
    dispatch.register("PARAM_REQUEST_READ", lambda _stamp, msg: reply(params.request_read(msg)))
    dispatch.register("PARAM_SET", set_)


def _name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.rstrip("\x00")
