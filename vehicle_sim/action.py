"""The action capability: arm/disarm, flight modes, takeoff and message requests, each answered with COMMAND_ACK
the way ArduPilot (or PX4) answers its GCS."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

from gsrc_mav.mavlink.frames import mavlink2 as m

from .dispatch import Listeners
from .modes import Flavour
from .telemetry import DEFAULT_RATES, MAX_STREAM_HZ, REQUESTABLE

ACCEPTED = m.MAV_RESULT_ACCEPTED
DENIED = m.MAV_RESULT_DENIED
UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED
FAILED = m.MAV_RESULT_FAILED

# MAV_CMD_SET_MESSAGE_INTERVAL may change these streams' wall rates (Hz); others are refused.
STREAMS = tuple(DEFAULT_RATES)


@dataclass
class Outcome:
    """What one command did: the ACK's result, and what the runtime must do next."""

    command: int
    result: int
    send: list[int] = field(default_factory=list)       # message ids to send once now
    interval: tuple[int, float] | None = None            # (message id, Hz; 0 stops it)
    hold_reason: str | None = None                       # stop executing setpoints (disarm, mode change)
    entered_offboard: bool = False                       # the mode became GUIDED/OFFBOARD (armed or not)


class Action:
    """Armed state and flight mode; validates every command before it changes anything."""

    def __init__(self, flavour: Flavour, setpoints_streaming=lambda: True):
        self.flavour = flavour
        self.setpoints_streaming = setpoints_streaming   # () -> bool: PX4's OFFBOARD entry condition
        self.armed = False
        self.custom_mode = flavour.modes[flavour.initial_mode]
        self.takeoff_altitude: float | None = None
        self.acks = 0
        # Told (no arguments) after every accepted arm, disarm or mode change (AUTO starts so, vehicle_sim/auto.py).
        self.listeners = Listeners()

    @property
    def mode_name(self) -> str:
        return self.flavour.mode_name(self.custom_mode) or str(self.custom_mode)

    @property
    def auto(self) -> bool:
        """The mission is flown only armed and in AUTO (PX4: AUTO.MISSION)."""
        return self.armed and self.mode_name == self.flavour.mission_mode

    def landed(self) -> None:
        """A mission's landing touched down: the autopilots disarm then."""
        self.armed = False
        self.listeners.notify()

    @property
    def offboard(self) -> bool:
        """Velocity setpoints are obeyed only armed and in GUIDED (ArduPilot) / OFFBOARD (PX4)."""
        return self.armed and self.mode_name == self.flavour.offboard_mode

    def command_long(self, msg) -> Outcome:
        cmd = msg.command
        handler = {
            m.MAV_CMD_COMPONENT_ARM_DISARM: self._arm,
            m.MAV_CMD_DO_SET_MODE: self._set_mode_cmd,
            m.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            m.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._capabilities,
            m.MAV_CMD_SET_MESSAGE_INTERVAL: self._interval,
            m.MAV_CMD_GET_HOME_POSITION: self._home,
        }.get(cmd)
        try:
            out = handler(msg) if handler else Outcome(cmd, UNSUPPORTED)
        except (ValueError, OverflowError):     # int() of a NaN or infinite param: refused, never raised
            out = Outcome(cmd, DENIED)
        self.acks += 1
        if out.result == ACCEPTED and cmd in (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE):
            self.listeners.notify()
        return out

    def set_mode_message(self, msg) -> Outcome:
        """The legacy SET_MODE message (pymavlink's set_mode); ArduPilot acks it with command = its message id."""
        out = self._change_mode(m.MAVLINK_MSG_ID_SET_MODE, msg.base_mode, msg.custom_mode)
        self.acks += 1
        if out.result == ACCEPTED:
            self.listeners.notify()
        return out

    # ---- handlers --------------------------------------------------------------------------------------
    def _arm(self, msg) -> Outcome:
        cmd = m.MAV_CMD_COMPONENT_ARM_DISARM
        if msg.param1 == 1.0:
            self.armed = True
            return Outcome(cmd, ACCEPTED)
        if msg.param1 == 0.0:
            was = self.armed
            self.armed = False
            return Outcome(cmd, ACCEPTED, hold_reason="disarm" if was else None)
        return Outcome(cmd, DENIED)

    def _set_mode_cmd(self, msg) -> Outcome:
        custom = self.flavour.custom_mode_of_command(msg.param2, msg.param3)
        return self._change_mode(m.MAV_CMD_DO_SET_MODE, int(msg.param1), custom)

    def _change_mode(self, command: int, base_mode: int, custom_mode: int) -> Outcome:
        if not base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(command, UNSUPPORTED)   # only custom (autopilot) modes are modelled
        name = self.flavour.mode_name(custom_mode)
        if name is None:
            return Outcome(command, DENIED)
        if name == self.flavour.offboard_mode and self.flavour.offboard_needs_stream \
                and not self.setpoints_streaming() and self.mode_name != name:
            return Outcome(command, DENIED)   # PX4: "offboard control signal lost", no setpoints streaming
        # Leaving GUIDED/OFFBOARD or AUTO while armed stops what was flown there; into AUTO, the mission's first
        # leg replaces it (vehicle_sim/auto.py).
        leaving = (self.offboard or self.auto) and name != self.mode_name and name != self.flavour.mission_mode
        entering = name == self.flavour.offboard_mode and self.mode_name != name
        self.custom_mode = custom_mode
        return Outcome(command, ACCEPTED, hold_reason="mode_change" if leaving else None,
                       entered_offboard=entering)

    def _takeoff(self, msg) -> Outcome:
        # ArduPilot refuses a takeoff unless armed in GUIDED. The stub starts airborne at p_0 (the paper's start),
        # so an accepted takeoff records the altitude and does not climb (issue 5 deepens this).
        if not self.offboard:
            return Outcome(m.MAV_CMD_NAV_TAKEOFF, FAILED)
        self.takeoff_altitude = float(msg.param7)
        return Outcome(m.MAV_CMD_NAV_TAKEOFF, ACCEPTED)

    def _request_message(self, msg) -> Outcome:
        mid = int(msg.param1)
        if mid not in REQUESTABLE:
            return Outcome(m.MAV_CMD_REQUEST_MESSAGE, UNSUPPORTED)
        return Outcome(m.MAV_CMD_REQUEST_MESSAGE, ACCEPTED, send=[mid])

    def _capabilities(self, msg) -> Outcome:
        return Outcome(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, ACCEPTED,
                       send=[m.MAVLINK_MSG_ID_AUTOPILOT_VERSION])

    def _home(self, msg) -> Outcome:
        return Outcome(m.MAV_CMD_GET_HOME_POSITION, ACCEPTED, send=[m.MAVLINK_MSG_ID_HOME_POSITION])

    def _interval(self, msg) -> Outcome:
        mid, us = int(msg.param1), float(msg.param2)
        if not math.isfinite(us):
            return Outcome(m.MAV_CMD_SET_MESSAGE_INTERVAL, DENIED)
        if mid not in STREAMS or us < -1:
            return Outcome(m.MAV_CMD_SET_MESSAGE_INTERVAL, UNSUPPORTED)
        hz = 0.0 if us < 0 else (min(1e6 / us, MAX_STREAM_HZ) if us > 0 else -1.0)   # 0: default rate; -1: stop
        return Outcome(m.MAV_CMD_SET_MESSAGE_INTERVAL, ACCEPTED, interval=(mid, hz))


def as_command_long(msg) -> SimpleNamespace:
    """COMMAND_INT's params 1-4 are COMMAND_LONG's; x, y, z stand in params 5-7 (none of our commands reads them
    as coordinates), so one set of handlers serves both."""
    return SimpleNamespace(command=msg.command, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                           param4=msg.param4, param5=float(msg.x), param6=float(msg.y), param7=float(msg.z))


def register(dispatch, vehicle) -> None:
    """COMMAND_LONG, COMMAND_INT and SET_MODE, each answered with COMMAND_ACK (``vehicle.ack``)."""
    act = vehicle.action
    dispatch.register("COMMAND_LONG", lambda _stamp, msg: vehicle.ack(msg, act.command_long(msg)))
    dispatch.register("COMMAND_INT", lambda _stamp, msg: vehicle.ack(msg, act.command_long(as_command_long(msg))))
    dispatch.register("SET_MODE", lambda _stamp, msg: vehicle.ack(msg, act.set_mode_message(msg)))
