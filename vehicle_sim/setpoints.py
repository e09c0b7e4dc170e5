"""Reading SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT the way ArduCopter's GUIDED and PX4's OFFBOARD do, for the
part the model flies: velocity.

type_mask bits (POSITION_TARGET_TYPEMASK) say which fields to *ignore*: 0-2 position, 3-5 velocity,
6-8 acceleration, 10 yaw, 11 yaw rate. Accepted:

- velocity only (ArduPilot's documented 3527 = 0b110111000111, the BS's),
- velocity + yaw (2503, what MAVSDK's ``set_velocity_ned`` sends) and velocity + yaw rate (1479, MAVSDK's
  ``set_velocity_body``): the velocity drives the model, the yaw or yaw rate only the reported heading,
- in MAV_FRAME_LOCAL_NED or LOCAL_OFFSET_NED (velocity is the same in both), BODY_NED or BODY_OFFSET_NED (the
  velocity is rotated by the current yaw), and for _GLOBAL_INT the three global frames (its vx, vy, vz are NED).

Rejected explicitly and counted by reason (the stub models velocity commands only, and a real autopilot sends no
ACK for these messages): position targets, with or without velocity (``position``), acceleration targets
(``acceleration``), other frames (``frame``), non-finite numbers (``not_finite``), and masks that use nothing
(``no_velocity``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gsrc_mav.mavlink.frames import mavlink2 as m

POS_IGNORED = 0b000000111
VEL_IGNORED = 0b000111000
ACC_IGNORED = 0b111000000
YAW_IGNORED = 1 << 10
YAW_RATE_IGNORED = 1 << 11

LOCAL_FRAMES = (m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_LOCAL_OFFSET_NED)
BODY_FRAMES = (m.MAV_FRAME_BODY_NED, m.MAV_FRAME_BODY_OFFSET_NED)
GLOBAL_FRAMES = (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
REASONS = ("position", "acceleration", "frame", "not_finite", "no_velocity")


@dataclass(frozen=True)
class Setpoint:
    velocity_ned: tuple[float, float, float]
    yaw: float | None          # rad, when the mask uses it
    yaw_rate: float | None     # rad/s, when the mask uses it


def read(msg, yaw_now: float) -> Setpoint | str:
    """The setpoint of ``msg``, or the reason (one of REASONS) it is rejected."""
    mask = msg.type_mask
    local = msg.get_type().endswith("LOCAL_NED")
    frame = msg.coordinate_frame
    if (mask & POS_IGNORED) != POS_IGNORED:
        return "position"
    if (mask & ACC_IGNORED) != ACC_IGNORED:
        return "acceleration"
    if mask & VEL_IGNORED:
        return "no_velocity"    # velocity ignored (all or some axes): nothing the model can fly
    if not (frame in LOCAL_FRAMES + BODY_FRAMES if local else frame in GLOBAL_FRAMES):
        return "frame"
    v = (float(msg.vx), float(msg.vy), float(msg.vz))
    yaw = None if mask & YAW_IGNORED else float(msg.yaw)
    rate = None if mask & YAW_RATE_IGNORED else float(msg.yaw_rate)
    if not all(math.isfinite(x) for x in v + tuple(a for a in (yaw, rate) if a is not None)):
        return "not_finite"
    if local and frame in BODY_FRAMES:
        c, s = math.cos(yaw_now), math.sin(yaw_now)
        v = (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
    return Setpoint(v, yaw, rate)


def register(dispatch, vehicle) -> None:
    """Both setpoint messages go to ``vehicle.setpoint``, which reads them with :func:`read` on the shared clock."""
    dispatch.register("SET_POSITION_TARGET_LOCAL_NED", vehicle.setpoint)
    dispatch.register("SET_POSITION_TARGET_GLOBAL_INT", vehicle.setpoint)
