"""Soak: the socket processes at time_scale 1 for --minutes, each process's RSS and CPU over time.

This process is the GCS: like a real GCS in offboard it streams velocity setpoints at ``--rate`` (50 Hz) wall,
each stamped with its generation time on the shared clock (one ``--epoch`` for all), to two chains that run side
by side in the same run:

- ``plain``: a proxy (``--scheme``'s link, no egress queue) in front of a vehicle stub running the scheme's
  receiver queue;
- ``egress``: a proxy with ``--egress-queue vaqom`` in front of a vehicle stub with the ``hold`` queue (a plain
  autopilot).

Both chains are armed in GUIDED through their proxy first; the setpoints trace a circle (60 s a turn), so the
vehicle stays inside its envelope for the whole run. Every ``--interval`` wall seconds (default: 30 s, or a
twentieth of the run if shorter) each process's RSS (VmRSS of /proc/PID/status) and CPU time (utime + stime of
/proc/PID/stat) are sampled; the growth after ``--warmup`` is the last sample's RSS minus the first sample's at or
after the warm-up, with the least-squares slopes of the samples after it: MB per hour, and bytes per setpoint
sent (against each sample's ``cc_sent``: a leak per datagram shows in it whatever the machine's speed).
``--setpoints N`` ends the run after N setpoints instead of ``--minutes``. ``--out FILE`` is
rewritten after every sample (a reader of a long run sees its samples so far). ``--code DIR`` puts DIR first on
the started processes' PYTHONPATH (another checkout's code under the same load). Every process started here is
stopped at the end, on an error, on Ctrl-C and on SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from ..mavlink.clock import SharedClock
from ..mavlink.frames import cc_message
from ..mavlink.frames import mavlink2 as m
from ..records import write_json_atomic
from .harness import ENV, Gcs, Proc, free_port, processes, read_json

CHAINS = ("plain", "egress")
STOP_S = 30.0            # wall seconds for a process to write its summary and exit on SIGTERM
READY_S = 120.0          # wall seconds for a process's ready line (a busy machine imports numpy slowly)
TURN_S = 60.0            # wall seconds per turn of the setpoints' circle
SPEED = 6.0              # m/s along the circle (the realistic scenario's line speed is 7.2 m/s)
PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MB (10^6 bytes), or None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e6
    except OSError:
        pass
    return None


def cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` in seconds, or None once it is gone. The command name (field 2) may hold spaces
    and parentheses: the fields are counted from the last ')'."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / TICKS     # fields 14 and 15 of proc(5), counted from 3


def growth(samples: list[dict], name: str, warmup: float) -> dict:
    """RSS after the warm-up: first and last, their difference, and the least-squares slopes (MB per hour, and
    bytes per setpoint sent)."""
    pts = [(s["t"], s.get("cc_sent", 0), s["procs"][name]["rss_mb"]) for s in samples
           if s["t"] >= warmup and s["procs"][name]["rss_mb"] is not None]
    if not pts:
        return {"samples": 0, "from_t": None, "to_t": None, "rss_from_mb": None, "rss_to_mb": None,
                "growth_mb": None, "slope_mb_per_h": None, "slope_b_per_setpoint": None, "setpoints": 0}
    t, n, r = np.array(pts).T
    slope = float(np.polyfit(t, r, 1)[0] * 3600.0) if len(pts) >= 2 and t[-1] > t[0] else None
    per_setpoint = float(np.polyfit(n, r, 1)[0] * 1e6) if len(pts) >= 2 and n[-1] > n[0] else None
    return {"samples": len(pts), "from_t": float(t[0]), "to_t": float(t[-1]), "rss_from_mb": float(r[0]),
            "rss_to_mb": float(r[-1]), "growth_mb": float(r[-1] - r[0]), "slope_mb_per_h": slope,
            "slope_b_per_setpoint": per_setpoint, "setpoints": int(n[-1] - n[0])}


class _Stop(Exception):
    """SIGTERM to the bench: stop as on Ctrl-C."""


def _start(out: Path, name: str, args: list[str], ready: str, env: dict) -> Proc:
    return Proc(name, args, out, ready=ready, env=env)


def run_soak(out: Path, minutes: float | None, interval: float, warmup: float, rate: float, scenario: str, scheme: str,
             overrides: tuple[str, ...] = (), code: str | None = None, json_out: str | None = None,
             log=print, setpoints: int | None = None) -> dict:
    from ..model.scenario import load_scenario

    # With a count (``minutes`` None) the run lasts as long as the setpoints take: a loaded machine sends them late.
    duration = minutes * 60.0 if setpoints is None else math.inf
    nominal = duration if setpoints is None else 2.0 * setpoints / rate
    sc = load_scenario(scenario, list(overrides))
    # The vehicle's TTIs cover the whole run (its boundaries are breakpoints too), with a minute to spare.
    n_tti = max(sc.timing.n_tti, int(math.ceil((nominal + 60.0) / (sc.timing.tti * sc.emulation.time_scale))))
    sets = [x for o in (*overrides, f"timing.n_tti={n_tti}") for x in ("--set", o)]
    env = dict(ENV)
    if code:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(code).resolve()), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep)
        env["PYTHONSAFEPATH"] = "1"      # python -m puts the working directory first otherwise, before DIR
    epoch = time.time() + 3.0
    clock = SharedClock(epoch, sc.emulation.time_scale)
    common = ["--scenario", scenario, "--scheme", scheme, "--epoch", f"{epoch:.6f}", *sets]
    result: dict = {"minutes": minutes, "setpoints": setpoints, "interval_s": interval, "warmup_s": warmup,
                    "rate_hz": rate, "scenario": scenario, "scheme": scheme, "overrides": list(overrides),
                    "n_tti": n_tti, "code": str(Path(code).resolve()) if code else None, "pids": {}, "samples": [],
                    "stopped_by": None}
    gcss: dict[str, Gcs] = {}

    def term(_signum, _frame):
        raise _Stop()

    old_term = signal.signal(signal.SIGTERM, term)
    try:
        with processes() as procs:
            named: dict[str, Proc] = {}
            try:
                for chain in CHAINS:
                    pport, vport = free_port(), free_port()
                    veh = _start(out, f"vehicle-{chain}",
                                 ["vehicle", *common, "--listen", f"udpin:127.0.0.1:{vport}",
                                  *(["--queue", "hold"] if chain == "egress" else [])], "stub sysid 1", env)
                    procs.append(veh)
                    proxy = _start(out, f"proxy-{chain}",
                                   ["proxy", *common, "--gcs", f"udpin:127.0.0.1:{pport}",
                                    "--vehicle", f"udpout:127.0.0.1:{vport}",
                                    "--summary", str(out / f"proxy-{chain}.json"),
                                    *(["--egress-queue", "vaqom"] if chain == "egress" else [])], "ready", env)
                    procs.append(proxy)
                    named[proxy.name], named[veh.name] = proxy, veh
                    gcss[chain] = Gcs(("127.0.0.1", pport))
                for p in procs:
                    p.wait_ready(READY_S)
                result["pids"] = {name: p.popen.pid for name, p in named.items()}
                heard = {chain: {"position_reports": 0, "last_velocity": None} for chain in CHAINS}
                for gcs in gcss.values():
                    gcs.send(gcs.pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)))
                    gcs.arm_guided()
                    gcs.sock.setblocking(False)
                time.sleep(max(0.0, epoch - time.time()))
                t0 = time.time()
                period = 1.0 / rate
                next_cc, next_sample, sent = t0, t0, 0
                last_cpu: dict[str, float | None] = {}
                last_t: float | None = None
                while True:
                    now = time.time()
                    if now >= next_sample:
                        sample = {"t": round(now - t0, 3), "cc_sent": sent, "procs": {}}
                        for name, p in named.items():
                            pid = p.popen.pid
                            rss, cpu = rss_mb(pid), cpu_s(pid)
                            prev = last_cpu.get(name)
                            dt = now - last_t if last_t is not None and now > last_t else None
                            sample["procs"][name] = {
                                "alive": p.alive(), "rss_mb": rss, "cpu_s": cpu,
                                "cpu_pct": 100.0 * (cpu - prev) / dt if None not in (cpu, prev, dt) else None}
                            last_cpu[name] = cpu
                        last_t = now
                        sample["heard"] = {c: dict(h) for c, h in heard.items()}
                        result["samples"].append(sample)
                        cols = [f"{name} {_mb(s['rss_mb'])} MB {_pct(s['cpu_pct'])}"
                                for name, s in sample["procs"].items()]
                        log(f"  t {sample['t']:7.0f} s  " + "  ".join(cols))
                        if json_out:
                            write_json_atomic(json_out, result)
                        if now - t0 >= duration - 1e-6 or setpoints is not None and sent >= setpoints:
                            break
                        # The next on the grid of samples from t0 (a stalled loop skips the ones it missed).
                        next_sample = min(t0 + interval * (math.floor((now - t0) / interval + 1e-9) + 1), t0 + duration)
                        if not all(p.alive() for p in named.values()):
                            result["stopped_by"] = "a process exited"
                            break
                    if now >= next_cc and (setpoints is None or sent < setpoints):
                        # Stamped with its scheduled generation time; a late loop makes the next one late, never two
                        # of one millisecond.
                        w = 2 * math.pi * (next_cc - t0) / TURN_S
                        v = (SPEED * math.cos(w), SPEED * math.sin(w), 0.0)
                        boot = clock.boot_ms(clock.emulated(next_cc))
                        for gcs in gcss.values():
                            gcs.send(gcs.pack(cc_message(v, boot)))
                            if sent % int(rate) == 0:      # and a HEARTBEAT a second, as a GCS does
                                gcs.send(gcs.pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID,
                                                                              0, 0, 4, 3)))
                        sent += 1
                        next_cc += period
                        if setpoints is not None and sent >= setpoints:
                            next_sample = now          # the last one sent: the closing sample at once
                    for chain, gcs in gcss.items():
                        _drain(gcs, heard[chain])
                    time.sleep(max(0.0, min(next_cc, next_sample) - time.time()))
            except (KeyboardInterrupt, _Stop) as e:
                result["stopped_by"] = "SIGINT" if isinstance(e, KeyboardInterrupt) else "SIGTERM"
            # SIGTERM to each (its summary written), SIGKILL past STOP_S; processes() kills any left on the way out.
            result["exit_codes"] = {name: _stop(p) for name, p in named.items()}
    finally:
        signal.signal(signal.SIGTERM, old_term)
        for gcs in gcss.values():
            gcs.close()
    result["growth"] = {name: growth(result["samples"], name, warmup) for name in result["pids"]}
    result["summaries"] = {}
    for chain in CHAINS:
        px = read_json(out / f"proxy-{chain}.json") or {}
        result["summaries"][f"proxy-{chain}"] = {
            k: px.get(k) for k in ("partial", "cc_received", "cc_delivered", "cc_lost", "cc_pending", "egress",
                                   "held")}
    if json_out:
        write_json_atomic(json_out, result)
    return result


def _stop(p: Proc) -> int | str:
    """SIGTERM, then (the harness) SIGKILL if it has not exited within STOP_S: its exit code, or "killed"."""
    try:
        return p.stop(signal.SIGTERM, STOP_S)
    except AssertionError:
        return "killed"


def _drain(gcs: Gcs, heard: dict) -> None:
    """Read what came back (telemetry through the proxy), so the GCS's socket never fills."""
    while True:
        try:
            data = gcs.sock.recvfrom(65535)[0]
        except (BlockingIOError, ConnectionRefusedError, TimeoutError):
            return
        for msg in gcs.parser.parse_buffer(bytearray(data)) or []:
            if msg.get_type() == "LOCAL_POSITION_NED":
                heard["position_reports"] += 1
                heard["last_velocity"] = [round(msg.vx, 3), round(msg.vy, 3), round(msg.vz, 3)]


def _mb(x):
    return "  -  " if x is None else f"{x:5.1f}"


def _pct(x):
    return "(cpu  -  )" if x is None else f"(cpu {x:4.1f}%)"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=60.0, help="wall minutes of streaming (default 60)")
    p.add_argument("--setpoints", type=int, default=None, metavar="N",
                   help="stream N setpoints instead (the run's length is then N / --rate, or longer when late)")
    p.add_argument("--interval", type=float, default=None, metavar="S",
                   help="wall seconds between samples (default: 30, or a twentieth of the run if shorter)")
    p.add_argument("--warmup", type=float, default=None, metavar="S",
                   help="growth is measured from the first sample at or after this (default: 120 s, or a fifth "
                        "of the run if shorter)")
    p.add_argument("--rate", type=float, default=50.0, help="setpoints per wall second (default 50)")
    p.add_argument("--scenario", default="realistic", help="scenario of every process (default realistic)")
    p.add_argument("--scheme", default="gsrc", help="scheme of every process (default gsrc)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario overrides for every process")
    p.add_argument("--code", default=None, metavar="DIR",
                   help="put DIR first on the started processes' PYTHONPATH (another checkout's code)")
    p.add_argument("--out", default=None, metavar="FILE.json",
                   help="write the samples here (rewritten after each sample)")
    p.add_argument("--dir", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true", help="print the result as JSON at the end")


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.common import print_json
    from ..cli.main import CliError
    from ..model.scenario import load_scenario

    if not 0 < args.minutes <= 24 * 60 or not 0 < args.rate <= 1000:
        raise CliError("--minutes in (0, 1440], --rate in (0, 1000]")
    if args.setpoints is not None and not 0 < args.setpoints <= 24 * 3600 * args.rate:
        raise CliError("--setpoints in [1, a day at --rate]")
    duration = args.minutes * 60.0 if args.setpoints is None else args.setpoints / args.rate
    interval = args.interval if args.interval is not None else min(30.0, duration / 20.0)
    warmup = args.warmup if args.warmup is not None else min(120.0, duration / 5.0)
    if not 0 < interval <= duration or not 0 <= warmup < duration:
        raise CliError("--interval in (0, the run], --warmup in [0, the run)")
    if args.code is not None and not Path(args.code, "gsrc_mav").is_dir():
        raise CliError(f"--code: no gsrc_mav package in {args.code}")
    try:
        load_scenario(args.scenario, args.overrides)   # a bad scenario is a one-line error before anything starts
    except Exception as e:
        raise CliError(f"--scenario/--set: {e}") from None
    log = (lambda *a: None) if args.json else print
    length = f"{args.minutes:g} min" if args.setpoints is None else f"{args.setpoints} setpoints"
    log(f"bench soak: {length} at time_scale 1, {args.rate:g} setpoints/s to two chains "
        f"(plain: proxy -> vehicle; egress: proxy --egress-queue vaqom -> vehicle --queue hold), scenario "
        f"{args.scenario}, scheme {args.scheme}{', code ' + args.code if args.code else ''}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.dir) if args.dir else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        r = run_soak(out, args.minutes if args.setpoints is None else None, interval, warmup, args.rate,
                     args.scenario, args.scheme, tuple(args.overrides), args.code, args.out, log, args.setpoints)
    if args.json:
        print_json(r)
        return 0 if r["stopped_by"] is None else 1
    print(f"RSS growth after the warm-up ({warmup:g} s):")
    for name, g in r["growth"].items():
        if g["growth_mb"] is None:
            print(f"  {name:16s} no samples after the warm-up")
            continue
        slope = "-" if g["slope_mb_per_h"] is None else f"{g['slope_mb_per_h']:+.1f} MB/h"
        if g["slope_b_per_setpoint"] is not None:
            slope += f", {g['slope_b_per_setpoint']:+.1f} B per setpoint"
        print(f"  {name:16s} {g['rss_from_mb']:6.1f} -> {g['rss_to_mb']:6.1f} MB ({g['growth_mb']:+.1f} MB over "
              f"{(g['to_t'] - g['from_t']) / 60:.1f} min; slope {slope})")
    for name, s in r["summaries"].items():
        eg = s.get("egress") or {}
        print(f"  {name}: C&C received {s.get('cc_received')}, delivered {s.get('cc_delivered')}, lost "
              f"{s.get('cc_lost')}" + (f"; egress sent {eg.get('sent')}" if eg else ""))
    last = r["samples"][-1]["heard"] if r["samples"] else {}
    print("  position reports heard: " + ", ".join(f"{c} {h['position_reports']} (last v {h['last_velocity']})"
                                                   for c, h in last.items()))
    if r["stopped_by"]:
        print(f"  stopped early: {r['stopped_by']}")
    return 0 if r["stopped_by"] is None else 1
