"""The vehicle stub as an ArduPilot- or PX4-flavoured autopilot: mode numbering, PX4's OFFBOARD rule, type_masks,
geodetic telemetry, streams, parameters and missions; capability by capability, then once over a socket."""

from __future__ import annotations

import math
import socket
import threading
import time
from types import SimpleNamespace

import pytest

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.scenario import load_scenario
from tests.vehicle_thread import offline, wire
from vehicle_sim import mission, setpoints, telemetry
from vehicle_sim.action import Action
from vehicle_sim.modes import ARDUPILOT, PX4
from vehicle_sim.params import Params, default_params
from vehicle_sim.runtime import Vehicle, VehicleConfig
from vehicle_sim.telemetry import Home


def _command(cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return m.MAVLink_command_long_message(1, 1, cmd, 0, *p)


def test_px4_do_set_mode_reads_main_mode_from_param2_and_heartbeat_packs_it_in_bits_16_to_23():
    streaming = [False]
    a = Action(PX4, lambda: streaming[0])
    a.command_long(_command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    offboard = _command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
    assert a.command_long(offboard).result == m.MAV_RESULT_DENIED         # no setpoints streaming
    assert a.mode_name == "POSCTL"
    streaming[0] = True
    out = a.command_long(offboard)
    assert out.result == m.MAV_RESULT_ACCEPTED and out.entered_offboard and a.offboard
    hb = telemetry.heartbeat(a)
    assert hb.custom_mode == 6 << 16 == 393216 and hb.autopilot == m.MAV_AUTOPILOT_PX4
    assert hb.type == m.MAV_TYPE_QUADROTOR
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    # AUTO.LOITER is main 4, sub 3 (param3).
    a.command_long(_command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3))
    assert a.mode_name == "AUTO.LOITER" and a.custom_mode == (4 << 16) | (3 << 24)


def test_commands_with_nan_or_infinite_params_are_denied_not_raised():
    a = Action(PX4)
    attitude = m.MAVLINK_MSG_ID_ATTITUDE
    for cmd, params in ((m.MAV_CMD_DO_SET_MODE, (1, math.nan)), (m.MAV_CMD_DO_SET_MODE, (math.inf, 6)),
                        (m.MAV_CMD_SET_MESSAGE_INTERVAL, (math.nan, 1000)),
                        (m.MAV_CMD_SET_MESSAGE_INTERVAL, (attitude, math.nan)),
                        (m.MAV_CMD_SET_MESSAGE_INTERVAL, (attitude, math.inf)),
                        (m.MAV_CMD_REQUEST_MESSAGE, (math.inf,))):
        assert a.command_long(_command(cmd, *params)).result == m.MAV_RESULT_DENIED, (cmd, params)
    assert a.mode_name == "POSCTL"


def test_ardupilot_guided_is_custom_mode_4_and_needs_no_stream():
    a = Action(ARDUPILOT, lambda: False)
    out = a.command_long(_command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    assert out.result == m.MAV_RESULT_ACCEPTED and a.mode_name == "GUIDED"
    assert not a.offboard                                  # disarmed: setpoints still not obeyed
    a.command_long(_command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert a.offboard
    hb = telemetry.heartbeat(a)
    assert hb.custom_mode == 4 and hb.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA


def _sp(mask, frame=m.MAV_FRAME_LOCAL_NED, v=(1.0, 0.0, 0.0), yaw=0.5, yaw_rate=0.25):
    return m.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, 5, 5, 5, *v, 0, 0, 0, yaw,
                                                           yaw_rate)


def test_type_masks_velocity_alone_with_yaw_or_with_yaw_rate_fly_and_position_or_acceleration_are_rejected():
    vel = setpoints.read(_sp(3527), 0.0)
    assert vel.velocity_ned == (1.0, 0.0, 0.0) and vel.yaw is None and vel.yaw_rate is None
    with_yaw = setpoints.read(_sp(2503), 0.0)              # MAVSDK set_velocity_ned: yaw used
    assert with_yaw.yaw == 0.5 and with_yaw.yaw_rate is None
    with_rate = setpoints.read(_sp(1479), 0.0)             # yaw rate used
    assert with_rate.yaw is None and with_rate.yaw_rate == 0.25
    assert setpoints.read(_sp(0b110111111000), 0.0) == "position"     # position only
    assert setpoints.read(_sp(0), 0.0) == "position"                 # everything used: position + velocity
    assert setpoints.read(_sp(0b110000111111), 0.0) == "acceleration"
    assert setpoints.read(_sp(0b110111100111), 0.0) == "no_velocity"  # vz used, vx/vy ignored
    assert setpoints.read(_sp(3527, frame=m.MAV_FRAME_GLOBAL_INT), 0.0) == "frame"
    assert setpoints.read(_sp(3527, v=(math.nan, 0, 0)), 0.0) == "not_finite"
    # Body frame: forward 1 m/s with the nose east (yaw 90 deg) is 1 m/s east.
    body = setpoints.read(_sp(3527, frame=m.MAV_FRAME_BODY_NED), math.pi / 2)
    assert body.velocity_ned == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)


def test_geodetic_position_from_home_by_flat_earth_metres_per_degree():
    r = telemetry.EARTH_RADIUS
    one_deg = r * math.pi / 180                               # 111319.49 m of latitude per degree
    assert Home(0.0, 0.0, 100.0).geodetic((one_deg, 0.0, 5.0)) == pytest.approx((1.0, 0.0, 105.0))
    assert Home(60.0, 10.0, 0.0).geodetic((0.0, one_deg / 2, 0.0)) == pytest.approx((60.0, 11.0, 0.0))  # cos 60
    g = telemetry.global_position(1234, Home(47.0, 8.0, 400.0), (one_deg / 1000, 0.0, 20.0), (3.0, -2.0, 1.0),
                                  math.pi / 2)
    assert (g.lat, g.lon, g.alt, g.relative_alt) == (470010000, 80000000, 420000, 20000)
    assert (g.vx, g.vy, g.vz, g.hdg) == (300, -200, -100, 9000)     # cm/s NED; z up 1 m/s is vz = -100
    h = telemetry.home_position(Home(47.0, 8.0, 400.0))
    assert (h.latitude, h.longitude, h.altitude, h.x, h.y, h.z) == (470000000, 80000000, 400000, 0, 0, 0)


def test_request_data_stream_groups_and_stop():
    pos = telemetry.data_stream_rates(m.MAV_DATA_STREAM_POSITION, 10, True)
    assert pos == {m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0}
    off = telemetry.data_stream_rates(m.MAV_DATA_STREAM_ALL, 10, False)
    assert set(off) >= {m.MAVLINK_MSG_ID_ATTITUDE, m.MAVLINK_MSG_ID_SYS_STATUS, m.MAVLINK_MSG_ID_GPS_RAW_INT}
    assert set(off.values()) == {0.0}
    assert telemetry.data_stream_rates(m.MAV_DATA_STREAM_RC_CHANNELS, 5, True) == {}
    # Capped: a GCS asking for 65535 Hz gets 50 Hz.
    assert set(telemetry.data_stream_rates(m.MAV_DATA_STREAM_EXTRA1, 65535, True).values()) == {50.0}
    a = Action(ARDUPILOT)
    out = a.command_long(_command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 1))   # 1 µs
    assert out.result == m.MAV_RESULT_ACCEPTED and out.interval == (m.MAVLINK_MSG_ID_ATTITUDE, 50.0)


def test_params_list_read_set_and_mission_count_zero():
    p = Params(default_params("ardupilot", 1, 3.0, 10.0))
    values = p.request_list(None)
    assert [v.param_index for v in values] == list(range(len(values))) and values[0].param_count == len(values)
    by_name = {v.param_id: v.param_value for v in values}
    assert by_name["SYSID_THISMAV"] == 1 and by_name["GUID_TIMEOUT"] == 3.0 and by_name["WPNAV_SPEED"] == 1000.0
    read = p.request_read(SimpleNamespace(param_index=-1, param_id=b"GUID_TIMEOUT"))
    assert len(read) == 1 and read[0].param_value == 3.0
    assert p.request_read(SimpleNamespace(param_index=len(values), param_id=b"")) == []
    assert p.set(SimpleNamespace(param_id="NO_SUCH", param_value=1.0)) == []
    # A non-finite value changes nothing and is answered with the unchanged value (ArduPilot's set_float ignores
    # it, then sends the current value); counted, never silent.
    for bad in (math.nan, math.inf, -math.inf):
        (echo,) = p.set(SimpleNamespace(param_id="RTL_ALT", param_value=bad))
        assert echo.param_id == "RTL_ALT" and echo.param_value == 1500.0 and p.values["RTL_ALT"] == 1500
    assert p.sets_not_finite == 3 and p.sets_unknown == 1 and p.sets == 0
    assert p.set(SimpleNamespace(param_id="RTL_ALT", param_value=2000.0))[0].param_value == 2000.0
    px4 = default_params("px4", 1, None, 10.0)
    assert px4["MAV_SYS_ID"] == 1 and px4["MPC_XY_VEL_MAX"] == 10.0
    req = m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_FENCE)
    req._header = SimpleNamespace(srcSystem=255, srcComponent=190)
    (count,) = mission.Missions().request_list(0.0, req)
    assert count.count == 0 and count.mission_type == m.MAV_MISSION_TYPE_FENCE and count.target_system == 255


def test_streams_go_at_their_rates_on_a_fake_clock_none_faster_none_slower():
    """Ten fake wall seconds ticked at 1 ms: each stream sends rate x 10 s messages exactly (its first at once);
    a changed rate counts from the change on; a stopped group is silent."""
    wall = [1000.0]
    with offline("realistic", wall_now=lambda: wall[0], failsafe_timeout=None) as v:
        v.dispatch(wall[0], wire(_command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 50_000)))
        v.dispatch(wall[0], wire(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_POSITION, 0, 0)))
        v.sent.clear()
        for i in range(10_000):
            wall[0] = 1000.0 + i / 1000
            if i == 5000:       # ATTITUDE back to its default rate (interval 0), 4 Hz, at 5 s
                v.dispatch(wall[0], wire(_command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 0)))
            v._timers(wall[0])
    kinds = [s.get_type() for s in v.sent]
    # 20 Hz x 5 s, then 4 Hz x 5 s; 1 Hz x 10 s; HOME_POSITION 0.2 Hz x 10 s; the POSITION group stopped.
    assert kinds.count("ATTITUDE") == 100 + 20
    assert kinds.count("COMMAND_ACK") == 1
    for one_hz in ("HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE", "MISSION_CURRENT"):
        assert kinds.count(one_hz) == 10, one_hz
    assert kinds.count("HOME_POSITION") == 2
    assert kinds.count("GLOBAL_POSITION_INT") == kinds.count("LOCAL_POSITION_NED") == 0
    assert len(kinds) == 120 + 1 + 50 + 2


@pytest.mark.timeout(30)
def test_stub_over_a_socket_answers_requests_and_honours_stream_rates():
    sc = load_scenario("realistic")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    veh = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}", autopilot="ardupilot",
                                                       failsafe_timeout=None))
    thread = threading.Thread(target=veh.run, daemon=True)
    thread.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.settimeout(0.1)
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = m.MAVLink(None)

    def send(msg):
        gcs.sendto(msg.pack(mav), ("127.0.0.1", port))

    def collect(seconds):
        got = []
        end = time.time() + seconds
        while time.time() < end:
            try:
                got += rx.parse_buffer(gcs.recv(65535)) or []
            except TimeoutError:
                pass
        return got

    try:
        send(_command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        send(_command(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1))
        send(m.MAVLink_command_int_message(1, 1, 0, m.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        send(m.MAVLink_mission_request_list_message(1, 1, m.MAV_MISSION_TYPE_MISSION))
        send(m.MAVLink_param_request_read_message(1, 1, b"FRAME_CLASS", -1))
        first = time.time()    # the vehicle sends nothing to us before our first datagram: we are no peer
        send(_command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 50_000))     # 20 Hz
        send(m.MAVLink_request_data_stream_message(1, 1, m.MAV_DATA_STREAM_POSITION, 0, 0))    # stop
        got = collect(1.6)     # > 1 s: the 1 Hz streams' first sends went out before we were a peer
        span = time.time() - first
    finally:
        veh.stop_requested = True
        thread.join(5)
        gcs.close()
    kinds = [g.get_type() for g in got]
    assert kinds.count("AUTOPILOT_VERSION") == 2
    assert "HOME_POSITION" in kinds and "EXTENDED_SYS_STATE" in kinds and "GPS_RAW_INT" in kinds
    assert [g.count for g in got if g.get_type() == "MISSION_COUNT"] == [0]
    assert [(g.param_id, g.param_value) for g in got if g.get_type() == "PARAM_VALUE"] == [("FRAME_CLASS", 1.0)]
    acks = {g.command: g.result for g in got if g.get_type() == "COMMAND_ACK"}
    assert acks[m.MAV_CMD_SET_MESSAGE_INTERVAL] == m.MAV_RESULT_ACCEPTED
    assert acks[m.MAV_CMD_GET_HOME_POSITION] == m.MAV_RESULT_ACCEPTED     # asked by COMMAND_INT
    # 20 Hz over the ~1.6 s window, against the default 4 Hz. Above: a stream's next send is due 1/rate after its
    # last slot or later (runtime._timers), so a window of `span` s holds at most 20 span + 2 of them, however the
    # machine runs, and one more at the old rate before the request was read; a flood would cross it. Below, half
    # the 32: a loaded machine wakes the vehicle late and late slots are not made up. (The exact counts are the
    # fake-clock test's above.) The stopped POSITION group is silent after the first report (sent to greet the new
    # peer before the request was read).
    assert 16 <= kinds.count("ATTITUDE") <= 20 * span + 3
    assert kinds.count("GLOBAL_POSITION_INT") <= 1
    status = next(g for g in got if g.get_type() == "SYS_STATUS")
    gps = m.MAV_SYS_STATUS_SENSOR_GPS
    assert status.onboard_control_sensors_present & gps and status.onboard_control_sensors_health & gps
    assert not thread.is_alive()
