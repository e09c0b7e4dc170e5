"""Load, short: C&C at 10x the scenario's rate and a flood of other traffic through the proxy to the vehicle.

The flood here is 5000 datagrams/s for 1.5 s (half garbage), which these processes take without a kernel drop;
``gsrc-mav bench load`` runs the unbounded flood and reports its drops. Tolerances: an ACK within 500 ms (one
try) on a loaded 2-core machine, peak RSS under 200 MiB (the processes start at ~45-65 MiB).
"""

from __future__ import annotations

from gsrc_mav.benchmarks.load import run_load


def test_flood_and_10x_cc_memory_flat_vehicle_answers_trace_adds_up(tmp_path):
    r = run_load(tmp_path, duration=1.5, cc_factor=10, flood_rate=5000, seed=1)
    assert r["alive"] == {"proxy": True, "vehicle": True}
    assert r["exit_codes"] == {"proxy": 143, "vehicle": 143}
    assert r["flood_sent"] >= 5000                             # the flood ran (>= 2/3 of its 7500 target)
    assert r["ack_rtt_ms"]["missed"] == 0 and r["ack_rtt_ms"]["n"] >= 5 and r["ack_rtt_ms"]["max"] < 500
    for name in ("proxy", "vehicle"):
        assert r["peak_rss_mib"][name] < 200
    px = r["proxy"]
    assert r["kernel_drops"]["proxy_gcs_side"] == 0
    assert px["cc_received"] == r["cc_sent"] >= 100            # 100/s for 1.5 s, nothing dropped on the way
    assert px["cc_delivered"] + px["cc_lost"] == px["cc_received"] and px["cc_pending"] == 0
    assert r["trace_lines"] == px["cc_received"] and r["trace_consistent"]
    assert px["malformed_dropped_gcs"] > 0                     # the garbage half of the flood was counted
    # The vehicle got every delivered C&C once (the kernel dropped nothing at its port either).
    assert r["kernel_drops"]["vehicle"] == 0
    assert r["vehicle"]["setpoints_received"] == px["cc_delivered"] == r["vehicle"]["setpoints_accepted"], r
    assert r["vehicle"]["handler_errors"] == 0


def test_bounded_cc_queue_tail_drops_and_counts_when_full(tmp_path):
    # B = 1 kHz: t_CC ~ 0.1 emulated s = 10 wall s, so every C&C stays in the link; the queue holds 8.
    r = run_load(tmp_path, duration=1.0, cc_factor=10, flood_rate=1000, seed=2,
                 overrides=("channel.bandwidth_hz=1000",), max_inflight=8)
    px = r["proxy"]
    assert px["cc_received"] + px["queue_drops"] == r["cc_sent"]
    assert 1 <= px["cc_received"] <= 8 + px["cc_lost"]          # in the link at once: at most 8
    assert px["cc_pending"] <= 8 and px["queue_drops"] >= r["cc_sent"] - 8 - px["cc_lost"] > 0
    assert r["trace_lines"] == px["cc_received"]                 # a refused frame never entered: no line
    assert r["alive"] == {"proxy": True, "vehicle": True}


def test_a_burst_of_param_list_requests_is_answered_once_not_amplified(tmp_path):
    # Each PARAM_REQUEST_LIST is answered with every parameter (10): a flood of them was a 10x amplifier.
    from gsrc_mav.benchmarks.harness import Gcs, free_port, processes, read_json, start_vehicle
    from gsrc_mav.mavlink.frames import mavlink2 as m

    port = free_port()
    with processes() as procs:
        veh = start_vehicle(tmp_path, port)
        procs.append(veh)
        gcs = Gcs(("127.0.0.1", port))
        try:
            for _ in range(20):
                gcs.send(gcs.pack(m.MAVLink_param_request_list_message(1, 1)))
            values = []
            gcs.recv(lambda msg: values.append(msg) if msg.get_type() == "PARAM_VALUE" else None, timeout=0.15)
        finally:
            gcs.close()
        assert veh.stop() == 143
    s = read_json(tmp_path / "vehicle" / "vehicle.json")
    n_params = values[0].param_count
    assert len(values) == n_params == s["params_sent"] == 10       # one list, within the 0.2 s coalescing window
    assert s["param_lists_coalesced"] == 19
