"""Fly the vehicle stub with MAVSDK through the link emulator, as one would fly PX4 SITL.

    .venv/bin/python examples/fly_with_mavsdk.py [--autopilot px4|ardupilot] [--seconds 3] [--out DIR] [--json]
    .venv/bin/python examples/fly_with_mavsdk.py --mission examples/square.plan [--json]

starts ``gsrc-mav vehicle`` (the stub) and ``gsrc-mav proxy`` (the A2G channel) on free loopback ports, connects
MAVSDK (``pip install mavsdk``, the native 4.x binding) to the proxy's GCS side, arms, starts offboard with a
velocity setpoint of 2 m/s north and 1 m/s east (trying again while the channel loses the first setpoints), reads
the position back from MAVSDK's telemetry, stops offboard and prints what it saw. Every process it started is
stopped on the way out, whatever happens. The proxy's trace (DIR/trace.jsonl) holds one line per setpoint MAVSDK
sent (MAVSDK streams them at 20 Hz); DIR/proxy-vehicle.tlog and proxy-gcs.tlog what it sent out of each side.

With ``--mission PLAN`` it flies a QGroundControl .plan instead (PX4 only, MAVSDK's mission protocol): MAVSDK
imports the plan, uploads it with its ``mission_raw`` plugin, downloads it back, arms, starts the mission
(AUTO.MISSION) and waits until MAVSDK says it is finished. The stub is given the plan's home and runs 10 times
faster than real time (``emulation.time_scale=0.1``, the proxy too).

``stack()`` is reused by the peer tests (tests/test_peers.py) to put MAVProxy and mavutil in MAVSDK's place.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
START_TRIES = 10        # offboard.start() attempts, 0.2 s apart, before giving up on a link that loses everything


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> int:
    """SIGINT (a clean stop that writes the summary), then SIGKILL if it does not exit in time."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout: float) -> str:
    """Read the process's stderr until a line holds ``needle`` (the 'ready' line); raise if it dies first."""
    end = time.time() + timeout
    os.set_blocking(proc.stderr.fileno(), False)
    buf = ""
    while time.time() < end:
        chunk = proc.stderr.read()
        if chunk:
            buf += chunk.decode("utf-8", "replace")
            if needle in buf:
                return buf
        elif proc.poll() is not None:
            raise RuntimeError(f"{proc.args[3]} exited with {proc.returncode}: {buf.strip()}")
        time.sleep(0.02)
    raise RuntimeError(f"{proc.args[3]} not ready after {timeout} s: {buf.strip()}")


@contextlib.contextmanager
def stack(out: Path, autopilot: str = "px4", scheme: str = "tucf", scenario: str = "realistic",
          vehicle_args: tuple = (), proxy_args: tuple = (), seed: int = 1, vehicles: int = 1):
    """Vehicle stub + proxy on free ports; yields the URL a GCS connects to (``udpout:127.0.0.1:PORT``) and the
    two processes. On exit both are stopped and their summaries are in ``out`` (vehicle.json, proxy.json), beside the
    proxy's trace and tlogs. ``vehicles`` > 1: that many stubs (system ids 1..N) in the one vehicle process, a
    vehicle side each in the proxy."""
    out.mkdir(parents=True, exist_ok=True)
    gcs_port = free_udp_port()
    ports = [free_udp_port() for _ in range(vehicles)]
    fleet = ["--vehicles", str(vehicles)] if vehicles > 1 else []
    py = [sys.executable, "-m", "gsrc_mav"]
    procs = []
    try:
        veh = subprocess.Popen(py + ["vehicle", "--scenario", scenario, "--scheme", scheme, "--autopilot", autopilot,
                                     *[a for p in ports for a in ("--listen", f"udpin:127.0.0.1:{p}")], *fleet,
                                     "--out", str(out), *vehicle_args],
                               cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
        procs.append(veh)
        _wait_for_line(veh, "sysid", 30)
        proxy = subprocess.Popen(py + ["proxy", "--scenario", scenario, "--scheme", scheme, "--seed", str(seed),
                                       "--gcs", f"udpin:127.0.0.1:{gcs_port}", *fleet,
                                       *[a for p in ports for a in ("--vehicle", f"udpout:127.0.0.1:{p}")],
                                       "--trace", str(out / "trace.jsonl"), "--summary", str(out / "proxy.json"),
                                       "--tlog-dir", str(out), *proxy_args],
                                 cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
        procs.append(proxy)
        _wait_for_line(proxy, "ready", 30)
        yield f"127.0.0.1:{gcs_port}", veh, proxy
    finally:
        for p in reversed(procs):     # the proxy first, so the vehicle's summary sees the end of the traffic
            stop(p)


def fly(gcs: str, seconds: float = 3.0, velocity=(2.0, 1.0, 0.0)) -> dict:
    """Connect MAVSDK, arm, fly ``velocity`` (m/s NED) in offboard for ``seconds``; what MAVSDK saw."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, OffboardError, OffboardResult, VelocityNedYaw
    from mavsdk.plugins.telemetry import Telemetry

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpout://{gcs}")
        system = sdk.first_autopilot(10.0)
        if system is None:
            raise RuntimeError("MAVSDK found no autopilot through the proxy")
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        def position():
            for _ in range(50):     # NaN until the first LOCAL_POSITION_NED
                pv = telemetry.position_velocity_ned().position
                if pv.north_m == pv.north_m:
                    return [pv.north_m, pv.east_m, pv.down_m]
                time.sleep(0.1)
            raise RuntimeError("no position telemetry")

        start = position()
        action.arm()
        # MAVSDK's standard PX4 sequence, nothing between: a setpoint, then DO_SET_MODE OFFBOARD right behind it.
        # PX4 (and the stub) accept OFFBOARD only after a setpoint; the proxy keeps the GCS's order, so the command
        # cannot overtake the setpoint that the channel delays (docs/design.md §4). The channel may lose the first
        # setpoints (which draws they get depends on the TTI they fall in), and then OFFBOARD is rightly denied:
        # as over any lossy radio, try again while the 20 Hz stream goes on.
        offboard.set_velocity_ned(VelocityNedYaw(*velocity, 0.0))   # streamed at 20 Hz from here on
        start_calls = []
        while True:
            start_calls.append(time.time())
            try:
                offboard.start()
                break
            except OffboardError as e:
                if e.result != OffboardResult.COMMAND_DENIED or len(start_calls) >= START_TRIES:
                    raise
            time.sleep(0.2)
        t0 = time.time()
        time.sleep(seconds)
        end = position()
        flown = time.time() - t0
        offboard.stop()
        return {"autopilot_type": int(system.autopilot_type()), "start_ned": start, "end_ned": end,
                "seconds": flown, "armed": bool(telemetry.armed()), "velocity_ned": list(velocity),
                "start_calls_wall": start_calls}
    finally:
        sdk.destroy()


def fly_mission(gcs: str, plan: str, timeout: float = 60.0) -> dict:
    """Connect MAVSDK, upload ``plan`` with mission_raw, download it, arm, start it and wait until it is finished;
    what MAVSDK saw."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission_raw import MissionRaw

    fields = ("seq", "frame", "command", "param1", "param2", "param3", "x", "y", "z", "mission_type")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpout://{gcs}")
        system = sdk.first_autopilot(10.0)
        if system is None:
            raise RuntimeError("MAVSDK found no autopilot through the proxy")
        mission, action = MissionRaw(system), Action(system)
        items = mission.import_qgroundcontrol_mission(plan).mission_items
        mission.upload_mission(items)
        back = mission.download_mission()
        action.arm()
        mission.start_mission()
        end = time.time() + timeout
        while time.time() < end and not mission.is_mission_finished():
            time.sleep(0.1)
        progress = mission.mission_progress()
        return {"uploaded": len(items), "downloaded": len(back),
                "equal": [[getattr(a, f) for f in fields] for a in items]
                == [[getattr(b, f) for f in fields] for b in back],
                "finished": bool(mission.is_mission_finished()), "progress": [progress.current, progress.total]}
    finally:
        sdk.destroy()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--out", default=None, help="run directory (default: a temporary one)")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    ap.add_argument("--mission", default=None, metavar="PLAN", help="fly this QGroundControl .plan instead (PX4)")
    args = ap.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gsrc-mavsdk-"))
    if args.mission:
        from gsrc_mav.model.trajectories import plan_items

        home, _ = plan_items(args.mission)
        fast = ("--set", "emulation.time_scale=0.1")
        home_arg = ("--home", ",".join(str(v) for v in home)) if home else ()
        with stack(out, "px4", vehicle_args=fast + home_arg + ("--failsafe-timeout", "0"), proxy_args=fast) \
                as (gcs, _veh, _proxy):
            seen = fly_mission(gcs, args.mission)
        seen["vehicle"] = json.loads((out / "vehicle.json").read_text())
        print(json.dumps(seen) if args.json else
              f"MAVSDK uploaded {seen['uploaded']} items, downloaded {seen['downloaded']} (equal: {seen['equal']}), "
              f"mission finished: {seen['finished']} at {seen['progress']}; run dir {out}")
        return 0 if seen["equal"] and seen["finished"] else 1
    with stack(out, args.autopilot) as (gcs, _veh, _proxy):
        seen = fly(gcs, args.seconds)
    seen["proxy"] = json.loads((out / "proxy.json").read_text())
    seen["vehicle"] = json.loads((out / "vehicle.json").read_text())
    seen["run_dir"] = str(out)
    if args.json:
        print(json.dumps(seen))
    else:
        d = [e - s for s, e in zip(seen["start_ned"], seen["end_ned"])]
        print(f"MAVSDK flew {seen['seconds']:.1f} s at {seen['velocity_ned']} m/s NED: moved "
              f"{d[0]:+.2f} N {d[1]:+.2f} E {d[2]:+.2f} D m; proxy: {seen['proxy']['cc_received']} setpoints, "
              f"{seen['proxy']['cc_delivered']} delivered, {seen['proxy']['cc_lost']} lost; run dir {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
