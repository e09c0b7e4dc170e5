"""CPU µs of the proxy's own work per C&C frame, no sockets: Proxy._from_gcs and _release_due driven with a fake
clock and fake endpoints, 5000 frames/s of emulated arrival, scheme gsrc (K_max 3), trace lines included.

A figure that the machine's load barely moves (CPU time, not wall), beside ``gsrc-mav bench link``'s rates. It also
prints a hash of the trace written: same seed, same draws, same lines, so two versions of the proxy can be compared
for behaviour as well as cost. Runs against an older checkout too (PYTHONPATH=that checkout): ``guard`` is optional.

    .venv/bin/python examples/proxy_work_per_frame.py
"""
import dataclasses
import hashlib
import io
import time

from emulator.proxy import Proxy, ProxyConfig
from gsrc_mav.mavlink.frames import cc_message, mavlink2
from gsrc_mav.model.scenario import load_scenario

sc = load_scenario("paper")
wall = [1e9]
kw = {"guard": 0.0} if "guard" in {f.name for f in dataclasses.fields(ProxyConfig)} else {}
p = Proxy(ProxyConfig(scenario=sc, scheme="gsrc", epoch=1e9, trace="/dev/null", **kw), clock_fn=lambda: wall[0])


class Gcs:
    batch = []
    def recv(self):
        b, self.batch = self.batch, []
        return b
class Veh:
    refused, last_error, sent = 0, None, 0
    def send(self, d):
        self.sent += 1
        return True
p.gcs, p.vehicle, p._trace = Gcs(), Veh(), io.StringIO()
mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
N, gap = 20000, 1 / 5000
frames = [cc_message((3000.0, 2000.0, 0.0), int(k * gap * 1000)).pack(mav) for k in range(N)]
t0 = time.process_time()
for k in range(N):
    wall[0] = 1e9 + k * gap
    p.gcs.batch = [frames[k]]
    p._from_gcs()
    p._release_due()
    if hasattr(p, "_trace_slack") and p._trace_backlog:
        p._trace_slack(wall[0])
wall[0] += 1.0
p._release_due()
if hasattr(p, "_drain_trace"):
    p._drain_trace(float("inf"))
cpu = time.process_time() - t0
lines = p._trace.getvalue().count("\n")
print("trace sha1", hashlib.sha1(p._trace.getvalue().encode()).hexdigest()[:12], end="; ")
print(f"{cpu / N * 1e6:.1f} CPU us per C&C frame; released {p.vehicle.sent}, lost {p.link.lost}, trace lines {lines}")
