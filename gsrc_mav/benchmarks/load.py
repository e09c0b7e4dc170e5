"""Load: C&C at a multiple of the scenario's rate through the proxy to the vehicle, under a flood of other traffic.

One GCS (this process) arms the vehicle through the proxy, then for ``--duration`` wall seconds sends C&C at
``--cc-factor`` times one per TTI (stamped with their generation time on the shared clock) and, every 100 ms, a
COMMAND_LONG whose COMMAND_ACK it times: the vehicle's responsiveness through the proxy during the flood. A second
process floods the proxy's GCS side with other traffic (valid non-C&C frames, unknown message ids, garbage) at
``--flood-rate`` datagrams/s (0: as fast as it can). Recorded: each process's peak RSS (VmHWM), every drop counter
(the proxy's bounded C&C queue, its rejections, the kernel's socket-buffer drops from /proc/net/udp), the ACK round
trips, and whether the proxy's trace agrees with its counters.
"""

from __future__ import annotations

import argparse
import multiprocessing
import signal
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from ..mavlink.clock import SharedClock
from ..mavlink.frames import cc_message
from ..mavlink.frames import mavlink2 as m
from ..mavlink.fuzz import Corpus
from .harness import Gcs, free_port, processes, read_json, read_jsonl, start_proxy, start_vehicle

SYNC_COMMAND = m.MAV_CMD_DO_SET_SERVO
PROBE_PERIOD = 0.1          # wall seconds between COMMAND_LONG probes
FLOOD_KINDS = ("random_bytes", "truncated", "bad_crc", "bad_flags", "unknown_msgid")


def flood_datagrams(seed: int, n: int = 2000) -> list[bytes]:
    """The flood: half valid frames that are not C&C (forwarded at once), half unknown ids and garbage."""
    corpus = Corpus(np.random.default_rng(seed), "gcs")
    mav = m.MAVLink(None, srcSystem=254, srcComponent=190)
    valid = [lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
             lambda: m.MAVLink_param_request_list_message(1, 1),
             lambda: m.MAVLink_statustext_message(6, b"load " + bytes(corpus.rng.integers(97, 123, 40).tolist()))]
    out = []
    for k in range(n):
        if k % 2 == 0:
            out.append(bytes(valid[k // 2 % len(valid)]().pack(mav)))
        else:
            out.append(getattr(corpus, FLOOD_KINDS[k // 2 % len(FLOOD_KINDS)])())
    return out


def _flood(port: int, rate: float, duration: float, seed: int, counter) -> None:
    data = flood_datagrams(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", port)
    t0 = time.perf_counter()
    sent = 0
    try:
        while True:
            now = time.perf_counter() - t0
            if now >= duration:
                break
            if rate > 0 and sent >= now * rate:
                time.sleep(min(1e-3, sent / rate - now))
                continue
            for _ in range(16):
                try:
                    sock.sendto(data[sent % len(data)], dest)
                except OSError:
                    pass
                sent += 1
    finally:
        counter.value = sent
        sock.close()


def peak_rss_mib(pid: int) -> float | None:
    """VmHWM: the process's peak resident set so far."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def run_load(out: Path, duration: float = 5.0, cc_factor: float = 10.0, flood_rate: float = 0.0, seed: int = 0,
             overrides: tuple[str, ...] = (), max_inflight: int = 1024) -> dict:
    from ..model.scenario import load_scenario

    sc = load_scenario("paper", list(overrides))
    sets = [x for o in overrides for x in ("--set", o)]
    pport, vport = free_port(), free_port()
    epoch = time.time() + 2.0
    clock = SharedClock(epoch, sc.emulation.time_scale)
    cc_period = sc.timing.tti * sc.emulation.time_scale / cc_factor
    rtts: list[float] = []
    missed = 0
    cc_sent = 0
    ctx = multiprocessing.get_context("fork")
    flooded = ctx.Value("q", 0)
    with processes() as procs:
        veh = start_vehicle(out, vport, "--epoch", f"{epoch:.6f}", "--failsafe-timeout", "0", *sets, wait=False)
        procs.append(veh)
        proxy = start_proxy(out, f"udpin:127.0.0.1:{pport}", f"udpout:127.0.0.1:{vport}", "--epoch", f"{epoch:.6f}",
                            "--max-inflight", str(max_inflight), "--radio-status-hz", "1", *sets, wait=False)
        procs.append(proxy)
        veh.wait_ready()
        proxy.wait_ready()
        gcs = Gcs(("127.0.0.1", pport))
        flood = None
        try:
            gcs.send(gcs.pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)))
            gcs.arm_guided()
            time.sleep(max(0.0, epoch - time.time()))      # C&C are stamped on the shared clock from t = 0
            rss_before = {"proxy": peak_rss_mib(proxy.popen.pid), "vehicle": peak_rss_mib(veh.popen.pid)}
            flood = ctx.Process(target=_flood, args=(pport, flood_rate, duration, seed, flooded), daemon=True)
            flood.start()
            t0 = time.time()
            next_cc, next_probe = t0, t0 + PROBE_PERIOD
            while time.time() < t0 + duration:
                now = time.time()
                if now >= next_cc:
                    # Stamped with its scheduled generation time, as the BS stamps t_{i-1}: a probe that held the
                    # loop up makes the next C&C late, never two of one millisecond (which the vehicle would keep
                    # once, as copies of one command).
                    gcs.send(gcs.pack(cc_message((1000.0, 500.0, 0.0), clock.boot_ms(clock.emulated(next_cc)))))
                    cc_sent += 1
                    next_cc += cc_period
                elif now >= next_probe:
                    ack, rtt = gcs.ack(SYNC_COMMAND, 1, 1500, timeout=1.0)
                    missed += ack is None
                    if ack is not None:
                        rtts.append(rtt)
                    next_probe = time.time() + PROBE_PERIOD
                else:
                    time.sleep(min(next_cc, next_probe) - now)
            flood.join(10.0)
            time.sleep(0.5)                                  # the last C&C leave the link
            rss = {"proxy": peak_rss_mib(proxy.popen.pid), "vehicle": peak_rss_mib(veh.popen.pid)}
            alive = {"proxy": proxy.alive(), "vehicle": veh.alive()}
            codes = {"proxy": proxy.stop(signal.SIGTERM), "vehicle": veh.stop(signal.SIGTERM)}
        finally:
            if flood is not None and flood.is_alive():
                flood.kill()
            gcs.close()
    px = read_json(out / "proxy.json")
    vs = read_json(out / "vehicle" / "vehicle.json")
    trace = read_jsonl(out / "proxy-trace.jsonl")
    a = np.asarray(rtts) * 1e3 if rtts else np.zeros(0)
    final = px["cc_delivered"] + px["cc_lost"] + px["cc_send_failed"] + px["cc_pending"]
    return {
        "duration_s": duration, "cc_factor": cc_factor, "cc_rate_hz": 1.0 / cc_period, "cc_sent": cc_sent,
        "flood_rate_target": flood_rate, "flood_sent": int(flooded.value),
        "flood_rate_achieved": flooded.value / duration, "max_inflight": max_inflight,
        "alive": alive, "exit_codes": codes,
        "ack_rtt_ms": {"n": int(a.size), "missed": missed,
                       "p50": float(np.percentile(a, 50)) if a.size else None,
                       "p99": float(np.percentile(a, 99)) if a.size else None,
                       "max": float(a.max()) if a.size else None},
        "peak_rss_mib": rss, "rss_before_flood_mib": rss_before,
        "kernel_drops": {"proxy_gcs_side": px["kernel_drops"]["gcs"], "proxy_vehicle_side":
                         px["kernel_drops"]["vehicle"], "vehicle": vs["kernel_drops"]},
        "proxy": {k: px[k] for k in ("cc_received", "cc_delivered", "cc_lost", "cc_send_failed", "cc_pending",
                                     "queue_drops", "malformed_dropped_gcs", "frames_gcs_to_vehicle",
                                     "frames_vehicle_to_gcs", "send_errors")},
        "vehicle": {k: vs[k] for k in ("setpoints_received", "setpoints_accepted", "duplicates_dropped",
                                       "commands", "bad_frames", "frames_in", "handler_errors")},
        "trace_lines": len(trace),
        # Every C&C the proxy took in has one trace line, and its fate adds up; the rest were refused at the
        # bounded queue (queue_drops) or never reached the proxy (the kernel's drops on its port).
        "trace_consistent": len(trace) == px["cc_received"] == final
        and px["cc_received"] + px["queue_drops"] <= cc_sent,
    }


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="wall seconds of load (default 10)")
    p.add_argument("--cc-factor", type=float, default=10.0, help="C&C rate as a multiple of one per TTI (10)")
    p.add_argument("--flood-rate", type=float, default=0.0, help="flood datagrams/s (default 0: as fast as it can)")
    p.add_argument("--max-inflight", type=int, default=1024, help="the proxy's bounded C&C queue (default 1024)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario overrides for both processes (the paper scenario)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.common import print_json
    from ..cli.main import CliError
    from ..model.scenario import load_scenario

    if not 0 < args.duration <= 600 or not args.cc_factor > 0 or args.flood_rate < 0 or args.max_inflight < 1:
        raise CliError("--duration in (0, 600], --cc-factor > 0, --flood-rate >= 0, --max-inflight >= 1")
    load_scenario("paper", args.overrides)       # a bad --set is a one-line error before anything starts
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        r = run_load(out, args.duration, args.cc_factor, args.flood_rate, args.seed, tuple(args.overrides),
                     args.max_inflight)
    if args.json:
        print_json(r)
        return 0
    print(f"bench load: {r['duration_s']:g} s, C&C at {r['cc_rate_hz']:.0f}/s ({r['cc_factor']:g}x), flood "
          f"{r['flood_rate_achieved']:.0f} datagrams/s ({r['flood_sent']} sent)")
    print(f"  peak RSS MiB: proxy {r['peak_rss_mib']['proxy']:.1f} (before flood "
          f"{r['rss_before_flood_mib']['proxy']:.1f}), vehicle {r['peak_rss_mib']['vehicle']:.1f} (before "
          f"{r['rss_before_flood_mib']['vehicle']:.1f})")
    ack = r["ack_rtt_ms"]

    def ms(x):
        return "-" if x is None else f"{x:.2f} ms"

    print(f"  COMMAND_LONG -> ACK through the proxy (one try, 1 s timeout): answered {ack['n']}, missed "
          f"{ack['missed']}, p50 {ms(ack['p50'])}, p99 {ms(ack['p99'])}, max {ms(ack['max'])}")
    print(f"  drops: kernel {r['kernel_drops']}, proxy queue {r['proxy']['queue_drops']}, proxy malformed "
          f"{r['proxy']['malformed_dropped_gcs']}; C&C sent {r['cc_sent']}, proxy received "
          f"{r['proxy']['cc_received']}, delivered {r['proxy']['cc_delivered']}, lost {r['proxy']['cc_lost']}")
    print(f"  trace consistent: {r['trace_consistent']}; alive {r['alive']}; exit codes {r['exit_codes']}")
    return 0 if r["trace_consistent"] and all(r["alive"].values()) else 1
