"""Fidelity of the socket system to the simulator (short versions of ``gsrc-mav bench fidelity``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gsrc_mav.benchmarks.fidelity import fidelity, simulate, twin
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.records import read_jsonl
from tests.conftest import PERFECT


def test_late_release_channel_lags_the_line_by_the_delay():
    # A perfect channel (t_CC ~ 1e-15 s) with every arrival 50 µs late: each command runs T from (i-1)T + d, so
    # p(t) = g(t - d) and at every sample point (the first is T/9 = 111 µs > d) the error is |v| d. By hand:
    # MSE = (3000^2 + 2000^2) d^2 = 13e6 * 2.5e-9.
    sc = load_scenario("paper", PERFECT + ["timing.n_tti=20"])
    d = 50e-6
    late = simulate(sc, "tucf", 3, 0, delays_s=[d])
    assert late == pytest.approx([13e6 * d * d] * 3, rel=1e-6)
    assert simulate(sc, "tucf", 3, 0) == pytest.approx([0.0] * 3, abs=1e-12)


def test_the_proxy_draws_what_the_simulator_twin_draws_at_every_repetition():
    # Index-addressed draws: command i's repetition k has the same (LoS, SNR) in the proxy's link and in run 0 of
    # the simulator with the same seed, at K_max = 3 on a channel that loses often (so repetitions go out).
    from emulator.link import CcLink, PositionTracker
    from gsrc_mav.mavlink.clock import SharedClock
    from gsrc_mav.scheduling import Scheduler

    sc = load_scenario("paper", ["channel.power_dbm=0", "timing.n_tti=30"])
    ch = A2GChannel(sc.channel)
    clock = SharedClock(1e9, 100.0)
    link = CcLink(ch, 3, 5e-5, 1e-3, 11, PositionTracker(sc.trajectory.p0), clock)
    cmds = [link.submit(b"x", 84, i * 100, 1e9 + i * 0.1) for i in range(30)]
    Scheduler([link]).run_until(10.0)     # draws every repetition of every command (one driver, emulated time)
    # The twin: planned commands over the proactive link on a still line (V = 0), so the UAV stays at p_0 as the
    # proxy's tracker assumes without telemetry.
    still = load_scenario("paper", ["channel.power_dbm=0", "timing.n_tti=30", "trajectory.velocity=[0,0,0]",
                                    "schemes.tucf.link=proactive"])
    tw = twin(still, "tucf", 11)
    proxy = [[(r.transmission.los, r.transmission.snr) for r in c.state.sent] for c in cmds]
    ours = [[(r.transmission.los, r.transmission.snr) for r in rec.link.sent] for rec in tw.records]
    assert ours == proxy
    assert sum(len(p) for p in proxy) > 30          # some commands needed more than one repetition


def test_socket_runs_match_their_twin_episodes_within_the_release_error(tmp_path):
    # Two short TUCF socket runs against the simulator episodes with the same channel draws. Same losses; and
    # since the UAV of a run lags its twin by at most v_max * sum(delta_i) (delta_i: how much later than its
    # arrival time the vehicle got command i), |RMSE_socket - RMSE_twin| <= v_max * sum(delta_i) (triangle
    # inequality for the RMS over Eq. 9's sample points).
    n = 20
    overrides = [f"timing.n_tti={n}"]
    sc = load_scenario("paper", overrides)
    result = fidelity(sc, "paper", overrides, ["tucf"], runs=2, sim_runs=100, seed=5, lead=0.0, out=tmp_path)
    r = result["tucf"]
    # Every command of each run met the channel outcome (repetitions, delivered or lost) of its twin's command.
    assert r["paired"]["runs"] == 2 and r["paired"]["same_channel_outcomes"] == 2
    v_max = float(np.hypot(3000.0, 2000.0))
    for seed in (5, 6):
        d = tmp_path / f"tucf-s{seed}"
        s = json.loads((d / "summary.json").read_text())
        trace = {x["i"]: x for x in read_jsonl(d / "trace.jsonl")}
        lag = sum(max(0.0, rec["t"] - trace[rec["i"]]["t_arrival"])
                  for rec in read_jsonl(d / "track.jsonl") if rec.get("event") == "arrival")
        tw = twin(sc, "tucf", seed)
        assert abs(np.sqrt(s["mse"]) - np.sqrt(tw.mse)) <= v_max * lag + 1e-6
    # The unpaired comparison the bench reports, computed again here from the runs' files and fresh simulator
    # episodes: the CI half-widths with Student's t at 1 degree of freedom (12.706) and, beyond ci95's table of 30,
    # the normal 1.96 (Student's 1.984 at 99 is 1.2 % more), the band of step 4 of gsrc_mav/benchmarks/fidelity.py,
    # and the verdict. The arithmetic only: over two runs the band is ~6x their difference wide, so its verdict says
    # nothing of fidelity; the paired bound above is the test of that (`gsrc-mav bench fidelity --runs` gives the
    # verdict enough runs).
    sock = np.array([json.loads((tmp_path / f"tucf-s{s}" / "summary.json").read_text())["mse"] for s in (5, 6)])
    sim = simulate(sc, "tucf", 100, 5)
    delays = [rec["release_error_us"] * 1e-6 for s in (5, 6) for rec in read_jsonl(tmp_path / f"tucf-s{s}" /
                                                                                      "trace.jsonl")
              if rec.get("release_error_us") is not None]
    late = simulate(sc, "tucf", 100, 5, delays_s=delays)
    ci_sim = 1.96 * sim.std(ddof=1) / np.sqrt(100)
    ci_sock = 12.706 * sock.std(ddof=1) / np.sqrt(2)
    timing = abs(late.mean() - sim.mean())
    half = np.sqrt(ci_sim**2 + ci_sock**2) + timing
    assert r["socket_mse_mean"] == pytest.approx(sock.mean(), rel=1e-12)
    assert r["sim_mse_mean"] == pytest.approx(sim.mean(), rel=1e-12)
    assert r["sim_mse_ci95"] == pytest.approx(ci_sim, rel=1e-3) and r["socket_mse_ci95"] == pytest.approx(ci_sock,
                                                                                                         rel=1e-3)
    assert r["timing_effect"] == pytest.approx(timing, rel=1e-9, abs=1e-9)
    assert r["band"] == pytest.approx([sim.mean() - half, sim.mean() + half], rel=1e-3)
    assert r["within"] == bool(abs(sock.mean() - sim.mean()) <= half)


def test_the_proxy_draws_at_the_vehicles_own_position_over_loopback(tmp_path):
    # One short socket run with repetitions (planned commands, K_max = 3, VA-QOM's queue): every repetition the
    # proxy drew with the vehicle's report of its instant in hand is at the vehicle's own position at t_send (its
    # track) to float32 rounding. A counted property, not a timed one: a draw the wait ran out on is marked and
    # left out, and on a quiet machine there are none.
    from gsrc_mav.benchmarks.fidelity import float32_bound, socket_runs, vehicle_path

    overrides = ["timing.n_tti=20", "schemes.vaqom.link=proactive"]
    sc = load_scenario("paper", overrides)
    [s] = socket_runs(sc, "paper", overrides, "vaqom", 1, 7, 0.0, tmp_path)
    run_dir = tmp_path / "vaqom-s7"
    own = vehicle_path(run_dir)
    reps = [r for line in read_jsonl(run_dir / "trace.jsonl") for r in line["repetitions"]]
    reported = [r for r in reps if r["p_reported"]]
    assert len(reps) > 20 and reported
    for r in reported:
        mine = own(r["t_send"])
        assert np.linalg.norm(np.asarray(r["p"]) - mine) <= float32_bound(mine)
    proxy = json.loads((run_dir / "proxy.json").read_text())
    assert proxy["position_reports_stamped"] > 0 and proxy["position_stamps_refused"] == 0
    assert proxy["draws_before_position_report"] == len(reps) - len(reported)


def test_a_fleet_s_socket_run_pairs_vehicle_by_vehicle_with_its_simulator_twins(tmp_path):
    # A fleet of 3, round-robin: vehicle v's link draws the simulator's vehicle v stream (run 0 of the seed), its
    # commands come every third TTI; each vehicle meets its twin's channel outcomes, and its MSE is bounded by its
    # lag as the single UAV's is.
    n, vehicles = 24, 3
    overrides = [f"timing.n_tti={n}", f"fleet.vehicles={vehicles}", "fleet.sharing=round-robin"]
    sc = load_scenario("paper", overrides)
    result = fidelity(sc, "paper", overrides, ["tucf"], runs=1, sim_runs=50, seed=7, lead=0.0, out=tmp_path)
    p = result["tucf"]["paired"]
    assert p["runs"] == vehicles and p["same_channel_outcomes"] == vehicles
    assert [v["sysid"] for v in p["vehicles"]] == [1, 2, 3]
    d = tmp_path / "tucf-s7"
    s = json.loads((d / "summary.json").read_text())
    v_max = float(np.hypot(3000.0, 2000.0))
    for sysid in range(1, vehicles + 1):
        trace = {x["i"]: x for x in read_jsonl(d / "trace.jsonl") if x["sysid"] == sysid}
        assert sorted(trace) == list(range(sysid, n + 1, vehicles))      # TTI i is vehicle (i - 1) mod 3's
        lag = sum(max(0.0, rec["t"] - trace[rec["i"]]["t_arrival"])
                  for rec in read_jsonl(d / f"track-{sysid}.jsonl") if rec.get("event") == "arrival")
        tw = twin(sc, "tucf", 7, vehicle=sysid - 1)
        assert abs(np.sqrt(s["vehicles"][sysid - 1]["mse"]) - np.sqrt(tw.mse)) <= v_max * lag + 1e-6
    # The fleet's MSE is the mean of its vehicles', the simulator's likewise (docs/design.md §3).
    assert s["mse"] == pytest.approx(np.mean([v["mse"] for v in s["vehicles"]]), rel=1e-12)
