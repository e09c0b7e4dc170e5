"""Real MAVLink peers fly the vehicle stub through the proxy on loopback: MAVSDK (the native 4.x binding), MAVProxy
and pymavlink's mavutil, each in place of the BS. Each test starts ``gsrc-mav vehicle`` and ``gsrc-mav proxy`` on
free ports (examples/fly_with_mavsdk.py's ``stack``), stops both however it ends, and checks that the peer's
setpoints crossed the proxy's channel (one trace line each, and the vehicle received exactly the delivered ones).

The peers are in the ``test`` extra (CI has them); a test skips only where its package is not installed.
No wall-clock duration is asserted: a few wall seconds per test, asserts on what happened, not on how fast (how
far the UAV got is bounded by what it flew: each accepted setpoint for at most T).
"""

from __future__ import annotations

import importlib.util
import json
import math
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from pymavlink import mavutil

from vehicle_sim.params import default_params
from vehicle_sim.runtime import STREAM_WINDOW

from .conftest import PERFECT

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("fly_with_mavsdk", ROOT / "examples" / "fly_with_mavsdk.py")
fly_with_mavsdk = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fly_with_mavsdk)
stack = fly_with_mavsdk.stack

SET_POSITION_TARGET_LOCAL_NED = 84
N_PARAMS_ARDUPILOT = len(default_params("ardupilot", 1, 3.0, 1.0))     # what MAVProxy's param fetch receives


def _read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _tlog_frames(path: Path) -> list:
    """Every frame of a tlog, in its order."""
    log = mavutil.mavlink_connection(str(path), dialect="common")
    frames = []
    while (f := log.recv_match()) is not None:
        frames.append(f)
    log.close()
    return frames


def _assert_crossed_the_channel(out: Path, at_least: int) -> tuple[dict, dict, list[dict]]:
    """Every setpoint the peer sent has one trace line; the vehicle got exactly the delivered ones."""
    proxy = json.loads((out / "proxy.json").read_text())
    vehicle = json.loads((out / "vehicle.json").read_text())
    trace = _read_jsonl(out / "trace.jsonl")
    assert len(trace) == proxy["cc_received"] >= at_least
    assert all(r["msgid"] == SET_POSITION_TARGET_LOCAL_NED and r["transmissions"] >= 1 for r in trace)
    assert sum(r["delivered"] for r in trace) == proxy["cc_delivered"] >= 1
    assert vehicle["setpoints_received"] == proxy["cc_delivered"]
    return proxy, vehicle, trace


@pytest.mark.timeout(90)
def test_mavsdk_standard_offboard_sequence_is_accepted_through_the_proxy_and_flies_its_velocity(tmp_path):
    # examples/fly_with_mavsdk.py calls set_velocity_ned() then offboard.start() at once; start() is denied
    # (COMMAND_DENIED) if the DO_SET_MODE overtakes the setpoint in the proxy, as it did before each direction kept
    # its order -- or, rightly, if the channel lost every setpoint sent before it (which draws the first setpoints
    # get depends on the TTI they fall in), and then the example tries again on the stream.
    pytest.importorskip("mavsdk", reason="mavsdk (pip install mavsdk) is not installed")
    out = tmp_path / "run"
    # The example in a process of its own: MAVSDK's C++ threads stay out of pytest's.
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "fly_with_mavsdk.py"), "--autopilot", "px4",
                          "--seconds", "2", "--out", str(out), "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=80)
    assert res.returncode == 0, res.stderr[-2000:]
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert seen["autopilot_type"] == 1             # mavsdk.Autopilot.PX4, from our HEARTBEAT
    assert seen["armed"] is True
    d = [e - s for s, e in zip(seen["start_ned"], seen["end_ned"])]
    proxy, vehicle, trace = _assert_crossed_the_channel(out, at_least=20)   # MAVSDK streams at 20 Hz
    # What the proxy sent the vehicle, in its order: MAVSDK's frames in the order MAVSDK sent them (its MAVLink
    # sequence numbers), gaps only where the channel lost a setpoint; a first start() denied is the channel's doing
    # only, with no setpoint ahead of the first DO_SET_MODE.
    def is_set_mode(f):
        return f.get_type() == "COMMAND_LONG" and f.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE

    wire = _tlog_frames(out / "proxy-vehicle.tlog")      # the vehicle side's wire, both ways
    mavsdk_src = next((f.get_srcSystem(), f.get_srcComponent()) for f in wire if is_set_mode(f))
    sent = [f for f in wire if (f.get_srcSystem(), f.get_srcComponent()) == mavsdk_src]
    first_mode = next(i for i, f in enumerate(sent) if is_set_mode(f))
    seqs = [f.get_seq() for f in sent]
    assert all((b - a) % 256 in range(1, 128) for a, b in zip(seqs, seqs[1:])), seqs
    # The stub's rule is PX4's: a setpoint in the last STREAM_WINDOW wall seconds (the tlog's stamps).
    t_mode = sent[first_mode]._timestamp
    streaming = any(f.get_msgId() == SET_POSITION_TARGET_LOCAL_NED and t_mode - f._timestamp <= STREAM_WINDOW
                    for f in sent[:first_mode])
    assert streaming == (len(seen["start_calls_wall"]) == 1), (seen["start_calls_wall"], sent[:first_mode])
    # 2 m/s north, 1 m/s east: the direction is exact (every command has it; float32 telemetry); the distance is
    # what the vehicle flew, each accepted setpoint for at most T = 0.1 s (the realistic scenario) -- however
    # loaded the machine, never more.
    assert 0.0 < d[0] <= 2.0 * 0.1 * vehicle["setpoints_accepted"] + 1e-3
    assert d[1] == pytest.approx(d[0] / 2, abs=0.02)
    assert d[2] == pytest.approx(0.0, abs=1e-3)
    assert vehicle["mode"] in ("OFFBOARD", "AUTO.LOITER")    # offboard.stop() switches PX4 to Hold
    assert vehicle["setpoints_accepted"] >= 10


class _Lines:
    """A child's stdout read on a thread, so the test can wait for a line with a timeout."""

    def __init__(self, proc: subprocess.Popen):
        self.q: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=lambda: [self.q.put(line) for line in proc.stdout], daemon=True).start()

    def wait(self, needle: str, timeout: float = 15.0) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            try:
                line = self.q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if needle in line:
                return True
        return False


def mavproxy_script() -> str:
    """mavproxy.py's path; a skip where MAVProxy is not installed (an error under CI: tests/conftest.py)."""
    pytest.importorskip("MAVProxy", reason="MAVProxy (the test extra: pip install -e .[test]) is not installed")
    # Installed, its script must be there: a missing one is a broken install, not a reason to skip.
    mavproxy = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
    assert mavproxy is not None, "MAVProxy is installed but mavproxy.py is on neither the venv's bin nor PATH"
    return mavproxy


def _mavproxy_session(tmp_path, out: Path, script, modules="mode,arm,param,cmdlong,signing",
                      **stack_kwargs) -> list[str]:
    """MAVProxy on the proxy's GCS side, fed ``script`` on stdin: (command, text to wait for in its output, or
    None to wait 0.2 s). Returns every line it printed."""
    mavproxy = mavproxy_script()
    state = tmp_path / "mavproxy"
    state.mkdir()
    with stack(out, autopilot="ardupilot", **stack_kwargs) as (gcs, _veh, _proxy):
        mp = subprocess.Popen([sys.executable, mavproxy, f"--master=udpout:{gcs}", f"--state-basedir={state}",
                               f"--default-modules={modules}", "--streamrate=4"],
                              cwd=state, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
        lines = _Lines(mp)
        try:
            assert lines.wait("online system"), "".join(lines.seen)
            for command, expect in script:
                mp.stdin.write(command + "\n")
                mp.stdin.flush()
                if expect is None:
                    time.sleep(0.2)
                else:
                    assert lines.wait(expect), f"{command!r}: no {expect!r} in " + "".join(lines.seen)
            time.sleep(0.5)
        finally:
            fly_with_mavsdk.stop(mp)
    return lines.seen


GUIDED_ARM_VELOCITY = [("mode GUIDED", "DO_SET_MODE: ACCEPTED"), ("arm throttle", "ARMED"),
                       *[("velocity 2 0 0", None)] * 3,          # SET_POSITION_TARGET_LOCAL_NED, mask 3527
                       ("param fetch", "parameters")]             # "Received N parameters"


@pytest.mark.timeout(90)
def test_mavproxy_sets_guided_arms_throttle_and_its_velocity_setpoints_cross_the_channel(tmp_path):
    out = tmp_path / "run"
    seen = _mavproxy_session(tmp_path, out, GUIDED_ARM_VELOCITY)
    lines = SimpleNamespace(seen=seen)
    assert any(f"Received {N_PARAMS_ARDUPILOT} parameters" in line for line in lines.seen)
    proxy, vehicle, _ = _assert_crossed_the_channel(out, at_least=3)
    assert vehicle["armed"] is True and vehicle["mode"] == "GUIDED"
    assert vehicle["setpoints_accepted"] == proxy["cc_delivered"]
    # Independently of the stub's own summary: the HEARTBEATs MAVProxy received through the proxy say armed GUIDED.
    beats = [f for f in _tlog_frames(out / "proxy-gcs.tlog") if f.get_type() == "HEARTBEAT"]
    armed = [b for b in beats if b.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED]
    assert armed and armed[-1].custom_mode == 4 and armed[-1].autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert armed[-1].type == mavutil.mavlink.MAV_TYPE_QUADROTOR


@pytest.mark.timeout(60)
def test_mavutil_px4_offboard_is_denied_until_setpoints_stream_then_flies_north(tmp_path):

    out = tmp_path / "run"
    # A channel that never loses (the realistic one loses ~11 % at p_0): the asserts below read single reports.
    with stack(out, autopilot="px4", proxy_args=tuple(f"--set={o}" for o in PERFECT)) as (gcs, _veh, _proxy):
        master = mavutil.mavlink_connection(f"udpout:{gcs}", source_system=255, source_component=190)
        try:
            master.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert master.wait_heartbeat(timeout=10) is not None
            assert master.field("HEARTBEAT", "autopilot") == mavutil.mavlink.MAV_AUTOPILOT_PX4

            def ack(command, timeout=5.0):
                end = time.time() + timeout
                while time.time() < end:
                    msg = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
                    if msg is not None and msg.command == command:
                        return msg.result
                return None

            master.arducopter_arm()       # MAV_CMD_COMPONENT_ARM_DISARM, whatever the autopilot
            assert ack(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavutil.mavlink.MAV_RESULT_ACCEPTED
            master.set_mode("OFFBOARD")   # PX4: DO_SET_MODE param2 = main mode 6
            assert ack(mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_DENIED

            boot = time.time()

            def setpoint():
                master.mav.set_position_target_local_ned_send(
                    int((time.time() - boot) * 1000), 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 2503,  # vel + yaw
                    0, 0, 0, 3.0, 0.0, 0.0, 0, 0, 0, math.radians(90), 0)

            for _ in range(5):
                setpoint()
                time.sleep(0.05)
            # PX4 enters OFFBOARD only with a setpoint in the last 0.5 s: a loaded machine can stall this process
            # longer between the stream and the request, so, as a GCS does, stream again and ask again.
            for _ in range(10):
                setpoint()
                master.set_mode("OFFBOARD")
                if ack(mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_ACCEPTED:
                    break
            else:
                raise AssertionError("OFFBOARD never accepted while setpoints streamed")
            first = master.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
            assert first is not None
            reports = []
            for _ in range(20):       # keep streaming while reading: each setpoint runs for T = 0.1 s
                setpoint()
                time.sleep(0.05)
                while (msg := master.recv_match(type="GLOBAL_POSITION_INT", blocking=False)) is not None:
                    reports.append(msg)
            attitude = master.messages.get("ATTITUDE")
        finally:
            master.close()
    assert reports
    last = reports[-1]
    assert last.lat > first.lat and last.lon == pytest.approx(first.lon, abs=2)    # north at 3 m/s; 1e-7 deg
    # A report while a setpoint runs says 3 m/s north (one in a gap between setpoints, longer than T on a loaded
    # machine, says hover); the heading holds either way.
    assert {r.vx for r in reports} <= {300, 0} and 300 in {r.vx for r in reports}
    assert all(r.hdg == 9000 for r in reports)                                      # yaw 90 deg
    assert attitude is not None and attitude.yaw == pytest.approx(math.pi / 2, abs=1e-6)
    proxy, vehicle, _ = _assert_crossed_the_channel(out, at_least=25)
    assert vehicle["mode"] == "OFFBOARD" and vehicle["armed"] is True


@pytest.mark.timeout(90)
def test_autopilot_front_example_feeds_a_plain_autopilot_from_the_egress_queue(tmp_path):
    out = tmp_path / "front"
    gcs, veh = fly_with_mavsdk.free_udp_port(), fly_with_mavsdk.free_udp_port()
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "autopilot_front.py"), "--set", "timing.n_tti=10",
                          "--gcs-port", str(gcs), "--vehicle", f"udpout:127.0.0.1:{veh}", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=80)
    assert res.returncode == 0, res.stderr[-2000:]
    proxy = json.loads((out / "proxy.json").read_text())
    vehicle = json.loads((out / "vehicle" / "vehicle.json").read_text())
    eg = proxy["egress"]
    assert proxy["cc_received"] == 10 and eg["arrivals"] == proxy["cc_delivered"] >= 1
    # The stub (queue 'hold', like a real autopilot) got the egress queue's setpoints and nothing else.
    assert vehicle["setpoints_received"] == vehicle["setpoints_accepted"] == eg["sent"]
    assert eg["sent"] >= eg["sent_tti_start"] + eg["arrivals"] and eg["sent_spent"] >= 1


@pytest.mark.timeout(90)
def test_mavproxy_signing_with_a_passphrase_flies_a_vehicle_that_requires_signatures(tmp_path):
    out = tmp_path / "run"
    key_file = tmp_path / "key.txt"
    key_file.write_text("gsrc-mav-mavproxy-passphrase\n")   # one word: MAVProxy reads its first argument
    seen = _mavproxy_session(tmp_path, out, [("signing key gsrc-mav-mavproxy-passphrase", None),
                                             *GUIDED_ARM_VELOCITY],
                             vehicle_args=("--signing-key", str(key_file)))
    assert any(f"Received {N_PARAMS_ARDUPILOT} parameters" in line for line in seen)
    proxy, vehicle, _ = _assert_crossed_the_channel(out, at_least=3)
    assert vehicle["armed"] is True and vehicle["mode"] == "GUIDED"
    assert vehicle["setpoints_accepted"] == proxy["cc_delivered"]
    assert vehicle["signed_accepted"] >= 5 and vehicle["cc_rejected_bad_signature"] == 0
    assert vehicle["cc_rejected_unsigned"] == 0
    assert vehicle["rejected_unsigned"] >= 1      # what MAVProxy sent before it had the key (heartbeats, requests)


SQUARE_WPL = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.000000\t1
1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t20.000000\t1
2\t0\t3\t16\t0\t2.5\t0\t0\t47.398300\t8.545594\t20.000000\t1
3\t0\t3\t16\t1\t0\t0\t0\t47.398300\t8.546400\t25.500000\t1
4\t0\t3\t21\t0\t0\t0\t0\t0\t0\t0\t1
"""


@pytest.mark.timeout(120)
def test_mavproxy_uploads_a_mission_and_saves_it_back_item_for_item(tmp_path):
    wpl, back = tmp_path / "square.txt", tmp_path / "back.txt"
    wpl.write_text(SQUARE_WPL)
    out = tmp_path / "run"
    _mavproxy_session(tmp_path, out, [(f"wp load {wpl}", "Sent all 5 waypoints"),
                                      (f"wp save {back}", "Saved 5 waypoints")], modules="mode,arm,wp")
    vehicle = json.loads((out / "vehicle.json").read_text())
    assert vehicle["mission_uploads"] == 1 and vehicle["mission_items_received"] == 5
    assert vehicle["mission_uploads_cancelled"] == vehicle["mission_uploads_refused"] == 0
    # QGC WPL 110 rows: seq, current, frame, command, param1-4, lat, lon, alt, autocontinue.
    def rows(path):
        return [[float(x) for x in line.split()] for line in path.read_text().splitlines()[1:] if line.strip()]

    sent, got = rows(wpl), rows(back)
    assert len(got) == len(sent) == 5
    for a, b in zip(sent, got):
        assert a[:8] + a[10:] == b[:8] + b[10:]
        assert a[8:10] == pytest.approx(b[8:10], abs=1e-7)          # degrees, as 1e-7 integers on the wire


@pytest.mark.timeout(120)
def test_mavsdk_uploads_a_plan_downloads_it_equal_and_flies_it_to_the_end(tmp_path):
    # MAVSDK's own mission protocol (mission_raw) against the stub posing as PX4, through the proxy: it imports
    # the .plan, uploads it, downloads it back, starts it (AUTO.MISSION) and follows it to "finished".
    pytest.importorskip("mavsdk", reason="mavsdk (pip install mavsdk) is not installed")
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "fly_with_mavsdk.py"), "--mission",
                          str(ROOT / "examples" / "square.plan"), "--out", str(out), "--json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=100)
    assert res.returncode == 0, res.stderr[-2000:]
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert (seen["uploaded"], seen["downloaded"], seen["equal"]) == (5, 5, True)
    assert seen["finished"] is True and seen["progress"] == [5, 5]
    vehicle = seen["vehicle"]
    assert vehicle["mode"] == "AUTO.MISSION" and vehicle["mission_items_reached"] == 5
    assert vehicle["mission_uploads"] == 1 and vehicle["mission_uploads_cancelled"] == 0
