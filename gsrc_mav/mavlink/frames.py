"""The MAVLink boundary: paper frame (z up) <-> MAV_FRAME_LOCAL_NED, and the C&C message (docs/design.md §2, §4).

Conversions happen here and nowhere else.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks the MAVLink 2 dialect from this

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

# ArduPilot's documented velocity-only mask: ignore position, acceleration, yaw and yaw rate (0b110111000111).
VELOCITY_TYPE_MASK = 3527
CC_MESSAGE_IDS = (mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                  mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT)


def paper_to_ned(v) -> tuple[float, float, float]:
    """x north = paper x, y east = paper y, z down = -paper z."""
    return float(v[0]), float(v[1]), -float(v[2])


def ned_to_paper(v) -> np.ndarray:
    return np.array([float(v[0]), float(v[1]), -float(v[2])])


def cc_message(velocity_paper, time_boot_ms: int, target_system: int = 1, target_component: int = 1):
    """m_i as SET_POSITION_TARGET_LOCAL_NED, velocity only, stamped with its generation time."""
    vx, vy, vz = paper_to_ned(velocity_paper)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms, target_system, target_component, mavlink2.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK,
        0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0)
