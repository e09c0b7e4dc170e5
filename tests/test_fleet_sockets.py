"""A fleet over sockets (docs/design.md §4): N vehicle stubs in one process, a proxy side and a link each, real
ground stations on the proxy's GCS port. MAVProxy picks each vehicle by system id (``vehicle N``) and arms it; a
pymavlink GCS hears every vehicle's HEARTBEAT; and a whole ``gsrc-mav up --vehicles N`` run's counts add up over its
vehicles. Loopback, free ports, every process stopped; nothing asserts a wall-clock duration."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from gsrc_mav.cli.launcher import Launcher, UpConfig
from gsrc_mav.model.scenario import load_scenario

from .test_peers import _Lines, _tlog_frames, fly_with_mavsdk, mavproxy_script

N = 3


@pytest.mark.timeout(120)
def test_mavproxy_picks_each_vehicle_by_system_id_and_arms_it_through_the_proxy(tmp_path):
    out = tmp_path / "run"
    state = tmp_path / "mavproxy"
    state.mkdir()
    mavproxy = mavproxy_script()
    with fly_with_mavsdk.stack(out, autopilot="ardupilot", vehicles=N) as (gcs, _veh, _proxy):
        # First pymavlink: a GCS on the proxy's port hears every vehicle's HEARTBEAT through its own link.
        conn = mavutil.mavlink_connection(f"udpout:{gcs}", source_system=255, source_component=190)
        heard = set()
        try:
            end = time.time() + 20
            while heard != set(range(1, N + 1)) and time.time() < end:
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if msg is not None and msg.get_srcComponent() == 1:
                    heard.add(msg.get_srcSystem())
        finally:
            conn.close()
        assert heard == set(range(1, N + 1))
        # Then MAVProxy: vehicles 2 and 3 set GUIDED and armed by system id; vehicle 1 is left alone.
        mp = subprocess.Popen([sys.executable, mavproxy, f"--master=udpout:{gcs}", f"--state-basedir={state}",
                               "--default-modules=mode,arm,link", "--streamrate=4"], cwd=state,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines = _Lines(mp)
        try:
            assert lines.wait("online system"), "".join(lines.seen)
            # `vehicle N` before MAVProxy has heard N picks a system it has no mode table for (DO_SET_MODE DENIED).
            for sysid in range(1, N + 1):
                detected = f"Detected vehicle {sysid}:1"
                assert any(detected in line for line in lines.seen) or lines.wait(detected), "".join(lines.seen)
            # Each command waits for its own COMMAND_ACK. Not for MAVProxy's "ARMED": that line marks a change of
            # its one motors_armed flag, which vehicle 2's armed HEARTBEATs leave set unless a disarmed one of
            # vehicle 3 comes between `vehicle 3` and its arm (a race, not a property of the proxy). Who armed is
            # read below from the stubs and, independently, from the HEARTBEATs that crossed the proxy.
            for sysid in (2, 3):
                for command, expect in ((f"vehicle {sysid}", f"Set vehicle {sysid}"),
                                        ("mode GUIDED", "DO_SET_MODE: ACCEPTED"),
                                        ("arm throttle", "COMPONENT_ARM_DISARM: ACCEPTED")):
                    mp.stdin.write(command + "\n")
                    mp.stdin.flush()
                    assert lines.wait(expect), f"{command!r}: no {expect!r} in " + "".join(lines.seen)
            # The stubs send a HEARTBEAT a second: wait (bounded) until an armed one of each has crossed the proxy,
            # so its GCS-side log below holds it.
            armed = set()
            conn = mavutil.mavlink_connection(f"udpout:{gcs}", source_system=255, source_component=191)
            try:
                end = time.time() + 20
                while armed != {2, 3} and time.time() < end:
                    conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                    msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                    if (msg is not None and msg.get_srcComponent() == 1
                            and msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED):
                        armed.add(msg.get_srcSystem())
            finally:
                conn.close()
            assert armed == {2, 3}
        finally:
            fly_with_mavsdk.stop(mp)
    print("".join(lines.seen))
    vehicles = {s: json.loads((out / f"vehicle-{s}.json").read_text()) for s in range(1, N + 1)}
    assert [vehicles[s]["armed"] for s in (1, 2, 3)] == [False, True, True]
    assert [vehicles[s]["mode"] for s in (1, 2, 3)] == ["STABILIZE", "GUIDED", "GUIDED"]
    # Independently of the stubs' summaries: the HEARTBEATs that crossed the proxy to the GCS say the same.
    beats = [f for f in _tlog_frames(out / "proxy-gcs.tlog")
             if f.get_type() == "HEARTBEAT" and f.get_srcComponent() == 1]
    last = {b.get_srcSystem(): b for b in beats}
    assert sorted(last) == [1, 2, 3]
    assert [bool(last[s].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED) for s in (1, 2, 3)] == \
        [False, True, True]
    proxy = json.loads((out / "proxy.json").read_text())
    assert [v["sysid"] for v in proxy["vehicles"]] == [1, 2, 3]
    # A vehicle's COMMAND_LONGs crossed its own link only: vehicle 1 got none of MAVProxy's arm/mode commands.
    assert vehicles[1]["commands"] == 0 and vehicles[2]["commands"] >= 2 and vehicles[3]["commands"] >= 2


@pytest.mark.timeout(120)
def test_a_fleet_run_s_counts_add_up_over_its_vehicles(tmp_path):
    overrides = ("timing.n_tti=12", f"fleet.vehicles={N}", "fleet.sharing=round-robin")
    sc = load_scenario("paper", list(overrides))
    launcher = Launcher(sc, UpConfig(overrides=overrides, out=str(tmp_path / "run"), per_process=2))
    s = launcher.run()
    assert s["error"] is None, s
    assert sorted(s["exit_codes"]) == ["bs", "proxy", "vehicle-1", "vehicle-3"]    # vehicles 1-2, then 3
    per = s["vehicles"]
    assert [v["sysid"] for v in per] == [1, 2, 3]
    # Round-robin over 3: TTI i carries vehicle (i - 1) mod 3's command, 12 TTIs -> 4 commands each.
    bs = json.loads((tmp_path / "run" / "bs.json").read_text())
    assert [v["commands_sent"] for v in bs["vehicles"]] == [4, 4, 4] and bs["commands_sent"] == 12
    proxy = json.loads((tmp_path / "run" / "proxy.json").read_text())
    for key in ("cc_received", "cc_delivered", "cc_lost", "cc_pending", "repetitions", "frames_gcs_to_vehicle",
                "frames_vehicle_to_gcs"):
        assert proxy[key] == sum(v[key] for v in proxy["vehicles"]), key
    assert [v["cc_received"] for v in proxy["vehicles"]] == [4, 4, 4]
    for key in ("commands_delivered", "commands_lost"):
        assert s[key] == sum(v[key] for v in per), key
    assert s["commands_delivered"] == proxy["cc_delivered"]
    assert s["commands_accepted_by_vehicle"] == sum(v["commands_accepted_by_vehicle"] for v in per)
    assert s["mse"] == pytest.approx(sum(v["mse"] for v in per) / N, rel=1e-12)
