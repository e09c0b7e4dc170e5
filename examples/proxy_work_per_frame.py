"""CPU µs of the proxy's own work per C&C frame, no sockets: Ingress.forward and _release_due driven with a fake
clock and fake endpoints, 5000 frames/s of emulated arrival, scheme gsrc (K_max 3), trace lines included.

A figure that the machine's load barely moves (CPU time, not wall), beside ``gsrc-mav bench link``'s rates. It also
prints a hash of the trace written: same seed, same draws, same lines, so two versions of the proxy can be compared
for behaviour as well as cost.

    .venv/bin/python examples/proxy_work_per_frame.py              # CPU µs per frame, the trace's hash
    .venv/bin/python examples/proxy_work_per_frame.py --no-trace   # the same work without a trace writer
    .venv/bin/python examples/proxy_work_per_frame.py --profile    # where a frame's time goes (cProfile, top 25)
    .venv/bin/python examples/proxy_work_per_frame.py --set radio.preset=sik --set emulation.time_scale=1
"""
import argparse
import cProfile
import hashlib
import io
import os
import pstats
import time

from emulator.forward import Side
from emulator.proxy import Proxy, ProxyConfig
from emulator.trace import TraceWriter
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.scenario import load_scenario

ap = argparse.ArgumentParser()
ap.add_argument("--no-trace", action="store_true", help="no trace writer: what the rest of the work costs")
ap.add_argument("--profile", action="store_true", help="cProfile the frames, top 25 by own time")
ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                help="a scenario override (e.g. radio.preset=sik), repeatable")
opts = ap.parse_args()
sc = load_scenario("paper", opts.overrides)
wall = [1e9]
p = Proxy(ProxyConfig(scenario=sc, scheme="gsrc", epoch=1e9, guard=0.0), clock_fn=lambda: wall[0])


class Gcs:
    batch = []
    def recv(self):
        b, self.batch = self.batch, []
        return b
    def send(self, d):       # a radio's RADIO_STATUS to the GCS (a preset with status_hz: elrs)
        return True
class Veh:
    refused = 0
    last_error = None
    sent = 0
    def send(self, d):
        self.sent += 1
        return True
trace = io.StringIO()
p.attach(Side("gcs", Gcs()), [Side("vehicle", Veh())])
if not opts.no_trace:
    p.trace = TraceWriter(os.devnull, p._trace_line, p.now)
    p.trace.f = trace
mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
N, gap = 20000, 1 / 5000
frames = []
for k in range(N):
    frames.append(cc_message((3000.0, 2000.0, 0.0), int(k * gap * 1000)).pack(mav))
    mav.seq = (mav.seq + 1) % 256      # new frames, not copies
profile = cProfile.Profile() if opts.profile else None
t0 = time.process_time()
if profile is not None:
    profile.enable()
for k in range(N):
    wall[0] = 1e9 + k * gap
    p.side_gcs.ep.batch = [frames[k]]
    p.ingress.forward(p.side_gcs)
    p._release_due()
    if p.trace is not None and p.trace.backlog:
        p.trace.slack(wall[0], p.next_wall())
wall[0] += 1.0
p._release_due()
if p.trace is not None:
    p.trace.drain(float("inf"))
if profile is not None:
    profile.disable()
cpu = time.process_time() - t0
if profile is not None:
    pstats.Stats(profile).sort_stats("tottime").print_stats(25)
lines = trace.getvalue().count("\n")
print("trace sha1", hashlib.sha1(trace.getvalue().encode()).hexdigest()[:12], end="; ")
print(f"{cpu / N * 1e6:.1f} CPU us per C&C frame; released {p.vehicle.sent}, lost {p.link.cc.lost}, "
      f"trace lines {lines}")
