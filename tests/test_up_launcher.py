"""``gsrc-mav up`` end to end over loopback (three real processes), and the vehicle's COMMAND_ACKs.

Runs are short (``timing.n_tti`` 10-30 TTIs at time_scale 100: 1-3 wall seconds after the BS's handshake). No
test asserts a wall-clock duration (these machines are shared and loaded): what is asserted is order (nothing
released before its time) and bounds computed from the run's own trace; the durations are ``gsrc-mav bench
link|fidelity``'s to measure.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.metrics import sample_times
from gsrc_mav.model.scenario import load_scenario
from tests.conftest import DEAD, PERFECT

ROOT = Path(__file__).resolve().parents[1]
LEAD = "0"                # t = 0 as soon as the BS has done its handshake (the default)


def up(tmp_path: Path, *extra: str, timeout: float = 60.0) -> tuple[int, dict, str]:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gsrc_mav", "up", "--headless", "--json", "--lead", LEAD, "--out", str(out),
           *extra]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    summary = json.loads(p.stdout) if p.stdout.strip() else {}
    return p.returncode, summary, p.stderr


def sets(*overrides: str) -> list[str]:
    return [x for o in overrides for x in ("--set", o)]


def jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_up_summary_agrees_with_trace_track_and_tlog(tmp_path):
    n = 30
    rc, s, err = up(tmp_path, "--scheme", "tucf", "--seed", "4", "--set", f"timing.n_tti={n}")
    assert rc == 0, err
    d = Path(s["run_dir"])
    for name in ("scenario.yaml", "trace.jsonl", "track.jsonl", "summary.json", "proxy-gcs.tlog",
                 "proxy-vehicle.tlog", "bs.log", "proxy.log", "vehicle.log"):
        assert (d / name).is_file(), name
    assert json.loads((d / "summary.json").read_text()) == s
    assert not s["partial"] and s["error"] is None and s["valid"] is True
    trace = jsonl(d / "trace.jsonl")
    delivered = sorted(r["i"] for r in trace if r["delivered"])
    arrivals = sorted(r["i"] for r in jsonl(d / "track.jsonl") if r.get("event") == "arrival")
    assert s["commands_sent"] == n and len(trace) == n
    # Commands delivered = arrivals in the trace = arrivals in the vehicle's track, the very same commands.
    assert s["commands_delivered"] == len(delivered) == len(arrivals) == s["commands_accepted_by_vehicle"]
    assert delivered == arrivals
    assert s["commands_lost"] == n - len(delivered)
    assert s["loss_rate"] == pytest.approx((n - len(delivered)) / n)
    assert s["avg_transmissions"] == 1.0        # TUCF: K_max = 1
    assert s["release_error_us"]["n"] == len(delivered)
    # The vehicle placed each arrival at the kernel's receive stamp: not before the proxy's scheduled release
    # (1 µs emulated of float slack). How long after is a matter of load, measured by gsrc-mav bench link.
    release = {r["i"]: r for r in trace if r["delivered"]}
    epoch = s["epoch"]
    for r in jsonl(d / "track.jsonl"):
        if r.get("event") == "arrival":
            assert r["t"] >= (release[r["i"]]["wall_scheduled"] - epoch) / 100.0 - 1e-6
    # The vehicle-side tlog holds exactly the delivered C&C frames (pymavlink reads it as mavlogdump.py does).
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(d / "proxy-vehicle.tlog"))
    cc = 0
    while (msg := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        cc += 1
        assert msg.type_mask == 3527
    assert cc == len(delivered)


def test_up_dead_channel_hovers_at_p0_and_scores_eq9_by_hand(tmp_path):
    # Nothing is decoded: the UAV hovers at p_0 while g(t) = p_0 + t (3000, 2000, 0), so by hand
    # MSE = (3000^2 + 2000^2) * mean(t^2) over Eq. 9's sample points.
    n = 10
    rc, s, err = up(tmp_path, "--scheme", "vaqom", "--seed", "1", *sets(f"timing.n_tti={n}", *DEAD))
    assert rc == 0, err
    t = sample_times(1e-3, n, 9)
    assert s["mse"] == pytest.approx(13e6 * float(np.mean(t ** 2)), rel=1e-9)
    assert s["commands_delivered"] == 0 and s["commands_lost"] == n and s["loss_rate"] == 1.0


def test_up_perfect_channel_tracks_the_line_within_the_release_error(tmp_path):
    # Every command arrives after ~0 s: the simulator's MSE is 0. Over sockets each command starts late by its
    # release error delta_i (emulated), so the UAV lags by at most |v| * sum(delta) -- a bound from the trace.
    n = 20
    rc, s, err = up(tmp_path, "--scheme", "tucf", "--seed", "2", *sets(f"timing.n_tti={n}", *PERFECT))
    assert rc == 0, err
    assert s["commands_delivered"] == n
    trace = jsonl(Path(s["run_dir"]) / "trace.jsonl")
    lag = float(np.hypot(3000, 2000)) * sum(max(0.0, r["release_error_us"]) * 1e-6 for r in trace)
    assert s["mse"] <= (lag + 1e-3) ** 2


@contextmanager
def up_running(out: Path, *extra: str):
    """``gsrc-mav up`` in the background; killed on the way out if a test left it running."""
    cmd = [sys.executable, "-m", "gsrc_mav", "up", "--headless", "--json", "--lead", LEAD, "--out", str(out),
           "--scheme", "tucf", *extra]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


def wait_for(predicate, timeout: float = 30.0) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_up_signal_stops_all_three_and_writes_a_partial_summary(tmp_path, sig, code):
    out = tmp_path / "run"
    trace = out / "trace.jsonl"
    with up_running(out) as p:
        assert wait_for(lambda: trace.exists() and trace.read_text().count("\n") >= 5), "no trace after 30 s"
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == code, stderr
    s = json.loads(stdout)
    assert s["partial"] is True and s["stopped_by"] == sig.name
    assert json.loads((out / "summary.json").read_text())["partial"] is True
    assert all(code is not None for code in s["exit_codes"].values())     # every child was waited for
    assert 5 <= s["commands_sent"] < 99
    assert 0 < s["mse_samples"] < 99 * 9 and s["mse"] > 0     # scored over what it flew
    # What was recorded is kept: every command the BS logged is in the trace (in flight ones marked not final).
    assert len(jsonl(out / "trace.jsonl")) >= s["commands_delivered"] + s["commands_lost"]
    assert len(jsonl(out / "bs.jsonl")) == s["commands_sent"]


def _pid_of(run_dir: Path, child: str) -> int | None:
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if child.encode() in argv and any(str(run_dir).encode() in a for a in argv):
            return int(proc.name)
    return None


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the child through /proc")
def test_up_names_a_child_that_dies_and_stops_the_others(tmp_path):
    out = tmp_path / "run"
    with up_running(out) as p:
        pid = []
        assert wait_for(lambda: pid.append(_pid_of(out, "proxy")) or pid[-1] is not None)
        time.sleep(0.5)
        os.kill(pid[-1], signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 1
    # Named by its signal, and no line of its log quoted: its last one is its start-up banner, which is no error.
    assert stderr.startswith("gsrc-mav up: error: proxy killed by SIGKILL (logs in ") and stderr.count("\n") == 1
    assert "ready" not in stderr
    s = json.loads(stdout)
    # The others stopped by the launcher's SIGTERM: 143 where a child had installed its handler, -15 where it was
    # still starting (which of the two depends on the machine's speed; neither is a death of its own).
    assert s["partial"] is True and s["exit_codes"]["proxy"] == -9
    for name in ("vehicle", "bs"):
        assert s["exit_codes"][name] in (-signal.SIGTERM, 128 + signal.SIGTERM), (name, s["exit_codes"])


def test_a_failed_run_has_no_score_and_says_so(tmp_path):
    # A damaged checkpoint: the BS refuses to start and no command is sent; the vehicle's hovering track must not
    # pass for a score.
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    rc, s, err = up(tmp_path, "--scheme", "deeppro", "--checkpoint", str(bad), *sets("timing.n_tti=10"))
    assert rc == 1 and "bs exited with code 2" in err
    assert s["valid"] is False and s["mse"] is None and s["mse_samples"] == 0 and s["commands_sent"] == 0
    from rich.console import Console

    from gsrc_mav.cli.commands.up import summary_table

    console = Console(record=True, width=100, file=io.StringIO())
    console.print(summary_table(s))
    assert "none: the run failed" in console.export_text() and "m²" not in console.export_text()


def test_a_childs_error_line_is_its_last_stderr_line_never_its_banner(tmp_path):
    from gsrc_mav.cli.launcher import Child

    c = Child("vehicle", [], tmp_path / "vehicle.log")
    banner = "gsrc-mav vehicle: ardupilot stub sysid 1 on udpin:127.0.0.1:5, scheme tucf (latest queue)"
    c.log.write_text(banner + "\n")
    c.returncode = -9
    assert (c.death(), c.last_line()) == ("killed by SIGKILL", "")
    c.log.write_text(banner + "\nTraceback (most recent call last):\n  File \"x\"\n"
                     "struct.error: argument out of range\n")
    c.returncode = 1
    assert (c.death(), c.last_line()) == ("exited with code 1", "struct.error: argument out of range")
    c.log.write_text("gsrc-mav vehicle: error: --listen: port out of range\n")      # the only line is the error
    c.returncode = 2
    assert (c.death(), c.last_line()) == ("exited with code 2", "gsrc-mav vehicle: error: --listen: port out of range")
    c.returncode = 143
    assert c.death() == "exited with code 143 (128 + SIGTERM)"


def test_up_rejects_an_unknown_scheme_on_one_line(tmp_path):
    rc, s, err = up(tmp_path, "--scheme", "nope")
    assert rc == 2 and err.count("\n") == 1 and "nope" in err
    assert not (tmp_path / "run").exists()


def test_up_refuses_a_radio_its_time_scale_cannot_carry_at_once_with_the_fix(tmp_path):
    # SiK at the paper's time_scale 100 carries 31.4 B/s of wall time; the run would wait out the BS's handshake.
    rc, s, err = up(tmp_path, "--scheme", "tucf", "--radio", "sik")
    assert rc == 2 and err.count("\n") == 1
    assert "radio sik" in err and "time_scale 100" in err and "--scenario realistic" in err
    assert "emulation.time_scale=25.4 or less" in err
    assert not (tmp_path / "run").exists()


# ---- the vehicle answers the handshake with COMMAND_ACK ---------------------------------------------------------

def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def vehicle_in_thread(sc, timeout: float, **cfg):
    """A Vehicle stub on a free loopback port in a thread, and a GCS socket; both closed on the way out."""
    from vehicle_sim.runtime import Vehicle, VehicleConfig

    port = _free_port()
    vehicle = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}", **cfg))
    th = threading.Thread(target=vehicle.run, daemon=True)
    th.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(timeout)
    try:
        yield vehicle, gcs, ("127.0.0.1", port)
    finally:
        vehicle.stop_requested = True
        th.join(5)
        gcs.close()
    assert not th.is_alive()


def first(gcs, parser, kind: str, seconds: float, match=lambda x: True):
    """The first message of type ``kind`` (that ``match`` accepts) the GCS socket reads within ``seconds``."""
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            data = gcs.recv(65535)
        except TimeoutError:
            continue
        for x in parser.parse_buffer(data) or []:
            if x.get_type() == kind and match(x):
                return x
    return None


def test_vehicle_answers_mode_and_arm_with_command_ack():
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = m.MAVLink(None)
    with vehicle_in_thread(load_scenario("paper"), 0.05) as (vehicle, gcs, addr):
        def command(cmd, *params):
            """Send a COMMAND_LONG every 0.2 s until its COMMAND_ACK comes (5 s wall at most)."""
            msg = m.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
            for _ in range(25):
                gcs.sendto(msg.pack(mav), addr)
                ack = first(gcs, parser, "COMMAND_ACK", 0.2, lambda x: x.command == cmd)
                if ack is not None:
                    return ack
            raise AssertionError(f"no COMMAND_ACK for {cmd}")

        guided = command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        assert guided.result == m.MAV_RESULT_ACCEPTED and guided.target_system == 255
        unknown = command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
        assert unknown.result == m.MAV_RESULT_DENIED
        arm = command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert arm.result == m.MAV_RESULT_ACCEPTED
        # A heartbeat sent before the arm may still be queued: wait for one that says armed.
        hb = first(gcs, parser, "HEARTBEAT", 5.0, lambda x: x.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None and hb.custom_mode == 4 and hb.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert vehicle.action.offboard


def test_vehicle_reports_its_position_at_every_velocity_change():
    # TUCF at time_scale 100 (T = 100 ms wall), the steady position stream off: besides the TTI ends, the vehicle
    # reports LOCAL_POSITION_NED when a command arrives (its velocity from then on) and when its budget T is spent
    # (hover: velocity 0), so the link proxy's extrapolation of the last report stays exact.
    from gsrc_mav.mavlink.clock import SharedClock
    from gsrc_mav.mavlink.frames import cc_message

    epoch = time.time() + 0.5
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = m.MAVLink(None)
    clock = SharedClock(epoch, 100.0)
    reports = []
    with vehicle_in_thread(load_scenario("paper", ["timing.n_tti=5"]), 0.05, epoch=epoch, position_hz=0.0,
                           failsafe_timeout=None) as (vehicle, gcs, addr):
        vehicle.action.armed = True
        vehicle.action.custom_mode = 4      # GUIDED: the handshake itself is the test above
        gcs.sendto(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), addr)
        while time.time() < clock.wall(1.3e-3):
            time.sleep(0.001)
        gcs.sendto(cc_message((3000.0, 2000.0, 0.0), clock.boot_ms(1e-3)).pack(mav), addr)
        end = clock.wall(5e-3) + 0.2      # the whole run: a late arrival's spent report still comes in it
        while time.time() < end:
            try:
                data = gcs.recv(65535)
            except TimeoutError:
                continue
            reports += [x for x in parser.parse_buffer(data) or [] if x.get_type() == "LOCAL_POSITION_NED"]
    off_grid = [r for r in reports if r.time_boot_ms % 100 != 0]        # not a TTI end (wall ms 0, 100, 200 ...)
    assert [(r.vx, r.vy) for r in off_grid] == [(3000.0, 2000.0), (0.0, 0.0)]
    arrival, spent = off_grid
    # Spent exactly T (100 wall ms) after the arrival (1 ms rounding of time_boot_ms), 3 m/ms * 1 ms further north.
    assert abs(spent.time_boot_ms - arrival.time_boot_ms - 100) <= 1
    assert spent.x - arrival.x == pytest.approx(3.0, abs=1e-3) and spent.y - arrival.y == pytest.approx(2.0, abs=1e-3)


def test_dashboard_feed_reads_the_run_and_its_running_mse_ends_at_the_summary(tmp_path):
    from rich.console import Console

    from gsrc_mav.cli.dashboard import RunFeed, dashboard
    from gsrc_mav.cli.launcher import RunState

    n = 15
    rc, s, err = up(tmp_path, "--scheme", "vaqom", "--seed", "3", *sets(f"timing.n_tti={n}"))
    assert rc == 0, err
    sc = load_scenario("paper", [f"timing.n_tti={n}"])
    feed = RunFeed(RunState(Path(s["run_dir"]), sc, "vaqom", 3, s["epoch"]))
    try:
        feed.update()
        assert feed.delivered == s["commands_delivered"] and feed.lost == s["commands_lost"]
        assert len(feed.errors) == n + 1                    # ||p - g|| at t = 0 and at every TTI end
        assert feed.running_mse() == pytest.approx(s["mse"], rel=1e-9)
        console = Console(record=True, width=100, file=io.StringIO())
        console.print(dashboard(feed))
        text = console.export_text()
    finally:
        feed.close()
    assert f"{s['mse']:.1f} m²" in text and f"TTI {n}/{n}" in text


@pytest.mark.parametrize("argv", [["up", "--help"], ["bench", "--help"], ["bench", "link", "--help"],
                                  ["bench", "fidelity", "--help"]])
def test_help_of_up_and_the_socket_benches_prints(argv, capsys):
    from gsrc_mav.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0 and "usage: gsrc-mav" in capsys.readouterr().out
