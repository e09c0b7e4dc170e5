"""Load, short: C&C at 10x the scenario's rate and a flood of other traffic through the proxy to the vehicle.

The flood here is 5000 datagrams/s for 1.5 s (half garbage). Nothing here depends on how fast this (shared, loaded)
machine is: the kernel may drop datagrams when the processes fall behind, and every check is an account that holds
either way (what was sent = what was received + what the kernel counted as dropped + what the bounded queue
refused). ``gsrc-mav bench load`` measures rates, round trips and drops under 1k-20k datagrams/s floods.
"""

from __future__ import annotations

from gsrc_mav.benchmarks.load import run_load

IDLE_MARGIN_MIB = 100     # under any flood, each process stays within this of its idle (pre-flood) peak RSS


def test_flood_and_10x_cc_memory_flat_vehicle_answers_trace_adds_up(tmp_path):
    r = run_load(tmp_path, duration=1.5, cc_factor=10, flood_rate=5000, seed=1, ack_timeout=30.0)
    assert r["alive"] == {"proxy": True, "vehicle": True}
    assert r["exit_codes"] == {"proxy": 143, "vehicle": 143}
    assert r["flood_sent"] > 0 and r["cc_sent"] > 0
    assert r["ack_rtt_ms"]["missed"] == 0 and r["ack_rtt_ms"]["n"] >= 1     # every probe answered, however late
    for name in ("proxy", "vehicle"):
        assert r["peak_rss_mib"][name] < r["rss_before_flood_mib"][name] + IDLE_MARGIN_MIB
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
