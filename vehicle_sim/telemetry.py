"""The telemetry capability: HEARTBEAT (armed state, mode), SYS_STATUS, LOCAL_POSITION_NED, AUTOPILOT_VERSION."""

from __future__ import annotations

from gsrc_mav.mavlink_frames import mavlink2 as m, paper_to_ned

from .action import Action

SOFTWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | m.FIRMWARE_VERSION_TYPE_DEV   # gsrc-mav 0.1.0, dev
CAPABILITIES = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
UID = 0x67737263_00000001   # "gsrc", vehicle 1


def heartbeat(action: Action):
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
    if action.armed:
        base |= m.MAV_MODE_FLAG_SAFETY_ARMED
    if action.mode_name == action.flavour.offboard_mode:
        base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
    status = m.MAV_STATE_ACTIVE if action.armed else m.MAV_STATE_STANDBY
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, action.flavour.autopilot, base, action.custom_mode,
                                       status, 3)


def sys_status(drop_rate_comm: int = 0, errors_comm: int = 0):
    sensors = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_GPS)
    return m.MAVLink_sys_status_message(sensors, sensors, sensors, 100, 12600, 0, 100, drop_rate_comm,
                                        min(errors_comm, 65535), 0, 0, 0, 0)


def local_position(time_boot_ms: int, position_paper, velocity_paper):
    x, y, z = paper_to_ned(position_paper)
    vx, vy, vz = paper_to_ned(velocity_paper)
    return m.MAVLink_local_position_ned_message(time_boot_ms & 0xFFFFFFFF, x, y, z, vx, vy, vz)


def autopilot_version():
    return m.MAVLink_autopilot_version_message(CAPABILITIES, SOFTWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                               0, 0, UID)
