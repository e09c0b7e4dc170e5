"""Faults in the socket system: processes killed, restarted and signalled mid-run, on free loopback ports.

Runs are short (N_TTI = 30 at the paper's time_scale 100: 3 s of streaming). No wall-clock duration is asserted (a
loaded 2-core machine): what is asserted exactly is what the files record (emulated times, counts, exit codes), and
a restart test streams for as long as the restarted process needs to come up, then stops the BS itself.
"""

from __future__ import annotations

import signal
import time

import pytest

from gsrc_mav.benchmarks.harness import (
    free_port,
    lines,
    processes,
    read_json,
    read_jsonl,
    start_bs,
    start_proxy,
    start_vehicle,
    wait_for,
)

N_TTI = ["--set", "timing.n_tti=30"]
# A restart is a new Python process (1 s, or many on a loaded machine): up to 60 s of streaming, and the test stops
# the BS once the restarted part has done what is checked.
N_TTI_RESTART = ["--set", "timing.n_tti=600"]
WAIT = 60.0                       # wall seconds to wait for what must happen (a hang, not a slow machine)


def _arrivals(track, after_wall: float = 0.0) -> int:
    """Arrivals in a vehicle's track file so far, at wall times after ``after_wall``."""
    try:
        recs = read_jsonl(track)
    except FileNotFoundError:
        return 0
    epoch = next((r["epoch"] for r in recs if r.get("event") == "epoch"), None)
    return sum(1 for r in recs if r.get("event") == "arrival" and epoch + r["t"] * SCALE > after_wall)
SCALE = 100.0                     # the paper scenario's time_scale: wall seconds per emulated second


def _chain(out, procs, proxy_port: int, vehicle_port: int, n_tti=N_TTI, bs_extra=()):
    """vehicle <- proxy <- bs, all started at once; returns (vehicle, proxy, bs)."""
    veh = start_vehicle(out, vehicle_port, *n_tti, wait=False)
    procs.append(veh)
    proxy = start_proxy(out, f"udpin:127.0.0.1:{proxy_port}", f"udpout:127.0.0.1:{vehicle_port}", *n_tti,
                        "--radio-status-hz", "0", wait=False)
    procs.append(proxy)
    bs = start_bs(out, f"udpout:127.0.0.1:{proxy_port}", *n_tti, *bs_extra)     # it retries until both answer
    procs.append(bs)
    return veh.wait_ready(), proxy.wait_ready(), bs


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_flushes_files_marks_partial_and_exits_128_plus_signal(sig, tmp_path):
    with processes() as procs:
        veh, proxy, bs = _chain(tmp_path, procs, free_port(), free_port())
        wait_for(lambda: lines(tmp_path / "bs" / "bs.jsonl") >= 5, WAIT, "5 commands sent")
        codes = {}
        for p in (bs, proxy, veh):
            codes[p.name] = p.stop(sig)
    want = 128 + int(sig)                                    # 130 / 143
    assert codes == {"bs": want, "proxy": want, "vehicle": want}
    name = signal.Signals(sig).name
    bs_sum = read_json(tmp_path / "bs" / "bs.json")
    assert bs_sum["partial"] is True and bs_sum["stopped_by"] == name and bs_sum["error"] is None
    assert lines(tmp_path / "bs" / "bs.jsonl") == bs_sum["commands_sent"] >= 5   # every line flushed
    px = read_json(tmp_path / "proxy.json")
    assert px["partial"] is True and px["stopped_by"] == name
    trace = read_jsonl(tmp_path / "proxy-trace.jsonl")
    assert len(trace) == px["cc_received"] >= 5                # one line per command, in flight ones included
    vs = read_json(tmp_path / "vehicle" / "vehicle.json")
    assert vs["partial"] is True and vs["stopped_by"] == name
    track_text = (tmp_path / "vehicle" / "track.jsonl").read_text()
    assert track_text.endswith("\n") and len(read_jsonl(tmp_path / "vehicle" / "track.jsonl")) == vs["track_records"]
    assert vs["setpoints_accepted"] >= 1


def test_bs_killed_vehicle_failsafe_holds_position_after_the_silence(tmp_path):
    port = free_port()
    with processes() as procs:
        veh = start_vehicle(tmp_path, port, *N_TTI, "--failsafe-timeout", "0.3")
        procs.append(veh)
        bs = start_bs(tmp_path, f"udpout:127.0.0.1:{port}", *N_TTI)      # the ideal link: no proxy
        procs.append(bs)
        wait_for(lambda: lines(tmp_path / "bs" / "bs.jsonl") >= 8, WAIT, "8 commands sent")
        bs.kill()                                                           # SIGKILL: no goodbye
        time.sleep(1.0)                                                     # > 0.3 s of silence
        assert veh.alive()
        veh.stop()
    track = read_jsonl(tmp_path / "vehicle" / "track.jsonl")
    arrivals = [r for r in track if r.get("event") == "arrival"]
    failsafes = [r for r in track if r.get("event") == "failsafe"]
    assert len(failsafes) == 1 and read_json(tmp_path / "vehicle" / "vehicle.json")["failsafes"] == 1
    fs = failsafes[0]
    # GUID_TIMEOUT on the shared clock: the last arrival + 0.3 wall s / time_scale, exactly.
    assert fs["t"] == pytest.approx(arrivals[-1]["t"] + 0.3 / SCALE, abs=1e-9)
    assert fs["v"] == [0.0, 0.0, 0.0] and fs["queue"] == []
    after = [r for r in track if "p" in r and r["t"] >= fs["t"]]
    assert len(after) >= 2 and all(r["p"] == fs["p"] and r["v"] == [0.0, 0.0, 0.0] for r in after)   # it holds


def test_vehicle_killed_and_restarted_proxy_and_bs_keep_going_and_the_trace_marks_the_gap(tmp_path):
    vport = free_port()
    with processes() as procs:
        veh, proxy, bs = _chain(tmp_path, procs, free_port(), vport, N_TTI_RESTART, bs_extra=["--rearm"])
        wait_for(lambda: lines(tmp_path / "bs" / "bs.jsonl") >= 5, WAIT, "5 commands sent")
        epoch = next(r["epoch"] for r in read_jsonl(tmp_path / "vehicle" / "track.jsonl") if r["event"] == "epoch")
        wall_kill = time.time()
        veh.kill()
        time.sleep(0.6)                                   # C&C go to a closed port: ICMP port unreachable
        veh2 = start_vehicle(tmp_path, vport, *N_TTI_RESTART, "--epoch", f"{epoch:.6f}", name="vehicle2")
        procs.append(veh2)
        # The BS re-arms the new vehicle (--rearm) and it flies again: three arrivals, then the BS is stopped.
        wait_for(lambda: _arrivals(tmp_path / "vehicle2" / "track.jsonl") >= 3, WAIT, "vehicle2 flying")
        assert bs.stop() == 143                           # still streaming, none the worse
        sent = lines(tmp_path / "bs" / "bs.jsonl")
        wait_for(lambda: lines(tmp_path / "proxy-trace.jsonl") >= sent, WAIT, "every command settled")
        assert proxy.alive()
        assert proxy.stop() == 143 and veh2.stop() == 143
    bs_sum = read_json(tmp_path / "bs" / "bs.json")
    assert bs_sum["partial"] and bs_sum["stopped_by"] == "SIGTERM" and bs_sum["commands_sent"] == sent > 5
    px = read_json(tmp_path / "proxy.json")
    assert px["cc_received"] == sent
    assert px["vehicle_refused"] >= 1 and px["vehicle_gaps_total"] >= 1
    # The gap the kill opened. All three start at once, so a frame the proxy forwards before the first vehicle has
    # bound its port opens (and its first report closes) an earlier gap of its own.
    gap = next(g for g in px["vehicle_gaps"] if g["wall_from"] >= wall_kill)
    assert gap["wall_to"] is not None and gap["duration_s"] > 0.3          # closed once vehicle2 spoke
    # The C&C marked are those of the outage: released after it began, and one unbroken run of commands (the stamp
    # of a release and that of the frame that closed the gap come from two sides of the proxy, so they are not
    # compared: on a loaded machine the last release into the gap can be stamped after it).
    trace = read_jsonl(tmp_path / "proxy-trace.jsonl")
    marked = [t for t in trace if t["send_error"] or t["vehicle_unreachable"]]
    assert marked and all(gap["wall_from"] <= (t["wall_release"] or t["wall_scheduled"]) for t in marked)
    lo, hi = min(t["i"] for t in marked), max(t["i"] for t in marked)
    released = [t for t in trace if (t["delivered"] or t["send_error"]) and lo <= t["i"] <= hi]   # lost: never sent
    assert all(t["send_error"] or t["vehicle_unreachable"] for t in released)
    assert px["cc_send_failed"] == sum(1 for t in trace if t["send_error"])
    assert sum(t["delivered"] for t in trace) + px["cc_send_failed"] + px["cc_lost"] == sent
    v2 = read_json(tmp_path / "vehicle2" / "vehicle.json")
    # vehicle2 came up disarmed (a rebooted autopilot) and ignored C&C until the BS (--rearm) set it up again.
    assert v2["setpoints_received"] >= 1 and v2["handler_errors"] == 0
    assert bs_sum["rearms"] >= 1 and v2["armed"] and v2["mode"] == "GUIDED" and v2["setpoints_accepted"] >= 1


def test_proxy_restarted_bs_and_vehicle_carry_on_without_restart(tmp_path):
    pport, vport = free_port(), free_port()
    with processes() as procs:
        veh, proxy, bs = _chain(tmp_path, procs, pport, vport, N_TTI_RESTART)
        wait_for(lambda: lines(tmp_path / "bs" / "bs.jsonl") >= 5, WAIT, "5 commands sent")
        proxy.kill()
        bs_done_early = (tmp_path / "bs" / "bs.json").exists()    # the BS writes its summary only at its end
        proxy2 = start_proxy(tmp_path, f"udpin:127.0.0.1:{pport}", f"udpout:127.0.0.1:{vport}", *N_TTI_RESTART,
                             "--radio-status-hz", "0", name="proxy2")
        procs.append(proxy2)
        t_up = time.time()
        track = tmp_path / "vehicle" / "track.jsonl"
        wait_for(lambda: _arrivals(track, t_up) >= 5, WAIT, "5 arrivals through the new proxy")
        assert bs.stop() == 143                           # still streaming, none the worse
        assert veh.alive()
        assert proxy2.stop() == 143 and veh.stop() == 143
    assert not bs_done_early                               # the proxy died mid-stream
    bs_sum = read_json(tmp_path / "bs" / "bs.json")
    assert bs_sum["partial"] and bs_sum["stopped_by"] == "SIGTERM"
    assert bs_sum["commands_sent"] == lines(tmp_path / "bs" / "bs.jsonl") > 5
    p2 = read_json(tmp_path / "proxy2.json")
    assert p2["cc_delivered"] >= 5                         # the BS's later commands went through the new proxy
    assert _arrivals(track, t_up) >= 5                     # the same vehicle flew them: no restart
