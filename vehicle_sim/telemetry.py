"""The telemetry capability: the messages a GCS expects of an autopilot (HEARTBEAT, SYS_STATUS, LOCAL_POSITION_NED,
GLOBAL_POSITION_INT, GPS_RAW_INT, ATTITUDE, EXTENDED_SYS_STATE, HOME_POSITION, AUTOPILOT_VERSION) and their rates.

Geodetic positions come from a configured home: the latitude, longitude and altitude (AMSL) of the paper frame's
origin (the BS), with a flat-earth conversion (metres -> degrees), which is exact enough over the disk R = 500 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.mavlink.frames import paper_to_ned

SOFTWARE_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | m.FIRMWARE_VERSION_TYPE_DEV   # gsrc-mav 0.1.0, dev
CAPABILITIES = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
UID_BASE = 0x67737263_00000000   # "gsrc", then the vehicle's system id
GEOFENCE = 1 << 20          # MAV_SYS_STATUS_GEOFENCE (ardupilotmega dialect)
EARTH_RADIUS = 6378137.0    # WGS-84 equatorial radius, m

# Every stream with its default wall rate (Hz). LOCAL_POSITION_NED also goes out at every TTI end.
DEFAULT_RATES = {
    m.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    m.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0,
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
    m.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    m.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    m.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    m.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,     # sent by the mission capability (vehicle.stream_messages)
}
# No stream goes faster, whatever is asked (PX4's GCS link streams at up to 50 Hz): a request for 1 µs intervals
# must not turn the stub into a flood.
MAX_STREAM_HZ = 50.0
# REQUEST_DATA_STREAM's groups, after ArduCopter's (GCS_Mavlink.cpp): the messages of ours each group holds.
DATA_STREAMS = {
    m.MAV_DATA_STREAM_EXTENDED_STATUS: (m.MAVLINK_MSG_ID_SYS_STATUS, m.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, m.MAVLINK_MSG_ID_MISSION_CURRENT),
    m.MAV_DATA_STREAM_POSITION: (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    m.MAV_DATA_STREAM_EXTRA1: (m.MAVLINK_MSG_ID_ATTITUDE,),
}
# What MAV_CMD_REQUEST_MESSAGE answers once.
REQUESTABLE = tuple(DEFAULT_RATES) + (m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)

SENSORS = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_3D_MAG
           | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m.MAV_SYS_STATUS_SENSOR_GPS
           | m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | m.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | m.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | m.MAV_SYS_STATUS_SENSOR_BATTERY)


@dataclass(frozen=True)
class Home:
    """Latitude and longitude (degrees) and altitude (m AMSL) of the paper frame's origin."""

    lat: float = 47.397742     # PX4 SITL's default home (Zurich); ArduPilot SITL's CMAC is -35.363261, 149.165230
    lon: float = 8.545594
    alt: float = 488.0

    def geodetic(self, position_paper) -> tuple[float, float, float]:
        """(lat, lon, alt AMSL) of a paper-frame position (x north, y east, z up); the latitude held within
        [-90, 90] and the longitude wrapped into [-180, 180), so that a home near a pole stays packable."""
        x, y, z = (float(c) for c in position_paper)
        lat = min(90.0, max(-90.0, self.lat + math.degrees(x / EARTH_RADIUS)))
        lon = self.lon + math.degrees(y / (EARTH_RADIUS * max(1e-12, math.cos(math.radians(self.lat)))))
        return lat, (lon + 180.0) % 360.0 - 180.0, self.alt + z

    def local(self, lat: float, lon: float) -> tuple[float, float]:
        """(x north, y east) in metres of a latitude and longitude: :meth:`geodetic`'s inverse (the longitude
        difference taken the short way round)."""
        dlon = (lon - self.lon + 180.0) % 360.0 - 180.0
        return (math.radians(lat - self.lat) * EARTH_RADIUS,
                math.radians(dlon) * EARTH_RADIUS * max(1e-12, math.cos(math.radians(self.lat))))


class Heading:
    """Yaw (rad, from north) as setpoints set it: an absolute yaw, or a yaw rate integrated over time."""

    def __init__(self):
        self.yaw = 0.0
        self.rate = 0.0
        self._t = 0.0

    def at(self, t: float) -> float:
        return _wrap(self.yaw + self.rate * (t - self._t))

    def set(self, t: float, yaw: float | None, rate: float | None) -> None:
        self.yaw, self._t = self.at(t), t
        if yaw is not None:
            self.yaw, self.rate = _wrap(yaw), 0.0
        elif rate is not None:
            self.rate = rate

    def stop(self, t: float) -> None:
        self.set(t, None, 0.0)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def data_stream_rates(stream_id: int, hz: float, start: bool) -> dict[int, float]:
    """REQUEST_DATA_STREAM -> {message id: Hz}; stop (or 0 Hz) sets 0. Unknown groups name no message."""
    groups = DATA_STREAMS.values() if stream_id == m.MAV_DATA_STREAM_ALL else [DATA_STREAMS.get(stream_id, ())]
    rate = min(float(hz), MAX_STREAM_HZ) if start else 0.0
    return {mid: rate for group in groups for mid in group}


def heartbeat(action):
    """From the action capability's armed state and mode."""
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
    if action.armed:
        base |= m.MAV_MODE_FLAG_SAFETY_ARMED
    if action.mode_name == action.flavour.offboard_mode:
        base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
    status = m.MAV_STATE_ACTIVE if action.armed else m.MAV_STATE_STANDBY
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, action.flavour.autopilot, base, action.custom_mode,
                                       status, 3)


def sys_status(drop_rate_comm: int = 0, errors_comm: int = 0):
    """Every sensor present, enabled and healthy; a full 3S battery (12.6 V, 100 %)."""
    # GEOFENCE (ardupilotmega bit 20) healthy though absent, as ArduPilot reports a fence that has not failed;
    # MAVProxy says "fence breach" otherwise.
    return m.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS | GEOFENCE, 100, 12600, 0, 100, drop_rate_comm,
                                        min(errors_comm, 65535), 0, 0, 0, 0)


def local_position(time_boot_ms: int, position_paper, velocity_paper):
    x, y, z = paper_to_ned(position_paper)
    vx, vy, vz = paper_to_ned(velocity_paper)
    return m.MAVLink_local_position_ned_message(time_boot_ms & 0xFFFFFFFF, x, y, z, vx, vy, vz)


def position_report(clock, t: float, position_paper, velocity_paper):
    """The breakpoint report the link proxy draws the channel with (docs/design.md §4): LOCAL_POSITION_NED_COV
    stamped ``time_usec`` = wall µs since the epoch (the shared clock, as time_boot_ms is in ms), the first µs at or
    after ``t``, with the position carried on to that stamp along the velocity (constant until the next breakpoint,
    which has its own report), so stamp, position and velocity give the UAV's path p + v (t' - stamp) exactly to
    float32. Acceleration 0 (the kinematics is piecewise-constant velocity), covariance unknown (NaN first).

    The estimator type is UNKNOWN (0), the last byte on the wire: MAVLink 2 then trims the zero covariance after its
    NaN, a 60 B frame instead of NAIVE's 237 B. The vehicle sends one at every breakpoint and draw instant (tens a
    second), which at 237 B fills a telemetry radio (docs/radio.md, "The stamped reports over a radio")."""
    us = clock.boot_us(t)
    ahead = clock.from_boot_us(us) - t
    p = [float(c) + float(v) * ahead for c, v in zip(position_paper, velocity_paper)]
    x, y, z = paper_to_ned(p)
    vx, vy, vz = paper_to_ned(velocity_paper)
    return m.MAVLink_local_position_ned_cov_message(us, m.MAV_ESTIMATOR_TYPE_UNKNOWN, x, y, z, vx, vy, vz,
                                                    0.0, 0.0, 0.0, [math.nan] + [0.0] * 44)


class DrawInstants:
    """The instants t_{i,k} = (i-1) T + (k-1) T_rep, k = 2..K_max, at which the link proxy may draw repetition k of
    command i (Alg. 3), as a process of the scheduling contract: the vehicle reports its position at each (k = 1 is
    the TTI boundary, reported there), so the proxy draws at the position the vehicle itself had then, whatever the
    telemetry's delay (it waits for that report, emulator/proxy.py)."""

    def __init__(self, tti: float, t_rep: float, k_max: int, n_tti: int, report):
        self.tti, self.t_rep, self.n_tti, self.report = tti, t_rep, n_tti, report
        self.k_top = k_max if t_rep > 0 else 1     # T_rep = 0: every repetition at the TTI boundary
        self.i, self.k = 1, 2

    def next_deadline(self) -> float | None:
        if self.k > self.k_top or self.i > self.n_tti:
            return None
        return (self.i - 1) * self.tti + (self.k - 1) * self.t_rep

    def fire(self, t: float) -> None:
        self.report(t)
        self.k += 1
        if self.k > self.k_top:
            self.i, self.k = self.i + 1, 2


def _cm_s(v: float) -> int:
    return int(max(-32768, min(32767, round(v * 100))))


def _i32(v: float) -> int:
    """An int32 field (degrees * 1e7, mm), saturated: no finite value makes the frame unpackable."""
    return int(max(-2**31, min(2**31 - 1, round(v))))


def global_position(time_boot_ms: int, home: Home, position_paper, velocity_paper, yaw: float):
    lat, lon, alt = home.geodetic(position_paper)
    vx, vy, vz = paper_to_ned(velocity_paper)
    hdg = int(round(math.degrees(yaw) * 100)) % 36000
    return m.MAVLink_global_position_int_message(time_boot_ms & 0xFFFFFFFF, _i32(lat * 1e7), _i32(lon * 1e7),
                                                 _i32(alt * 1000), _i32(float(position_paper[2]) * 1000),
                                                 _cm_s(vx), _cm_s(vy), _cm_s(vz), hdg)


def gps_raw(time_usec: int, home: Home, position_paper, velocity_paper):
    """A 3-D fix with 12 satellites and 1 m accuracy at the true position (no GPS error is modelled)."""
    lat, lon, alt = home.geodetic(position_paper)
    vn, ve = float(velocity_paper[0]), float(velocity_paper[1])
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000 if (vn or ve) else 65535
    return m.MAVLink_gps_raw_int_message(time_usec, m.GPS_FIX_TYPE_3D_FIX, _i32(lat * 1e7), _i32(lon * 1e7),
                                         _i32(alt * 1000), 100, 100,
                                         min(65534, int(round(math.hypot(vn, ve) * 100))), cog, 12)


def attitude(time_boot_ms: int, yaw: float, yaw_rate: float):
    """Level flight (the kinematics has no attitude): roll = pitch = 0, the setpoints' heading."""
    return m.MAVLink_attitude_message(time_boot_ms & 0xFFFFFFFF, 0.0, 0.0, yaw, 0.0, 0.0, yaw_rate)


def extended_sys_state(armed: bool):
    """In the air while armed (the stub starts airborne at p_0), on the ground while disarmed."""
    landed = m.MAV_LANDED_STATE_IN_AIR if armed else m.MAV_LANDED_STATE_ON_GROUND
    return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, landed)


def home_position(home: Home, time_usec: int = 0):
    """Home is the paper frame's origin: local (0, 0, 0), level, approach vector unused."""
    return m.MAVLink_home_position_message(int(round(home.lat * 1e7)), int(round(home.lon * 1e7)),
                                           int(round(home.alt * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                           0.0, 0.0, 0.0, time_usec)


def autopilot_version(sysid: int):
    return m.MAVLink_autopilot_version_message(CAPABILITIES, SOFTWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                               0, 0, UID_BASE | sysid)


def register(dispatch, vehicle) -> None:
    """REQUEST_DATA_STREAM sets the wall rates of its group's streams (``vehicle.rates``)."""
    def request_data_stream(_stamp: float, msg) -> None:
        vehicle.counts["streams_requested"] += 1
        vehicle.rates.update(data_stream_rates(msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop)))

    dispatch.register("REQUEST_DATA_STREAM", request_data_stream)
