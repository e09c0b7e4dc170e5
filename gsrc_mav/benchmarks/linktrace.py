"""The linktrace round trip: a trace in, the proxy replaying it, the vehicle side's log read back per bin.

A trace of four 1 s bins (loss 0.05, 0.3, 0, 0.1 in runs of 1, 3, -, 2), the proxy in this process on a fake clock
at time_scale 1 (so the log's time is the emulated time) carrying the GCS's HEARTBEATs over it, the vehicle side's
tlog through ``linktrace``; per bin the trace's loss beside what came back, and whether it lies within four standard
errors of a Gilbert chain's loss over that many frames (docs/linktrace.md, "The round trip").
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

from emulator.forward import Side, Tlog
from emulator.proxy import Proxy, ProxyConfig

from ..mavlink.endpoint import MemoryEndpoint
from ..mavlink.frames import cc_message, mavlink2
from ..model.linktrace import extract, fit, read_trace
from ..model.scenario import load_scenario

EPOCH = 1e9
RATE = 500.0          # GCS frames per emulated second
# Per 1 s bin: (lost of 1000, run length): rates 0.05, 0.3, 0, 0.1 with mean bursts 1, 3, -, 2.
BINS = ((50, 1), (300, 3), (0, 1), (100, 2))


def write_trace_file(path, bins=BINS):
    """A trace of 1000 frames a 1 s bin of the GCS (255, 190), each bin (lost, run length): its lost frames in runs
    of that length."""
    rows = ["system,component,t_s,expected,lost,runs"]
    for j, (lost, run) in enumerate(bins):
        rows.append(f"255,190,{j},1000,{lost},{' '.join([str(run)] * (lost // run))}")
    path.write_text("# gsrc-mav linktrace 1\n# bin_s: 1\n" + "\n".join(rows) + "\n")
    return path


def drive(overrides, seconds: float, cc_every: int = 0, seed: int = 3):
    """A proxy on a fake clock at time_scale 1 (log time = emulated time): HEARTBEATs from the GCS at RATE, a C&C
    frame every ``cc_every``-th (0: none); every deadline stepped to."""
    sc = load_scenario("paper", ["emulation.time_scale=1", *overrides])
    wall = [EPOCH]
    p = Proxy(ProxyConfig(scenario=sc, scheme="tucf", epoch=EPOCH, seed=seed, guard=0.0, radio_status_hz=0),
              clock_fn=lambda: wall[0])
    now = lambda: wall[0]
    gcs, veh = MemoryEndpoint(now), MemoryEndpoint(now)
    p.attach(Side("gcs", gcs), [Side("vehicle", veh)])
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)

    def pack(msg):
        data = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return data

    def until(t_end):
        while (dl := p.next_wall()) is not None and dl <= t_end:
            wall[0] = max(wall[0], dl)
            p._release_due()
        wall[0] = max(wall[0], t_end)
        p._release_due()

    for k in range(int(seconds * RATE)):
        t = EPOCH + k / RATE
        until(t)
        if cc_every and k % cc_every == 0:
            clock = p.clock
            frame = pack(cc_message((3000.0, 2000.0, 0.0), clock.boot_ms(clock.emulated(t))))
        else:
            frame = pack(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        gcs.batch = [frame]
        p.ingress.forward(p.side_gcs)
    until(wall[0] + 1.0)
    return p, veh


def round_trip(folder: Path, seed: int = 3):
    """(the trace's fit, the bins read back from the vehicle side's log, the proxy's summary)."""
    trace = write_trace_file(folder / "in.trace")
    p, veh = drive([f"link.trace={trace}"], seconds=len(BINS), seed=seed)
    log = Tlog(folder / "vehicle.tlog")
    for wall, data in veh.sent:
        log.write(wall, data)
    log.close()
    out, _ = extract(folder / "vehicle.tlog", bin_s=1.0)
    return fit(read_trace(trace).sources[(255, 190)], 1.0), out.sources[(255, 190)], p.summary(), len(veh.sent)


def within(want, j: int, b) -> tuple[float, bool]:
    """Four standard errors of bin ``j``'s loss over ``b.expected`` frames (a Gilbert chain's loss fraction has
    variance pi (1 - pi) / n (1 + lam) / (1 - lam), lam = 1 - p - r), and whether the read-back loss lies within."""
    pi, lam = want.pi[j], 1.0 - want.p[j] - want.r[j]
    n = b.expected
    four = 4 * math.sqrt(pi * (1 - pi) / n * (1 + lam) / (1 - lam)) if pi > 0 else 0.0
    return four, abs(b.lost / n - pi) <= four + 1e-12


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=3, help="the proxy's seed (the trace's draws)")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as d:
        want, bins, summary, received = round_trip(Path(d), args.seed)
    rows = []
    for j, b in enumerate(bins[:len(BINS)]):
        four, ok = within(want, j, b)
        rows.append({"bin": j, "trace_loss": float(want.pi[j]),
                     "trace_burst": float(1 / want.r[j]) if want.pi[j] > 0 else None, "frames": b.expected,
                     "lost": b.lost, "loss": b.lost / b.expected,
                     "burst": sum(b.runs) / len(b.runs) if b.runs else None, "four_se": four, "within": ok})
    lost_link = summary["frames_trace_lost"]["gcs"]
    lost_back = sum(b.lost for b in bins)
    if args.json:
        print(json.dumps({"bins": rows, "lost_by_link": lost_link, "lost_read_back": lost_back}, indent=1))
    else:
        print("| bin | trace loss | trace mean burst | frames | lost read back | loss read back | 4 SE | within "
              "| mean burst read back |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            tb = f"{r['trace_burst']:.2f}" if r["trace_burst"] else "-"
            bb = f"{r['burst']:.2f}" if r["burst"] else "-"
            print(f"| {r['bin']} | {r['trace_loss']:.3f} | {tb} | {r['frames']} | {r['lost']} | {r['loss']:.3f} "
                  f"| {r['four_se']:.3f} | {'yes' if r['within'] else 'NO'} | {bb} |")
        print(f"frames the link lost (frames_trace_lost.gcs): {lost_link}; read back from the log: {lost_back}")
    return 0 if lost_link == lost_back and all(r["within"] for r in rows) else 1
