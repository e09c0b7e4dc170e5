"""Fuzz the vehicle's port and the proxy's two sides; each process's counters checked against an independent parser.

Malformed and hostile datagrams (gsrc_mav/fuzz.py's kinds), interleaved with valid traffic.

Every target runs as its own process (``python -m gsrc_mav ...``) on free loopback ports. Every ``sync`` datagrams
the fuzzer sends a marker a live process must answer (a COMMAND_ACK, or a forwarded HEARTBEAT) and waits for it:
that shows the process alive and answering throughout, bounds what is in flight (so the kernel drops nothing),
and times the answer. At the end the process is sent SIGTERM and its summary is compared with what
:func:`gsrc_mav.mavlink.fuzz.expected` (a fresh pymavlink parser per datagram) says it should have counted.
"""

from __future__ import annotations

import argparse
import collections
import math
import signal
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from ..mavlink.frames import cc_message
from ..mavlink.frames import mavlink2 as m
from ..mavlink.fuzz import Corpus, expected
from .harness import (
    Gcs,
    bound_port,
    free_port,
    processes,
    read_json,
    read_jsonl,
    start_proxy,
    start_vehicle,
    udp_socket,
)

# A channel that always decodes at once (tests/conftest.py's PERFECT): every C&C reaches the vehicle.
PERFECT = ["--set", "channel.power_dbm=100", "--set", "channel.noise_dbm=-200", "--set", "channel.bandwidth_hz=1e15"]
SYNC_COMMAND = m.MAV_CMD_DO_SET_SERVO       # not in the corpus: its ACK answers the fuzzer's sync and nothing else
CC_EVERY = 5                                # a valid C&C of our own every this many datagrams
CC_BOOT_MS0 = 5_000_000                     # our C&C's time_boot_ms start here, far from the corpus's 0..10 000 ms


def _rtt_ms(rtts: list[float]) -> dict:
    if not rtts:
        return {"n": 0, "p50": None, "max": None}
    a = np.asarray(rtts) * 1e3
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "max": float(a.max())}


def _frames_of(datagrams: list[bytes], dialect) -> collections.Counter:
    out: collections.Counter = collections.Counter()
    for d in datagrams:
        out.update(f for f, _ in expected(d, dialect).frames)
    return out


def _passes(frame: bytes, dialect, side: str, gcs_source: tuple[int, int], vehicle: int = 1) -> bool:
    """Whether MAVLink's routing lets a valid frame through the proxy from ``side`` (mavlink.io's rules, read here
    on pymavlink's decode of the frame, apart from the proxy's own reading of the target): one without a target or
    to system 0 goes through; from the GCS, one to the vehicle's system; from the vehicle, one to the GCS's source
    (its component, or component 0)."""
    msg = dialect.MAVLink(None).decode(bytearray(frame))
    system = getattr(msg, "target_system", 0)
    comp = getattr(msg, "target_component", 0)
    if side == "gcs":
        return system in (0, vehicle)
    return system == 0 or (system == gcs_source[0] and comp in (0, gcs_source[1]))


def _drain(sock: socket.socket, into: list[bytes], until: bytes | None = None, timeout: float = 2.0) -> bool:
    """Read datagrams into ``into``; with ``until``, stop once a datagram holding those bytes came (True)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        sock.settimeout(max(1e-3, deadline - time.time()) if until is not None else 0.05)
        try:
            data = sock.recvfrom(65535)[0]
        except TimeoutError:
            if until is None:
                return True
            continue
        except ConnectionRefusedError:
            continue
        into.append(data)
        if until is not None and until in data:
            return True
    return until is None


def fuzz_vehicle(out: Path, n: int, seed: int, sync: int = 50, sync_timeout: float = 2.0) -> dict:
    """The vehicle's port: corpus + our C&C; the vehicle armed in GUIDED so that valid setpoints are flown. A sync
    unanswered within ``sync_timeout`` wall seconds counts as missed."""
    port = free_port()
    corpus = Corpus(np.random.default_rng(seed), "gcs")
    kinds: collections.Counter = collections.Counter()
    sent: list[bytes] = []
    ours: list[float] = []                  # t_gen of our valid C&C
    rtts: list[float] = []
    syncs_missed = 0
    with processes() as procs:
        veh = start_vehicle(out, port, "--epoch", f"{time.time():.6f}", "--set", "timing.n_tti=20")
        procs.append(veh)
        gcs = Gcs(("127.0.0.1", port))
        try:
            gcs.send(gcs.pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)))
            gcs.arm_guided()
            for k in range(n):
                if k % CC_EVERY == 0:
                    boot = CC_BOOT_MS0 + k
                    data = gcs.pack(cc_message((1000.0, -1000.0, 0.0), boot))
                    ours.append(boot / 1000.0 / 100.0)          # from_boot_ms at time_scale 100
                    kind = "valid_cc"
                else:
                    kind, data = corpus.datagram()
                kinds[kind] += 1
                sent.append(data)
                gcs.send(data)
                if (k + 1) % sync == 0:
                    ack, rtt = gcs.ack(SYNC_COMMAND, 1, 1500, timeout=sync_timeout)
                    syncs_missed += ack is None
                    rtts.append(rtt)
            ack, rtt = gcs.ack(SYNC_COMMAND, 1, 1500, timeout=sync_timeout)
            syncs_missed += ack is None
            alive = veh.alive()
            rc = veh.stop(signal.SIGTERM)
        finally:
            gcs.close()
    summary = read_json(out / "vehicle" / "vehicle.json")
    track = read_jsonl(out / "vehicle" / "track.jsonl")
    exp = [expected(d) for d in sent]
    setpoints_for_us = 0
    unknown = 0
    for e in exp:
        for f, mid in e.frames:
            if mid == m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
                msg = m.MAVLink(None).decode(bytearray(f))
                setpoints_for_us += msg.target_system in (0, 1) and msg.target_component in (0, 1)
            elif mid not in m.mavlink_map:
                unknown += 1
    arrivals = {r["t_gen"] for r in track if r.get("event") == "arrival"}
    return {
        "target": "vehicle", "datagrams": n, "seed": seed, "kinds": dict(sorted(kinds.items())),
        "alive": alive, "exit_code": rc, "syncs_missed": syncs_missed, "sync_rtt_ms": _rtt_ms(rtts),
        "expected_bad": sum(e.bad for e in exp), "counted_bad": summary["bad_frames"],
        "counted_by_reason": summary["frames_dropped_malformed"],
        "expected_unknown": unknown, "counted_unknown": summary["frames_unknown_msgid"],
        "expected_setpoints": setpoints_for_us, "counted_setpoints": summary["setpoints_received"],
        "setpoints_accounted": summary["setpoints_received"] == summary["setpoints_accepted"]
        + summary["setpoints_rejected"] + summary["setpoints_ignored_not_offboard"] + summary["duplicates_dropped"],
        "valid_cc_sent": len(ours), "valid_cc_flown": sum(1 for t in ours if any(math.isclose(t, a, rel_tol=1e-12)
                                                                                  for a in arrivals)),
        "handler_errors": summary["handler_errors"], "first_handler_error": summary["first_handler_error"],
        "datagrams_repeated": summary["datagrams_repeated"],
        "partial": summary["partial"],
    }


def fuzz_proxy(out: Path, n: int, seed: int, side: str, sync: int = 50, sync_timeout: float = 2.0) -> dict:
    """One side of the proxy (``gcs`` or ``vehicle``): corpus + valid traffic; what comes out of the other side
    must be exactly the valid frames that went in, and the proxy's rejections those of the independent parser."""
    from emulator.frames import dialect  # the proxy's dialect (ardupilotmega): its unknown ids are not ours

    corpus = Corpus(np.random.default_rng(seed), side)
    kinds: collections.Counter = collections.Counter()
    sent: list[bytes] = []
    got: list[bytes] = []
    rtts: list[float] = []
    syncs_missed = 0
    vehicle_sock = udp_socket()
    gcs = Gcs(("127.0.0.1", 0))
    mav_veh = m.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        with processes() as procs:
            proxy = start_proxy(out, "udpin:127.0.0.1:0", f"udpout:127.0.0.1:{vehicle_sock.getsockname()[1]}",
                                "--epoch", f"{time.time():.6f}", "--radio-status-hz", "0", *PERFECT)
            procs.append(proxy)
            gcs.dest = ("127.0.0.1", bound_port(proxy))
            # Both sides learn of each other: the GCS speaks first (udpin), the vehicle answers the proxy's socket.
            hello = gcs.pack(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
            gcs.send(hello)
            vehicle_sock.settimeout(5.0)
            _, proxy_vehicle_side = vehicle_sock.recvfrom(65535)
            src, dst = (gcs.sock, gcs.dest) if side == "gcs" else (vehicle_sock, proxy_vehicle_side)
            sink = vehicle_sock if side == "gcs" else gcs.sock
            mav_src = gcs.mav if side == "gcs" else mav_veh

            def send(data: bytes) -> None:
                sent.append(data)
                src.sendto(data, dst)

            def marker(j: int) -> bytes:
                # A HEARTBEAT whose custom_mode is the sync number: forwarded at once, recognisable at the sink.
                return bytes(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, 8, 0, 0xA5000000 + j, 4, 3).pack(mav_src))

            for k in range(n):
                if side == "gcs" and k % CC_EVERY == 0:
                    kind, data = "valid_cc", bytes(cc_message((1000.0, -1000.0, 0.0), k).pack(gcs.mav))
                elif side == "vehicle" and k % CC_EVERY == 0:
                    kind, data = "valid_position", bytes(m.MAVLink_local_position_ned_message(
                        k, 80.0, 80.0, -20.0, 1.0, 2.0, 0.0).pack(mav_veh))
                else:
                    kind, data = corpus.datagram()
                kinds[kind] += 1
                send(data)
                if (k + 1) % sync == 0:
                    mk = marker(k)
                    t0 = time.perf_counter()
                    send(mk)
                    ok = _drain(sink, got, until=mk, timeout=sync_timeout)
                    rtts.append(time.perf_counter() - t0)
                    syncs_missed += not ok
            mk = marker(n)
            send(mk)
            syncs_missed += not _drain(sink, got, until=mk, timeout=sync_timeout)
            time.sleep(0.1)                       # the last C&C releases (t_CC is ~1e-15 s, the loop's spin is not)
            _drain(sink, got)
            alive = proxy.alive()
            rc = proxy.stop(signal.SIGTERM)
    finally:
        vehicle_sock.close()
        gcs.close()
    summary = read_json(out / "proxy.json")
    trace = read_jsonl(out / "proxy-trace.jsonl")
    exp = [expected(d, dialect) for d in sent]
    # The greeting went before the fuzz: in neither. A valid frame addressed to a system the other side does not
    # have is the router's to drop (docs/design.md §4, "The proxy as a composition"): not expected out.
    frames_in = _frames_of(sent, dialect)
    passes = {f: _passes(f, dialect, side, (gcs.mav.srcSystem, gcs.mav.srcComponent)) for f in frames_in}
    want = collections.Counter({f: k for f, k in frames_in.items() if passes[f]})
    routed_away = sum(k for f, k in frames_in.items() if not passes[f])
    have = _frames_of(got, dialect)
    cc_id = m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
    lpn_id = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    finite_positions = 0
    for e in exp:
        for f, mid in e.frames:
            if mid == lpn_id:
                msg = dialect.MAVLink(None).decode(bytearray(f))
                finite_positions += all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
    report = {
        "target": f"proxy-{side}", "datagrams": n, "seed": seed, "kinds": dict(sorted(kinds.items())),
        "alive": alive, "exit_code": rc, "syncs_missed": syncs_missed, "sync_rtt_ms": _rtt_ms(rtts),
        "expected_bad": sum(e.bad for e in exp), "counted_bad": summary[f"malformed_dropped_{side}"],
        "counted_by_reason": summary["frames_dropped_malformed"][side],
        "valid_frames_in": sum(want.values()), "valid_frames_out": sum(have.values()),
        "frames_out_equal_frames_in": have == want,
        "expected_routed_away": routed_away,
        "routed_away": sum(summary["router"][k] for k in ("to_unknown", "to_own_side", "vehicle_to_vehicle")),
        "partial": summary["partial"],
    }
    if side == "gcs":
        report.update(expected_cc=sum(1 for e in exp for f, mid in e.frames if mid == cc_id and passes[f]),
                      cc_received=summary["cc_received"],
                      cc_delivered=summary["cc_delivered"], trace_delivered=sum(1 for t in trace if t["delivered"]),
                      cc_decode_errors=summary["cc_decode_errors"])
    else:
        report.update(expected_positions=finite_positions, position_reports=summary["position_reports"],
                      position_decode_errors=summary["position_decode_errors"])
    return report


TARGETS = ("vehicle", "proxy-gcs", "proxy-vehicle")


def run_target(target: str, out: Path, n: int, seed: int, sync_timeout: float = 2.0) -> dict:
    """One target's report; a sync unanswered within ``sync_timeout`` wall seconds is missed (the suite waits
    long: it checks that every sync is answered, not how fast, which this benchmark reports)."""
    out.mkdir(parents=True, exist_ok=True)
    if target == "vehicle":
        return fuzz_vehicle(out, n, seed, sync_timeout=sync_timeout)
    return fuzz_proxy(out, n, seed, target.split("-", 1)[1], sync_timeout=sync_timeout)


def check(report: dict) -> list[str]:
    """What is wrong with one target's report (empty: the target passed)."""
    bad = []
    if not report["alive"]:
        bad.append(f"{report['target']}: not alive at the end")
    if report["syncs_missed"]:
        bad.append(f"{report['target']}: {report['syncs_missed']} syncs unanswered")
    if report["exit_code"] != 143 or not report["partial"]:
        bad.append(f"{report['target']}: SIGTERM gave exit {report['exit_code']}, partial {report['partial']}")
    if report["expected_bad"] != report["counted_bad"] or sum(report["counted_by_reason"].values()) != \
            report["counted_bad"]:
        bad.append(f"{report['target']}: rejections {report['counted_bad']} (by reason "
                   f"{report['counted_by_reason']}), expected {report['expected_bad']}")
    pairs = {"vehicle": [("expected_unknown", "counted_unknown"), ("expected_setpoints", "counted_setpoints"),
                         ("valid_cc_sent", "valid_cc_flown")],
             "proxy-gcs": [("expected_cc", "cc_received"), ("expected_cc", "cc_delivered"),
                           ("expected_cc", "trace_delivered"), ("valid_frames_in", "valid_frames_out"),
                           ("expected_routed_away", "routed_away")],
             "proxy-vehicle": [("expected_positions", "position_reports"), ("valid_frames_in", "valid_frames_out"),
                               ("expected_routed_away", "routed_away")]}
    for a, b in pairs[report["target"]]:
        if report[a] != report[b]:
            bad.append(f"{report['target']}: {b} = {report[b]}, expected {report[a]}")
    if report["target"] == "vehicle" and (report["handler_errors"] or not report["setpoints_accounted"]):
        bad.append(f"vehicle: handler errors {report['handler_errors']} ({report['first_handler_error']}), "
                   f"setpoints accounted {report['setpoints_accounted']}")
    if report["target"].startswith("proxy") and not report["frames_out_equal_frames_in"]:
        bad.append(f"{report['target']}: the frames out are not the valid frames in")
    return bad


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n", type=int, default=5000, help="datagrams per target (default 5000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--target", default=",".join(TARGETS), help=f"comma list of {', '.join(TARGETS)}")
    p.add_argument("--out", default=None, metavar="DIR", help="keep the processes' files here")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    from ..cli.commands.common import print_json
    from ..cli.main import CliError

    targets = [t.strip() for t in args.target.split(",") if t.strip()]
    for t in targets:
        if t not in TARGETS:
            raise CliError(f"--target: {t!r} is not one of {', '.join(TARGETS)}")
    if args.n < 1:
        raise CliError("--n: expected a positive integer")
    reports = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.out) if args.out else Path(tmp)
        for t in targets:
            t0 = time.perf_counter()
            r = run_target(t, base / t, args.n, args.seed)
            r["wall_s"] = time.perf_counter() - t0
            r["problems"] = check(r)
            reports.append(r)
    if args.json:
        print_json({"reports": reports})
    else:
        for r in reports:
            print(f"{r['target']}: {r['datagrams']} datagrams (seed {r['seed']}) in {r['wall_s']:.1f} s; "
                  f"rejected {r['counted_bad']} (expected {r['expected_bad']}) {r['counted_by_reason']}; "
                  f"sync rtt p50 {r['sync_rtt_ms']['p50']:.2f} ms max {r['sync_rtt_ms']['max']:.2f} ms; "
                  f"{'OK' if not r['problems'] else 'PROBLEMS: ' + '; '.join(r['problems'])}")
            print(f"  kinds: {r['kinds']}")
    return 1 if any(r["problems"] for r in reports) else 0
