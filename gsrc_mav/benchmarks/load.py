"""Load: C&C at a multiple of the scenario's rate through the proxy to the vehicle, under a flood of other traffic.

One GCS (this process) arms the vehicle through the proxy, then for ``--duration`` wall seconds sends C&C at
``--cc-factor`` times one per TTI (stamped with their generation time on the shared clock) and, every 100 ms, a
COMMAND_LONG whose COMMAND_ACK it times: the vehicle's responsiveness through the proxy during the flood. A second
process floods the proxy's GCS side with other traffic (valid non-C&C frames, unknown message ids, garbage) at
``--flood-rate`` datagrams/s (0: as fast as it can). Recorded: each process's peak RSS (VmHWM), every drop counter
(the proxy's bounded C&C queue, its rejections, the kernel's socket-buffer drops from /proc/net/udp), the ACK round
trips, and whether the proxy's trace agrees with its counters.

With a comma list of flood rates (the default: 1000, 5000, 20000) each rate gets a fresh proxy and vehicle, one
after the other in the same run, and the flood carries copies of a valid setpoint as well: every ninth datagram is
``--copies`` (60) copies of one setpoint frame from another GCS (sysid 254), the same bytes every time. What is
compared across rates: the valid setpoints of this GCS that the vehicle flew per second (arrivals in its track with
source 255/190) and both processes' peak RSS against their idle RSS. The sweep uses a channel that always decodes,
so every setpoint lost is lost to the flood, not to the channel by design. It ends with the vehicle's receive path
alone: setpoint frames handled per second when every datagram is the same 60 copies of one setpoint.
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
SWEEP_RATES = (1000.0, 5000.0, 20000.0)   # flood datagrams/s compared side by side
SWEEP_COPIES = 60                         # setpoint copies in every ninth flood datagram of the sweep
FLOOD_SETPOINT = (10.0, 0.0, 0.0)         # the flood's valid setpoint (paper frame, m/s), generated at t = 0
# A channel that always decodes with a negligible delay (mean SNR ~ 1e29, B = 1e15 Hz): the sweep's losses are the
# flood's alone.
PERFECT_CHANNEL = ("channel.power_dbm=100", "channel.noise_dbm=-200", "channel.bandwidth_hz=1e15")
GCS_SOURCE = [255, 190]                   # the Gcs of the harness: the valid setpoints counted as delivered


def flood_datagrams(seed: int, n: int = 2000, copies: int = 0) -> list[bytes]:
    """The flood: half valid frames that are not C&C (forwarded at once), half unknown ids and garbage; with
    ``copies``, every ninth datagram is instead that many copies of one valid setpoint frame (byte-identical
    datagrams, a repeating GCS gone wrong)."""
    corpus = Corpus(np.random.default_rng(seed), "gcs")
    mav = m.MAVLink(None, srcSystem=254, srcComponent=190)
    valid = [lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
             lambda: m.MAVLink_param_request_list_message(1, 1),
             lambda: m.MAVLink_statustext_message(6, b"load " + bytes(corpus.rng.integers(97, 123, 40).tolist()))]
    setpoint = bytes(cc_message(FLOOD_SETPOINT, 0).pack(mav)) * copies
    out = []
    for k in range(n):
        if copies and k % 9 == 8:
            out.append(setpoint)
        elif k % 2 == 0:
            out.append(bytes(valid[k // 2 % len(valid)]().pack(mav)))
        else:
            out.append(getattr(corpus, FLOOD_KINDS[k // 2 % len(FLOOD_KINDS)])())
    return out


def _flood(port: int, rate: float, duration: float, seed: int, copies: int, counter) -> None:
    data = flood_datagrams(seed, copies=copies)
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
             overrides: tuple[str, ...] = (), max_inflight: int = 1024, copies: int = 0,
             ack_timeout: float = 1.0) -> dict:
    """One run at one flood rate; a probe unanswered within ``ack_timeout`` wall seconds counts as missed."""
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
            flood = ctx.Process(target=_flood, args=(pport, flood_rate, duration, seed, copies, flooded), daemon=True)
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
                    ack, rtt = gcs.ack(SYNC_COMMAND, 1, 1500, timeout=ack_timeout)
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
    # A process that died mid-flood may have left no summary: its counters read as missing, never as zero.
    px = read_json(out / "proxy.json") or {}
    vs = read_json(out / "vehicle" / "vehicle.json") or {}
    trace = read_jsonl(out / "proxy-trace.jsonl")
    track = read_jsonl(out / "vehicle" / "track.jsonl")
    flown = sum(1 for r in track if r.get("event") == "arrival" and r.get("src") == GCS_SOURCE)
    a = np.asarray(rtts) * 1e3 if rtts else np.zeros(0)
    final = sum(px.get(k, 0) for k in ("cc_delivered", "cc_lost", "cc_send_failed", "cc_pending"))
    kd = px.get("kernel_drops") or {}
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
        "kernel_drops": {"proxy_gcs_side": kd.get("gcs"), "proxy_vehicle_side": kd.get("vehicle"),
                         "vehicle": vs.get("kernel_drops")},
        "proxy": {k: px.get(k) for k in ("cc_received", "cc_delivered", "cc_lost", "cc_send_failed", "cc_pending",
                                         "queue_drops", "malformed_dropped_gcs", "frames_gcs_to_vehicle",
                                         "frames_vehicle_to_gcs", "send_errors")},
        "vehicle": {k: vs.get(k) for k in ("setpoints_received", "setpoints_accepted", "duplicates_dropped",
                                           "datagrams_repeated", "commands", "bad_frames", "frames_in",
                                           "handler_errors", "first_handler_error", "partial", "error")},
        "copies": copies,
        "setpoints_flown": flown,                 # this GCS's setpoints that the vehicle flew (its track)
        "trace_lines": len(trace),
        # Every C&C the proxy took in has one trace line, and its fate adds up; the rest were refused at the
        # bounded queue (queue_drops) or never reached the proxy (the kernel's drops on its port). A flood with
        # setpoint copies adds its own C&C, so the bound by what this GCS sent holds only without them.
        "trace_consistent": bool(px) and len(trace) == px["cc_received"] == final
        and (copies > 0 or px["cc_received"] + px["queue_drops"] <= cc_sent),
    }


def vehicle_copy_rate(copies: int = SWEEP_COPIES, datagrams: int = 200, rounds: int = 5) -> float:
    """Setpoint frames per second the vehicle's receive path handles when every datagram is ``copies`` copies of
    one setpoint, the same bytes each time (in this process, no flood beside it): the best of ``rounds``."""
    from vehicle_sim.runtime import Vehicle, VehicleConfig

    from ..model.scenario import load_scenario

    sc = load_scenario("paper")
    port = free_port()
    v = Vehicle(sc, sc.scheme("tucf"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}", epoch=time.time(),
                                                     failsafe_timeout=None))
    v.action.armed, v.action.custom_mode = True, 4            # GUIDED, armed: the copies reach the setpoint path
    data = bytes(cc_message(FLOOD_SETPOINT, 1).pack(m.MAVLink(None, srcSystem=254, srcComponent=190))) * copies
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    best = 0.0
    try:
        for _ in range(rounds):
            for _ in range(datagrams):
                tx.sendto(data, ("127.0.0.1", port))
            t0, n = time.perf_counter(), 0
            while got := v.endpoint.receive():
                for stamp, msg in got:
                    v.dispatch(stamp, msg)
                    n += 1
            best = max(best, n / (time.perf_counter() - t0))
    finally:
        tx.close()
        v.endpoint.close()
        v.track.close()
    return best


def sweep(out: Path, rates=SWEEP_RATES, duration: float = 5.0, cc_factor: float = 10.0, seed: int = 0,
          overrides: tuple[str, ...] = (), max_inflight: int = 1024, copies: int = SWEEP_COPIES) -> dict:
    """One fresh proxy and vehicle per flood rate, one after the other: the valid setpoints delivered per second
    and the peak RSS at each rate, side by side (the JSON of ``gsrc-mav bench load --json``)."""
    floods = {}
    for rate in rates:
        d = out / f"flood-{rate:g}"
        d.mkdir(parents=True, exist_ok=True)
        r = run_load(d, duration, cc_factor, rate, seed, PERFECT_CHANNEL + tuple(overrides), max_inflight, copies)
        floods[f"{rate:g}"] = {
            "setpoints_sent_per_s": r["cc_sent"] / duration,
            "setpoints_delivered_per_s": r["setpoints_flown"] / duration,
            "proxy_peak_rss_mb": r["peak_rss_mib"]["proxy"],
            "vehicle_peak_rss_mb": r["peak_rss_mib"]["vehicle"],
            "proxy_idle_rss_mb": r["rss_before_flood_mib"]["proxy"],
            "vehicle_idle_rss_mb": r["rss_before_flood_mib"]["vehicle"],
            "flood_rate_achieved": r["flood_rate_achieved"],
            "kernel_drops": r["kernel_drops"],
            "ack_rtt_ms": r["ack_rtt_ms"],
            "alive": r["alive"], "exit_codes": r["exit_codes"],
            "proxy": r["proxy"], "vehicle": r["vehicle"], "trace_consistent": r["trace_consistent"],
        }
    return {"duration_s": duration, "cc_factor": cc_factor, "copies": copies, "seed": seed,
            "channel": "perfect (" + ", ".join(PERFECT_CHANNEL) + ")", "floods": floods,
            "vehicle_copy_frames_per_s": vehicle_copy_rate(max(copies, 1))}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=None,
                   help="wall seconds of load per rate (default 10 for one rate, 5 for each of a list)")
    p.add_argument("--cc-factor", type=float, default=10.0, help="C&C rate as a multiple of one per TTI (10)")
    p.add_argument("--flood-rate", type=_rates, default=SWEEP_RATES, metavar="R[,R...]",
                   help="flood datagrams/s (0: as fast as it can); a comma list runs each rate in turn, side by "
                        "side (default 1000,5000,20000)")
    p.add_argument("--copies", type=int, default=None, metavar="N",
                   help="copies of a valid setpoint in every ninth flood datagram (default: 60 for a list of "
                        "rates, 0 for one rate: the flood of other traffic alone)")
    p.add_argument("--max-inflight", type=int, default=1024, help="the proxy's bounded C&C queue (default 1024)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario overrides for both processes (the paper scenario)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true")


def _rates(text: str) -> tuple[float, ...]:
    try:
        rates = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected R or R,R,... (datagrams/s), got {text!r}") from None
    if not all(0 <= r < float("inf") for r in rates):
        raise argparse.ArgumentTypeError(f"every rate must be finite and >= 0, got {text!r}")
    return rates


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.common import print_json
    from ..cli.main import CliError
    from ..model.scenario import load_scenario

    many = len(args.flood_rate) > 1
    duration = args.duration if args.duration is not None else (5.0 if many else 10.0)
    copies = args.copies if args.copies is not None else (SWEEP_COPIES if many else 0)
    if not 0 < duration <= 600 or not args.cc_factor > 0 or args.max_inflight < 1 or not 0 <= copies <= 1000:
        raise CliError("--duration in (0, 600], --cc-factor > 0, --max-inflight >= 1, --copies in [0, 1000]")
    load_scenario("paper", args.overrides)       # a bad --set is a one-line error before anything starts
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        if many:
            r = sweep(out, args.flood_rate, duration, args.cc_factor, args.seed, tuple(args.overrides),
                      args.max_inflight, copies)
        else:
            r = run_load(out, duration, args.cc_factor, args.flood_rate[0], args.seed, tuple(args.overrides),
                         args.max_inflight, copies)
    if many:
        return _print_sweep(r, args.json)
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


def _print_sweep(r: dict, as_json: bool) -> int:
    from ..cli.commands.common import print_json

    ok = all(f["trace_consistent"] and all(f["alive"].values()) for f in r["floods"].values())
    if as_json:
        print_json(r)
        return 0 if ok else 1

    def num(x, spec):
        return "-" if x is None else format(x, spec)

    print(f"bench load: {r['duration_s']:g} s per flood rate, C&C at {r['cc_factor']:g}x the scenario's rate, every "
          f"ninth flood datagram {r['copies']} setpoint copies; channel {r['channel']}")
    print(f"  {'flood/s':>8} {'achieved':>9} {'sent/s':>7} {'delivered/s':>11} {'proxy RSS idle->peak MiB':>25} "
          f"{'vehicle RSS idle->peak MiB':>27} {'kernel drops gcs/veh':>21} alive")
    for rate, f in r["floods"].items():
        kd = f["kernel_drops"]
        print(f"  {rate:>8} {f['flood_rate_achieved']:>9.0f} {f['setpoints_sent_per_s']:>7.1f} "
              f"{f['setpoints_delivered_per_s']:>11.1f} "
              f"{num(f['proxy_idle_rss_mb'], '.1f') + ' -> ' + num(f['proxy_peak_rss_mb'], '.1f'):>25} "
              f"{num(f['vehicle_idle_rss_mb'], '.1f') + ' -> ' + num(f['vehicle_peak_rss_mb'], '.1f'):>27} "
              f"{str(kd['proxy_gcs_side']) + '/' + str(kd['vehicle']):>21} "
              f"{'yes' if all(f['alive'].values()) else f['alive']}")
    print(f"  vehicle alone, datagrams of {max(r['copies'], 1)} copies of one setpoint: "
          f"{r['vehicle_copy_frames_per_s']:.0f} setpoint frames handled per s")
    return 0 if ok else 1
