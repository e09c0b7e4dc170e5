"""What the socket processes' memory grows by, with tracemalloc: the proxy (``--egress-queue vaqom``, scheme gsrc)
and the vehicle stub driven with a fake clock and no sockets through ``--minutes`` of emulated time (realistic
scenario: T = 100 ms), 50 setpoints/s from the GCS, the vehicle's LOCAL_POSITION_NED at 4 Hz into the proxy.

Prints each one's top growers (source lines by the bytes they hold more at the end than after the first fifth of
the run) and the traced total at both moments. CPU-bound, seconds to minutes; ``gsrc-mav bench soak`` measures
RSS in real time. To compare with another checkout, put it first on the path and keep the working directory out:

    PYTHONSAFEPATH=1 PYTHONPATH=/path/to/checkout .venv/bin/python examples/memory_growers.py --minutes 20
"""
import argparse
import math
import time
import tracemalloc

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--minutes", type=float, default=20.0)
ap.add_argument("--top", type=int, default=8)
args = ap.parse_args()

import emulator  # noqa: E402
from emulator.forward import Side  # noqa: E402
from emulator.proxy import Proxy, ProxyConfig  # noqa: E402
from gsrc_mav.mavlink.clock import SharedClock  # noqa: E402
from gsrc_mav.mavlink.frames import cc_message, mavlink2  # noqa: E402
from gsrc_mav.model.scenario import load_scenario  # noqa: E402
from vehicle_sim.runtime import Vehicle, VehicleConfig  # noqa: E402

print("code:", emulator.__path__[0].rsplit("/", 1)[0])
# The vehicle's TTIs run for the whole drive, as on a long mission (the realistic scenario's n_tti is 30 s).
sc = load_scenario("realistic", [f"timing.n_tti={int(args.minutes * 600) + 10}"])
STEP, CC_EVERY, POS_EVERY = 0.005, 4, 50        # 5 ms steps: a setpoint every 20 ms, a position every 250 ms
n_steps = int(args.minutes * 60 / STEP)
gcs_mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
veh_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


TURN_S, SPEED = 60.0, 6.0                     # the setpoints trace a circle of 57 m radius, as in bench soak
RADIUS = SPEED * TURN_S / (2 * math.pi)


def velocity(t):
    w = 2 * math.pi * t / TURN_S
    return (SPEED * math.cos(w), SPEED * math.sin(w), 0.0)


def position(t):
    """Where the circle of ``velocity`` from p_0 = (80, 80, 20) has the UAV (paper frame; NED for the report)."""
    w = 2 * math.pi * t / TURN_S
    return (80.0 + RADIUS * math.sin(w), 80.0 + RADIUS * (1.0 - math.cos(w)), 20.0)


def top(snap0, snap1, what):
    filt = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen *>")]
    a, b = snap0.filter_traces(filt), snap1.filter_traces(filt)
    total0 = sum(s.size for s in a.statistics("filename")) / 1e6
    total1 = sum(s.size for s in b.statistics("filename")) / 1e6
    print(f"{what}: traced {total0:.2f} MB after {args.minutes / 5:g} min, {total1:.2f} MB after {args.minutes:g} min")
    for st in b.compare_to(a, "lineno")[:args.top]:
        fr = st.traceback[0]
        name = "/".join(fr.filename.split("/")[-2:])
        print(f"  {st.size_diff / 1e3:+9.1f} kB  {st.count_diff:+8d} blocks  {name}:{fr.lineno}")


# ---- the proxy with its egress queue --------------------------------------------------------------------------
class FakeEndpoint:
    """Counts its sends and keeps none (gsrc_mav.mavlink.endpoint.MemoryEndpoint keeps every send: a growth this
    script would measure as the proxy's)."""

    refused = clients_evicted = send_errors = 0
    last_error = None

    def __init__(self):
        self.batch, self.sent = [], 0

    def recv(self):
        b, self.batch = self.batch, []
        return b

    def send(self, data):
        self.sent += 1
        return True

    def kernel_drops(self):
        return None

    def stream_counts(self):
        return None


epoch = 1e9
wall = [epoch]
p = Proxy(ProxyConfig(scenario=sc, scheme="gsrc", epoch=epoch, guard=0.0, egress_queue="vaqom"),
          clock_fn=lambda: wall[0])
p.attach(Side("gcs", FakeEndpoint()), [Side("vehicle", FakeEndpoint())])
clock = SharedClock(epoch, 1.0)
run_egress = getattr(p.egress, "run_until_wall", None) or p.egress.run_until   # its name in later checkouts
tracemalloc.start(1)
snap0 = None
t_cpu = time.process_time()
for k in range(n_steps):
    t = k * STEP
    wall[0] = epoch + t
    if k % CC_EVERY == 0:
        p.side_gcs.ep.batch = [cc_message(velocity(t), clock.boot_ms(t)).pack(gcs_mav)]
        gcs_mav.seq = (gcs_mav.seq + 1) % 256
        p.ingress.forward(p.side_gcs)
    if k % POS_EVERY == 0:
        (x, y, z), v = position(t), velocity(t)
        p.side_vehicle.ep.batch = [mavlink2.MAVLink_local_position_ned_message(
            int(t * 1000), x, y, -z, v[0], v[1], 0.0).pack(veh_mav)]
        p.ingress.forward(p.side_vehicle)
    p._release_due()
    if p.egress.clock is not None:
        run_egress(wall[0])
    if snap0 is None and k >= n_steps // 5:
        snap0 = tracemalloc.take_snapshot()
snap1 = tracemalloc.take_snapshot()
tracemalloc.stop()
s = p.summary()
print(f"proxy: {s['cc_received']} C&C, {s['cc_delivered']} delivered, egress sent {s['egress']['sent']}; "
      f"{time.process_time() - t_cpu:.0f} CPU s")
top(snap0, snap1, "proxy --egress-queue vaqom")

# ---- the vehicle ----------------------------------------------------------------------------------------------
epoch = time.time()
clock = SharedClock(epoch, 1.0)
veh = Vehicle(sc, sc.scheme("gsrc"), VehicleConfig(listen="udpin:127.0.0.1:0", epoch=epoch, failsafe_timeout=None))
veh.action.armed, veh.action.custom_mode = True, 4        # GUIDED, armed
parser = mavlink2.MAVLink(None)
tracemalloc.start(1)
snap0 = None
t_cpu = time.process_time()
try:
    for k in range(n_steps):
        t = k * STEP
        now = epoch + t
        if k % CC_EVERY == 0:
            data = cc_message(velocity(t), clock.boot_ms(t)).pack(gcs_mav)
            gcs_mav.seq = (gcs_mav.seq + 1) % 256
            veh.dispatch(now, parser.decode(bytearray(data)))
        veh._run_model_until(clock.emulated(now))
        veh._timers(now)
        if snap0 is None and k >= n_steps // 5:
            snap0 = tracemalloc.take_snapshot()
    snap1 = tracemalloc.take_snapshot()
finally:
    tracemalloc.stop()
    veh.endpoint.close()
    veh.track.close()
o = veh.offboard
print(f"vehicle: {o.accepted} setpoints flown, {veh.ttis.j} TTIs, {veh.track.records} track records; "
      f"{time.process_time() - t_cpu:.0f} CPU s")
top(snap0, snap1, "vehicle")
print("held: vehicle track", len(o.uav.track.times), "breakpoints, aoi_at_start", len(o.uav.aoi_at_start),
      "; egress track", len(p.egress.offboard.uav.track.times), "emitted", len(p.egress.emitted),
      "release errors", len(p.link.cc.release_errors_wall))
