"""Hostile values at the vehicle stub: no finite value crashes it, what it flies is bounded as an autopilot bounds
it (speed limits and a fence in the autopilot's own parameters), every frame it sends packs, every failure is
counted, and an exception that escapes still leaves a summary marked partial with the error."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest

from gsrc_mav.benchmarks.harness import free_port
from gsrc_mav.mavlink.endpoint import MavEndpoint
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.limits import Limits, bound_velocity, exit_time
from gsrc_mav.model.receiver import Receiver
from gsrc_mav.model.scenario import load_scenario
from vehicle_sim.runtime import Vehicle, VehicleConfig
from vehicle_sim.telemetry import EARTH_RADIUS, Home

WAIT = 10.0          # wall seconds to wait for something that must come (a hang, not a slow machine)
HOME = Home()


@pytest.mark.parametrize("name", ["paper", "realistic"])
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_default_limits_leave_every_builtin_scenarios_actions_unclamped(name, autopilot):
    sc = load_scenario(name)
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{free_port()}", autopilot=autopilot))
    try:
        lim = v.offboard.limits
        a = sc.actions
        assert lim.speed_xy == pytest.approx(math.hypot(max(map(abs, a.vx)), max(map(abs, a.vy))), rel=1e-12)
        for vx in a.vx:
            for vy in a.vy:
                for vz in a.vz:
                    out, clamped = bound_velocity((vx, vy, vz), lim)
                    assert not clamped and out == (vx, vy, vz)
        # The UAV cannot reach the envelope in a run: 7071 m/s x N_TTI T from p_0 is ~0.8 km, the fence 100 km.
        reach = lim.speed_xy * sc.timing.n_tti * sc.timing.tti + float(np.linalg.norm(sc.trajectory.p0))
        assert reach < 0.01 * lim.radius
    finally:
        v.endpoint.close()
    if name == "paper" and autopilot == "ardupilot":
        assert v.params.values["WPNAV_SPEED"] == pytest.approx(100 * 5000 * math.sqrt(2))   # cm/s


def test_a_huge_velocity_is_flown_at_the_limit_in_its_direction():
    lim = Limits(speed_xy=5000 * math.sqrt(2), speed_up=2.5, speed_down=1.5)
    out, clamped = bound_velocity((1e38, -1e38, 0.0), lim)
    assert clamped and out == pytest.approx((5000.0, -5000.0, 0.0), rel=1e-12)      # (1, -1)/sqrt 2 * 7071
    out, clamped = bound_velocity((3.0, 4.0, 1e30), lim)
    assert clamped and out == (3.0, 4.0, 2.5)                                        # up at WPNAV_SPEED_UP
    assert bound_velocity((0.0, 0.0, -1e30), lim)[0] == (0.0, 0.0, -1.5)             # down at WPNAV_SPEED_DN


def test_fence_exit_time_by_hand():
    lim = Limits(speed_xy=1e4, speed_up=1e4, speed_down=1e4, radius=1000.0, alt_max=100.0, alt_min=-10.0)
    # From the origin along +x at 100 m/s: the circle of 1000 m at s = 10; up at 2 m/s from 20 m: 100 m at s = 40.
    assert exit_time((0.0, 0.0, 20.0), (100.0, 0.0, 0.0), lim) == pytest.approx(10.0)
    assert exit_time((0.0, 0.0, 20.0), (0.0, 0.0, 2.0), lim) == pytest.approx(40.0)
    assert exit_time((0.0, 0.0, 20.0), (0.0, 0.0, -3.0), lim) == pytest.approx(10.0)  # down to -10 m
    # From (600, 0) along +y at 100 m/s: 600^2 + (100 s)^2 = 1000^2, s = 8.
    assert exit_time((600.0, 0.0, 20.0), (0.0, 100.0, 0.0), lim) == pytest.approx(8.0)
    assert exit_time((600.0, 0.0, 20.0), (0.0, 0.0, 0.0), lim) is None                # hovering never leaves
    assert exit_time((2000.0, 0.0, 20.0), (1.0, 0.0, 0.0), lim) == 0.0                # outside, heading out
    assert exit_time((2000.0, 0.0, 20.0), (-1.0, 0.0, 0.0), lim) is None              # outside, heading back


def test_the_uav_stops_at_the_fence_and_flies_again_when_led_back_inside():
    sc = load_scenario("paper", ["queue.budget=false"])
    lim = Limits(speed_xy=1e4, speed_up=3.0, speed_down=3.0, radius=200.0)
    o = Receiver(sc, sc.scheme("vaqom"), (0.0, 0.0, 20.0), limits=lim)
    o.setpoint((1000.0, 0.0, 0.0), 0.0, 0.0)          # budget-free (queue.budget=false): flies until stopped
    assert o.next_deadline() == pytest.approx(0.2)       # 200 m at 1000 m/s
    o.advance(1.0)
    assert o.fence_stops == 1 and o.position.tolist() == pytest.approx([200.0, 0.0, 20.0])
    assert o.velocity.tolist() == [0.0, 0.0, 0.0] and o.next_deadline() is None
    o.setpoint((1000.0, 0.0, 0.0), 1.0, 1.0)          # outward from the edge: stopped at once
    o.advance(2.0)
    assert o.fence_stops == 2 and o.position.tolist() == pytest.approx([200.0, 0.0, 20.0])
    o.setpoint((-100.0, 0.0, 0.0), 2.0, 2.0)          # back inside: flown
    o.advance(3.0)
    assert o.fence_stops == 2 and o.position.tolist() == pytest.approx([100.0, 0.0, 20.0])


@contextmanager
def running_vehicle(tmp_path, sc, **cfg):
    """A Vehicle on a free loopback port in a thread, armed in GUIDED, and a GCS socket; both closed after."""
    port = free_port()
    vehicle = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}",
                                                           summary=str(tmp_path / "vehicle.json"), **cfg))
    vehicle.action.armed = True
    vehicle.action.custom_mode = 4        # GUIDED: the handshake is test_up_launcher's
    th = threading.Thread(target=vehicle.run, daemon=True)
    th.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    try:
        yield vehicle, gcs, ("127.0.0.1", port)
    finally:
        vehicle.stop_requested = True
        th.join(WAIT)
        gcs.close()
    assert not th.is_alive()


def first(gcs, kind: str, match=lambda x: True, seconds: float = WAIT):
    parser = m.MAVLink(None)
    deadline = time.time() + seconds
    while time.time() < deadline:
        gcs.settimeout(max(0.01, deadline - time.time()))
        try:
            data = gcs.recv(65535)
        except TimeoutError:
            break
        for x in parser.parse_buffer(data) or []:
            if x.get_type() == kind and match(x):
                return x
    return None


def test_huge_finite_setpoints_are_clamped_and_global_position_int_still_packs(tmp_path):
    # The reproduction: five SET_POSITION_TARGET_LOCAL_NED (mask 3527) with vx = 1e38, vy = -1e38, and
    # five SET_POSITION_TARGET_GLOBAL_INT with 1e30, armed in GUIDED; the position reached ~1e37 m and the next
    # GLOBAL_POSITION_INT raised struct.error, exit 1.
    sc = load_scenario("paper")
    epoch = time.time()
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    with running_vehicle(tmp_path, sc, epoch=epoch, failsafe_timeout=None) as (vehicle, gcs, addr):
        gcs.sendto(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), addr)
        for _ in range(5):
            boot = int((time.time() - epoch) * 1000)
            gcs.sendto(m.MAVLink_set_position_target_local_ned_message(
                boot, 1, 1, m.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 1e38, -1e38, 0, 0, 0, 0, 0, 0).pack(mav), addr)
            gcs.sendto(m.MAVLink_set_position_target_global_int_message(
                boot + 1, 1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 3527, 0, 0, 0, 1e30, 1e30, 0, 0, 0, 0, 0,
                0).pack(mav), addr)
            time.sleep(0.02)
        gcs.sendto(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                  m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0, 0, 0, 0, 0, 0).pack(mav),
                   addr)
        gpi = first(gcs, "GLOBAL_POSITION_INT")
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert gpi is not None
    assert s["setpoints_accepted"] == s["setpoints_clamped"] == 10
    assert s["telemetry_unpackable"] == s["handler_errors"] == s["timer_errors"] == s["model_errors"] == 0
    assert not s["partial"] and s["error"] is None
    # Flown at WPNAV_SPEED (7071 m/s) for the run's few wall seconds: inside the envelope, and so is what it says.
    p = np.asarray(s["position"])
    assert np.hypot(p[0], p[1]) <= s["limits"]["radius"] + 1e-6
    north = math.radians(gpi.lat / 1e7 - HOME.lat) * EARTH_RADIUS
    assert abs(north) <= s["limits"]["radius"] * 1.0001
    assert abs(gpi.vx) <= 32767 and abs(gpi.vy) <= 32767       # int16 cm/s, saturated


def test_an_exception_that_escapes_leaves_a_partial_summary_with_the_error(tmp_path):
    sc = load_scenario("paper")
    vehicle = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{free_port()}",
                                                           summary=str(tmp_path / "vehicle.json")))

    def boom(now):
        raise RuntimeError("boom in a timer")

    vehicle._timers = boom
    with pytest.raises(RuntimeError, match="boom in a timer"):
        vehicle.run()
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["partial"] is True and s["error"] == "RuntimeError: boom in a timer" and s["stopped_by"] is None


def test_a_failing_stream_or_unpackable_frame_is_counted_and_the_vehicle_carries_on(tmp_path, monkeypatch):
    from vehicle_sim import telemetry

    def broken(*args):
        raise ZeroDivisionError("attitude")

    monkeypatch.setattr(telemetry, "attitude", broken)
    sc = load_scenario("paper")
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    with running_vehicle(tmp_path, sc, heartbeat_hz=20.0) as (vehicle, gcs, addr):
        gcs.sendto(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), addr)
        assert first(gcs, "HEARTBEAT") is not None
        assert first(gcs, "ATTITUDE", seconds=0.6) is None          # 4 Hz: two tries at least, none sent
        # A position no float32 holds: LOCAL_POSITION_NED cannot be packed, so it is counted and not sent.
        vehicle.offboard.uav.p[:] = (1e39, 0.0, 0.0)
        vehicle.rates[m.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = 20.0
        assert first(gcs, "LOCAL_POSITION_NED", seconds=0.5) is None
        assert first(gcs, "HEARTBEAT") is not None                  # still alive and sending
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["timer_errors"] >= 2 and s["first_timer_error"] == "ATTITUDE: ZeroDivisionError('attitude')"
    assert s["telemetry_unpackable"] >= 1 and s["first_unpackable"].startswith("local_position: ")
    assert not s["partial"]


def test_param_set_with_a_non_finite_value_is_answered_with_the_unchanged_value(tmp_path):
    sc = load_scenario("paper")
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    with running_vehicle(tmp_path, sc, failsafe_timeout=None) as (vehicle, gcs, addr):
        before = vehicle.params.values["WPNAV_SPEED"]
        for bad in (math.nan, math.inf):
            gcs.sendto(m.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", bad, m.MAV_PARAM_TYPE_REAL32).pack(mav),
                       addr)
            echo = first(gcs, "PARAM_VALUE", lambda x: x.param_id == "WPNAV_SPEED")
            assert echo is not None and echo.param_value == pytest.approx(before, rel=1e-7)   # REAL32
        # A finite one takes effect at once: 1 m/s, so a 3000 m/s setpoint is flown at 1 m/s.
        gcs.sendto(m.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 100.0, m.MAV_PARAM_TYPE_REAL32).pack(mav), addr)
        echo = first(gcs, "PARAM_VALUE", lambda x: x.param_id == "WPNAV_SPEED")
        assert echo is not None and echo.param_value == 100.0
        assert vehicle.offboard.limits.speed_xy == 1.0
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["param_sets_not_finite"] == 2 and vehicle.params.values["WPNAV_SPEED"] == 100.0


def test_copies_of_a_datagram_are_handled_as_the_original_without_parsing_it_again(tmp_path):
    # A datagram of 60 copies of one setpoint, sent three times: one setpoint flown, every other copy a duplicate;
    # the second and third datagrams are looked up, not parsed (datagrams_repeated).
    sc = load_scenario("paper")
    epoch = time.time()
    mav = m.MAVLink(None, srcSystem=254, srcComponent=190)
    copies = bytes(cc_message((10.0, 0.0, 0.0), 1).pack(mav)) * 60
    with running_vehicle(tmp_path, sc, epoch=epoch, failsafe_timeout=None) as (vehicle, gcs, addr):
        for _ in range(3):
            gcs.sendto(copies, addr)
        gcs.sendto(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0).pack(mav),
                   addr)
        assert first(gcs, "COMMAND_ACK") is not None              # read after the three (one socket, in order)
    s = json.loads((tmp_path / "vehicle.json").read_text())
    assert s["setpoints_received"] == 180 and s["setpoints_accepted"] == 1 and s["duplicates_dropped"] == 179
    assert s["datagrams_repeated"] == 2


def test_endpoint_gives_a_copy_the_originals_frames_and_counts_as_a_fresh_parse():
    a = MavEndpoint(f"udpin:127.0.0.1:{free_port()}", 1, 1, repeat_window=2)
    b = MavEndpoint(f"udpin:127.0.0.1:{free_port()}", 1, 1)            # no cache: parses every datagram
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = bytes(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))
    broken = hb[:-1] + bytes([hb[-1] ^ 0xFF])
    sends = [hb + broken, hb + broken, b"\xfd", hb + broken, b"\xfd", b"x", b"y", hb + broken]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in sends:
            for ep in (a, b):
                tx.sendto(d, ep.local_address)
        got = {}
        for ep in (a, b):
            frames = []
            while len(frames) < 4 and ep.wait(time.time() + WAIT):
                frames += [bytes(msg.get_msgbuf()) for _, msg in ep.receive()]
            got[id(ep)] = frames
        assert got[id(a)] == got[id(b)] == [hb] * 4
        assert (a.bad_frames, a.bad_reasons) == (b.bad_frames, b.bad_reasons)
        # Window 2 (the last two distinct datagrams): the 2nd and 3rd hb+broken and the 2nd "\xfd" are looked up;
        # x and y then push both out, so the last hb+broken is parsed again.
        assert a.recent.hits == 3
    finally:
        tx.close()
        a.close()
        b.close()
