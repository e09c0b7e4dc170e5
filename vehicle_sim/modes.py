"""Flight-mode numbering of the two autopilots the stub can pose as (HEARTBEAT.custom_mode, MAV_CMD_DO_SET_MODE),
and the few rules in which they differ."""

from __future__ import annotations

from dataclasses import dataclass

from gsrc_mav.mavlink.frames import mavlink2


def _px4(main: int, sub: int = 0) -> int:
    # PX4 packs custom_mode as {uint16 reserved, uint8 main_mode, uint8 sub_mode}, little-endian.
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavour:
    name: str
    autopilot: int                  # MAV_AUTOPILOT_*
    modes: dict[str, int]           # mode name -> custom_mode
    offboard_mode: str              # the mode in which velocity setpoints are obeyed
    initial_mode: str
    mission_mode: str               # the mode that flies the uploaded mission (AUTO)
    first_item: int                 # the mission's first item flown: ArduPilot keeps home at seq 0
    # ArduPilot's mission upload (MissionItemProtocol): each item written into the mission as it arrives (the
    # mission truncated to the count first), and an item out of sequence answered MISSION_ACK INVALID_SEQUENCE.
    # Otherwise the new mission replaces the old on completion, and the wanted item is requested again.
    mission_in_place: bool = False
    # PX4 enters OFFBOARD only while setpoints stream (at >= 2 Hz); ArduPilot enters GUIDED at any time.
    offboard_needs_stream: bool = False
    # MAV_CMD_DO_SET_MODE: ArduPilot reads param2 as the whole custom_mode, PX4 as main mode with param3 sub mode.
    split_mode_params: bool = False

    def mode_name(self, custom_mode: int) -> str | None:
        for name, number in self.modes.items():
            if number == custom_mode:
                return name
        return None

    def custom_mode_of_command(self, param2: float, param3: float) -> int:
        """custom_mode named by MAV_CMD_DO_SET_MODE's param2 (and param3 for PX4)."""
        if self.split_mode_params:
            return _px4(int(param2) & 0xFF, int(param3) & 0xFF)
        return int(param2)


ARDUPILOT = Flavour(
    "ardupilot", mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
    # ArduCopter's mode numbers (a subset): GUIDED = 4 is the one that takes SET_POSITION_TARGET_*.
    {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
     "BRAKE": 17},
    offboard_mode="GUIDED", initial_mode="STABILIZE", mission_mode="AUTO", first_item=1,
    mission_in_place=True)

PX4 = Flavour(
    "px4", mavlink2.MAV_AUTOPILOT_PX4,
    {"MANUAL": _px4(1), "ALTCTL": _px4(2), "POSCTL": _px4(3), "AUTO.LOITER": _px4(4, 3), "AUTO.RTL": _px4(4, 5),
     "AUTO.LAND": _px4(4, 6), "AUTO.TAKEOFF": _px4(4, 2),
     "AUTO.MISSION": _px4(4, 4), "OFFBOARD": _px4(6), "STABILIZED": _px4(7)},
    offboard_mode="OFFBOARD", initial_mode="POSCTL", mission_mode="AUTO.MISSION", first_item=0,
    offboard_needs_stream=True, split_mode_params=True)

FLAVOURS = {f.name: f for f in (ARDUPILOT, PX4)}
