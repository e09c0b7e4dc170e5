"""Load, short: C&C at 10x the scenario's rate and a flood of other traffic through the proxy to the vehicle.

The flood here is 5000 datagrams/s for 1.5 s (half garbage). Nothing here depends on how fast this (shared, loaded)
machine is: the kernel may drop datagrams when the processes fall behind, and every check is an account that holds
either way (what was sent = what was received + what the kernel counted as dropped + what the bounded queue
refused). ``gsrc-mav bench load`` measures rates, round trips and drops under 1k-20k datagrams/s floods.
"""

from __future__ import annotations

import gc
import threading
import time
import tracemalloc
from collections import deque

from gsrc_mav.benchmarks.harness import Gcs, free_port, udp_socket
from gsrc_mav.benchmarks.load import SYNC_COMMAND, flood_datagrams, run_load
from gsrc_mav.mavlink.clock import SharedClock
from gsrc_mav.mavlink.frames import cc_message
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.model.scenario import load_scenario

# Python memory a flood may leave behind per datagram once every bounded structure is full. A leak of one object per
# datagram keeps at least 32 B (the smallest object, 24-28 B, and the 8 B slot that holds it); what the code keeps
# measures ~0.2 B here (a dict resized, a counter past the small ints).
RETAINED_PER_DATAGRAM_B = 4.0


def test_flood_and_10x_cc_memory_flat_vehicle_answers_trace_adds_up(tmp_path):
    r = run_load(tmp_path, duration=1.5, cc_factor=10, flood_rate=5000, seed=1, ack_timeout=30.0)
    assert r["alive"] == {"proxy": True, "vehicle": True}
    assert r["exit_codes"] == {"proxy": 143, "vehicle": 143}
    assert r["flood_sent"] > 0 and r["cc_sent"] > 0
    assert r["ack_rtt_ms"]["missed"] == 0 and r["ack_rtt_ms"]["n"] >= 1     # every probe answered, however late
    px, kd = r["proxy"], r["kernel_drops"]
    # Every C&C sent reached the proxy or was dropped by the kernel at its port (counted there).
    assert 0 <= r["cc_sent"] - px["cc_received"] <= kd["proxy_gcs_side"]
    assert px["cc_delivered"] + px["cc_lost"] == px["cc_received"] and px["cc_pending"] == 0
    assert r["trace_lines"] == px["cc_received"] and r["trace_consistent"]
    assert px["malformed_dropped_gcs"] > 0                     # the garbage half of the flood was counted
    # The vehicle got every delivered C&C once, less what the kernel dropped at its port.
    v = r["vehicle"]
    assert 0 <= px["cc_delivered"] - v["setpoints_received"] <= kd["vehicle"]
    assert v["setpoints_received"] == v["setpoints_accepted"] == r["setpoints_flown"], r
    assert v["handler_errors"] == 0 and v["partial"] is True and v["error"] is None   # stopped by SIGTERM


def test_bounded_cc_queue_tail_drops_and_counts_when_full(tmp_path):
    # B = 1 kHz: t_CC ~ 0.1 emulated s = 10 wall s, so every C&C stays in the link; the queue holds 8.
    r = run_load(tmp_path, duration=1.0, cc_factor=10, flood_rate=1000, seed=2,
                 overrides=("channel.bandwidth_hz=1000",), max_inflight=8, ack_timeout=30.0)
    px = r["proxy"]
    # Sent = taken in + refused by the full queue + dropped by the kernel before the proxy read them.
    assert 0 <= r["cc_sent"] - (px["cc_received"] + px["queue_drops"]) <= r["kernel_drops"]["proxy_gcs_side"]
    assert 1 <= px["cc_received"] <= 8 + px["cc_lost"]          # in the link at once: at most 8
    assert px["cc_pending"] <= 8 and px["queue_drops"] > 0
    assert r["trace_lines"] == px["cc_received"]                 # a refused frame never entered: no line
    assert r["alive"] == {"proxy": True, "vehicle": True}


def test_a_burst_of_param_list_requests_is_answered_once_not_amplified(tmp_path):
    # Each PARAM_REQUEST_LIST is answered with every parameter: a flood of them was an amplifier. The 20 requests
    # travel in one datagram, so they share one receive stamp and fall in one coalescing window however loaded
    # the machine is.
    from gsrc_mav.benchmarks.harness import Gcs, free_port, processes, read_json, start_vehicle
    from gsrc_mav.mavlink.frames import mavlink2 as m
    from vehicle_sim.params import default_params

    n_params = len(default_params("ardupilot", 1, 3.0, 1.0))
    port = free_port()
    with processes() as procs:
        veh = start_vehicle(tmp_path, port)
        procs.append(veh)
        gcs = Gcs(("127.0.0.1", port))
        try:
            gcs.send(gcs.pack(m.MAVLink_param_request_list_message(1, 1)) * 20)
            values = []

            def until_all(msg):
                if msg.get_type() == "PARAM_VALUE":
                    values.append(msg)
                return len(values) == n_params

            gcs.recv(until_all, timeout=30.0)
            gcs.recv(lambda msg: msg.get_type() == "PARAM_VALUE" and values.append(msg), timeout=0.3)   # no more
        finally:
            gcs.close()
        assert veh.stop() == 143
    s = read_json(tmp_path / "vehicle" / "vehicle.json")
    assert len(values) == values[0].param_count == n_params == s["params_sent"]    # one list
    assert sorted(v.param_index for v in values) == list(range(n_params))
    assert s["param_lists_coalesced"] == 19


def retained_per_datagram(feed, warmup: int, measured: int) -> float:
    """Bytes of Python memory (tracemalloc: every allocation of the process, whichever thread) still held after
    ``feed(measured)`` datagrams, per datagram, counted from after ``feed(warmup)``, which fills what is bounded."""
    tracemalloc.start()
    try:
        feed(warmup)
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        feed(measured)
        gc.collect()
        return (tracemalloc.get_traced_memory()[0] - before) / measured
    finally:
        tracemalloc.stop()


class Bursts:
    """Bursts of 100 datagrams to ``port``: the load test's flood with a C&C (stamped now on the shared clock) every
    fifth; ``sent`` datagrams and ``bursts`` so far."""

    def __init__(self, port: int, clock: SharedClock):
        self.gcs, self.flood, self.clock = Gcs(("127.0.0.1", port)), flood_datagrams(1), clock
        self.sent = self.bursts = 0

    def send(self) -> int:
        """One burst; returns its number."""
        gcs, clock = self.gcs, self.clock
        for k in range(100):
            gcs.send(self.flood[self.sent % len(self.flood)] if k % 5 else
                     gcs.pack(cc_message((1000.0, 500.0, 0.0), clock.boot_ms(clock.emulated(time.time())))))
            self.sent += 1
        self.bursts += 1
        return self.bursts


def test_a_flood_leaves_nothing_behind_per_datagram_in_the_proxy(tmp_path):
    """The proxy's loop in a thread of this process, on real loopback sockets, under the load test's flood (half
    valid non-C&C frames, half garbage) with a C&C every fifth datagram. Bursts of 100 datagrams, each followed by a
    STATUSTEXT that the proxy forwards in order: once it reaches the vehicle's socket the burst was handled, so no
    datagram waits in a socket buffer (or is dropped there) whatever the machine's speed. The warm-up fills the
    link's 4096 recent SNRs (~2.7 repetitions a C&C) and the duplicate windows."""
    from emulator.proxy import ProxyConfig, run_proxy

    sc = load_scenario("paper")
    pport = free_port()
    vehicle = udp_socket(timeout=10.0)
    epoch = time.time()
    cfg = ProxyConfig(scenario=sc, scheme="gsrc", gcs=f"udpin:127.0.0.1:{pport}",
                      vehicle=f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", epoch=epoch, seed=1,
                      trace=str(tmp_path / "trace.jsonl"))
    box, ready = {}, threading.Event()

    def serve():
        box["summary"] = run_proxy(cfg, ready=lambda p: (box.update(proxy=p), ready.set()), signals=False)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(30.0)
    bursts = Bursts(pport, SharedClock(epoch, sc.emulation.time_scale))
    gcs = bursts.gcs

    def feed(n):
        for _ in range(n // 100):
            marker = f"burst {bursts.send()}".encode()
            gcs.send(gcs.pack(m.MAVLink_statustext_message(6, marker)))
            parser = m.MAVLink(None)
            while True:       # until the marker: everything the burst forwarded comes first
                msgs = parser.parse_buffer(bytearray(vehicle.recvfrom(65535)[0])) or []
                if any(x.get_type() == "STATUSTEXT" and x.text.encode() == marker for x in msgs):
                    break

    try:
        per = retained_per_datagram(feed, warmup=15_000, measured=6_000)
    finally:
        box["proxy"].request_stop("test", partial=False)
        thread.join(30.0)
        gcs.close()
        vehicle.close()
    s = box["summary"]
    assert s["kernel_drops"] == {"gcs": 0, "vehicle": 0} and s["cc_received"] == 21_000 // 5
    assert per < RETAINED_PER_DATAGRAM_B, f"{per:.1f} B retained per datagram"


def test_a_flood_leaves_nothing_behind_per_datagram_in_the_vehicle(tmp_path):
    """The vehicle's receive path and dispatch in this process (as ``vehicle_copy_rate`` drives them), armed in
    GUIDED, under what the proxy forwards of the flood (heartbeats, parameter list requests, STATUSTEXT, garbage)
    and a setpoint every fifth datagram, in bursts of 100 read to the end before the next."""
    from vehicle_sim.runtime import Vehicle, VehicleConfig

    sc = load_scenario("paper")
    port = free_port()
    epoch = time.time()
    v = Vehicle(sc, sc.scheme("gsrc"), VehicleConfig(listen=f"udpin:127.0.0.1:{port}", epoch=epoch,
                                                     failsafe_timeout=None, track=str(tmp_path / "track.jsonl")))
    v.action.armed, v.action.custom_mode = True, 4
    # The UAV's bounded history (TRACK_KEEP = 4096 breakpoints, cut back in batches of a quarter, and as many AoIs)
    # held to 64 here: the warm-up fills it, and its saw-tooth of 16 breakpoints stays far below the bound.
    uav = v.offboard.uav
    uav.track.keep, uav.aoi_at_start = 64, deque(uav.aoi_at_start, maxlen=64)
    bursts = Bursts(port, SharedClock(epoch, sc.emulation.time_scale))
    gcs = bursts.gcs

    def feed(n):
        for _ in range(n // 100):
            burst = bursts.send()
            gcs.send(gcs.command(SYNC_COMMAND, burst))        # the burst's end: read up to it
            deadline, seen = time.time() + 10.0, False
            while not seen and time.time() < deadline:
                v.endpoint.wait(time.time() + 0.05)
                for stamp, msg in v.endpoint.receive():
                    v.dispatch(stamp, msg)
                    seen = seen or (msg.get_type() == "COMMAND_LONG" and msg.param1 == burst)
            assert seen, f"burst {burst} not read within 10 s"

    try:
        per = retained_per_datagram(feed, warmup=15_000, measured=6_000)
    finally:
        v.endpoint.close()
        v.track.close()
        gcs.close()
    assert v.handler_errors == 0 and v.counts["setpoints_received"] == 21_000 // 5
    assert len(uav.track.times) <= 64 + 16 and uav.track.dropped > 0 and len(uav.aoi_at_start) == 64
    assert per < RETAINED_PER_DATAGRAM_B, f"{per:.1f} B retained per datagram"
