"""A logged link replayed by the proxy and read back (docs/linktrace.md, "Replayed by the proxy"): a trace of four
1 s bins in, the proxy on a fake clock carrying the GCS's HEARTBEATs over it (time_scale 1, so the log's time is the
emulated time), the vehicle side's tlog through ``linktrace``, and per bin the trace's loss beside what came out.

    python examples/trace_round_trip.py [--seed S]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from emulator.forward import Side, Tlog
from emulator.proxy import Proxy, ProxyConfig
from gsrc_mav.mavlink.endpoint import MemoryEndpoint
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.linktrace import extract, fit, read_trace
from gsrc_mav.model.scenario import load_scenario

EPOCH = 1e9
RATE = 500.0          # GCS frames per emulated second
# Per 1 s bin: (lost of 1000, run length): rates 0.05, 0.3, 0, 0.1 with mean bursts 1, 3, -, 2.
BINS = ((50, 1), (300, 3), (0, 1), (100, 2))



def write_trace_file(path, bins=BINS):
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        want, bins, summary, _ = round_trip(Path(d), args.seed)
    print("| bin | trace loss | trace mean burst | frames | lost read back | loss read back | mean burst read back |")
    print("|---|---|---|---|---|---|---|")
    for j, b in enumerate(bins[:len(BINS)]):
        burst = f"{1 / want.r[j]:.2f}" if want.pi[j] > 0 else "-"
        back = f"{sum(b.runs) / len(b.runs):.2f}" if b.runs else "-"
        print(f"| {j} | {want.pi[j]:.3f} | {burst} | {b.expected} | {b.lost} | {b.lost / b.expected:.3f} | {back} |")
    print(f"frames the link lost (summary frames_trace_lost.gcs): {summary['frames_trace_lost']['gcs']}; "
          f"read back: {sum(b.lost for b in bins)}")


if __name__ == "__main__":
    main()
