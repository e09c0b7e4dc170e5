"""A fleet in the simulator (docs/design.md §3, "A fleet"): N vehicles, each the paper's UAV on its own draws and
trajectory, sharing the BS's TTIs in parallel or round-robin; N = 1 is the single UAV, draw for draw."""

import json

import numpy as np
import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model import fleet
from gsrc_mav.model.draws import stream_key
from gsrc_mav.model.generators import make_generator
from gsrc_mav.model.metrics import summarise, summarise_fleet
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.sim.array import RunResult, simulate_fleet, simulate_runs
from gsrc_mav.sim.simulator import Episode, run_episode, run_scheme

from .conftest import PERFECT


def hand_mse_round_robin(sc, vehicle: int) -> float:
    """Eq. 9 by hand for TUCF on an ideal link (every command decoded at once, flown at the target's velocity u for
    T): at a sample t the UAV lags the target by t - E(t), E(t) the time it has flown, the sum over its own TTIs
    j of clip(t - (j - 1) T, 0, T); so ||p - g||^2 = |u|^2 (t - E(t))^2."""
    T, n, n_m = sc.timing.tti, sc.timing.n_tti, sc.timing.n_m
    u2 = float(np.dot(sc.trajectory.velocity, sc.trajectory.velocity))
    own = [j for j in range(1, n + 1) if (j - 1) % sc.fleet.vehicles == vehicle]
    errors = []
    for i in range(1, n + 1):
        for k in range(1, n_m + 1):
            t = (i - 1) * T + k * T / n_m
            flown = sum(min(max(t - (j - 1) * T, 0.0), T) for j in own)
            errors.append(u2 * (t - flown) ** 2)
    return float(np.mean(errors))


def test_round_robin_of_two_on_an_ideal_link_by_hand():
    sc = load_scenario("paper", PERFECT + ["fleet.vehicles=2", "fleet.sharing=round-robin"])
    T = sc.timing.tti
    for v in (0, 1):
        target = fleet.vehicle_target(sc, build_trajectory(sc), v)
        ttis = fleet.served(sc, v, sc.timing.n_tti)
        ep = run_episode(sc, sc.scheme("tucf"), stream_key(0, 0, v), make_generator("planned", sc, target), target,
                         ttis=ttis)
        # Vehicle v's commands are those of alternate TTIs, v + 1, v + 3, ..., each arriving in its own TTI.
        sent = [rec.command.i for rec in ep.records]
        assert sent == list(range(v + 1, sc.timing.n_tti + 1, 2))
        for rec in ep.records:
            assert (rec.command.i - 1) * T <= rec.link.t_arrival < (rec.command.i - 1) * T + 1e-12
        assert ep.commands == len(sent) and ep.lost == 0 and ep.transmissions == len(sent)
        hand = hand_mse_round_robin(sc, v)
        assert ep.mse == pytest.approx(hand, rel=1e-9)
        assert ep.mse > 1e4       # hovering half the time: ~180 m behind after 99 ms
        # The array engine, both backends through simulate_runs, the same.
        for backend in ("numba", "numpy"):
            (a,) = simulate_runs(sc, "tucf", 1, 0, "array", backend=backend, vehicle=v)
            assert (a.commands, a.lost) == (len(sent), 0)
            assert a.mse == pytest.approx(hand, rel=1e-9)


def test_vehicle_0_is_the_single_uav_draw_for_draw_and_every_vehicle_a_moved_single_uav():
    runs, seed = 6, 3
    single = load_scenario("paper")
    sc = load_scenario("paper", ["fleet.vehicles=3"])
    for scheme in ("tucf", "vaqom"):
        alone = run_scheme(single, scheme, runs, seed)
        per_vehicle = simulate_fleet(sc, scheme, runs, seed, "event")
        assert [r.mse for r in per_vehicle[0]] == [r.mse for r in alone]
        assert [r.transmissions for r in per_vehicle[0]] == [r.transmissions for r in alone]
        # Vehicle v: the paper's UAV started 5 v m higher, on stream (seed, r, v): built without the fleet.
        for v in (1, 2):
            moved = load_scenario("paper", [f"trajectory.p0=[80, 80, {20 + 5 * v}]"])
            target = build_trajectory(moved)
            gen = make_generator(moved.scheme(scheme).generator, moved, target)
            twin = [run_episode(moved, moved.scheme(scheme), stream_key(seed, r, v), gen, target) for r in range(runs)]
            for a, e in zip(per_vehicle[v], twin):
                assert (a.commands, a.transmissions, a.lost) == (e.commands, e.transmissions, e.lost)
                assert a.mse == pytest.approx(e.mse, rel=1e-9)
            assert [r.mse for r in per_vehicle[v]] != [r.mse for r in alone]     # its own draws


def test_parallel_vehicles_on_one_trajectory_are_single_uavs_on_their_own_streams():
    sc = load_scenario("paper", ["fleet.vehicles=2", "fleet.spacing=[0, 0, 0]"])
    target = build_trajectory(sc)
    assert fleet.vehicle_target(sc, target, 1) is target
    gen = make_generator("planned", sc, target)
    per_vehicle = simulate_fleet(sc, "tucf", 4, 0, "array")
    for v in (0, 1):
        twin = [run_episode(sc, sc.scheme("tucf"), stream_key(0, r, v), gen, target) for r in range(4)]
        assert [r.mse for r in per_vehicle[v]] == pytest.approx([r.mse for r in twin], rel=1e-9)


def test_streams_by_vehicle():
    assert stream_key(5, 2, 0) == stream_key(5, 2)
    keys = {stream_key(5, 0, v) for v in range(8)}
    assert len(keys) == 8
    # None meets the socket proxy's per-side streams of run 0 (emulator/link.py, emulator/airlink.py).
    side = {int(np.random.SeedSequence(5, spawn_key=(0, j)).generate_state(1, np.uint64)[0]) for j in range(1, 5)}
    assert not keys & side


def test_offsets_and_schedules():
    sc = load_scenario("paper", ["fleet.vehicles=3", "fleet.spacing=[1, 2, 0]"])
    np.testing.assert_array_equal(fleet.offsets(sc), [[0, 0, 0], [1, 2, 0], [2, 4, 0]])
    sc = load_scenario("paper", ["fleet.vehicles=2", "fleet.offsets=[[0, 0, 0], [10, 0, -5]]"])
    target = build_trajectory(sc)
    np.testing.assert_array_equal(fleet.vehicle_target(sc, target, 1).waypoints, target.waypoints + [10, 0, -5])
    rr = load_scenario("paper", ["fleet.vehicles=3", "fleet.sharing=round-robin"])
    assert np.flatnonzero(fleet.served(rr, 1, 9)).tolist() == [2, 5, 8]
    assert [bool(fleet.served(rr, 2, 6)[i]) for i in range(1, 7)] == [False, False, True, False, False, True]
    assert fleet.served(sc, 1, 4).tolist() == [False, True, True, True, True]
    with pytest.raises(ValueError, match="vehicle 3 outside"):
        fleet.served(rr, 3, 9)


def test_fleet_summary_by_hand():
    def run(m, tx=3, lost=1):
        return RunResult(m, 4, tx, lost, [0.0, 1e-4])

    a = [run(1.0), run(3.0)]
    b = [run(5.0), run(9.0, tx=5, lost=0)]
    s = summarise_fleet([a, b])
    # Run MSEs (1 + 5) / 2 = 3 and (3 + 9) / 2 = 6: mean 4.5, CI 12.706 * std([3, 6]) / sqrt(2) = 12.706 * 1.5.
    assert s.mse_mean == 4.5 and s.mse_ci95 == pytest.approx(12.706 * 1.5)
    assert s.avg_transmissions == 14 / 16 and s.loss_rate == 3 / 16 and s.runs == 2
    assert summarise_fleet([a]) == summarise(a)
    with pytest.raises(ValueError):
        summarise_fleet([a, b[:1]])


def test_an_episode_stepped_with_no_command_hovers():
    sc = load_scenario("paper", PERFECT)
    ep = Episode(sc, sc.scheme("tucf"), stream_key(0, 0))
    p0 = ep.position.copy()
    ep.run_tti(None)
    assert ep.records == [] and np.array_equal(ep.position, p0)


def test_simulate_vehicles_json_and_table(capsys):
    assert main(["simulate", "--scheme", "tucf,vaqom", "--runs", "3", "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)["results"]
    assert main(["simulate", "--scheme", "tucf,vaqom", "--runs", "3", "--vehicles", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"]["fleet"]["vehicles"] == 3
    for name in ("tucf", "vaqom"):
        r = out["results"][name]
        assert "vehicles" not in alone[name]         # one vehicle: the output of the single UAV
        assert len(r["vehicles"]) == 3 and r["vehicles"][0] == alone[name]
        # The fleet's MSE: the mean over vehicles of each vehicle's (the same runs for all).
        assert r["mse_mean"] == pytest.approx(np.mean([v["mse_mean"] for v in r["vehicles"]]), rel=1e-12)
    assert main(["simulate", "--scheme", "tucf", "--runs", "2", "--vehicles", "2",
                 "--set", "fleet.sharing=round-robin"]) == 0
    text = capsys.readouterr().out
    assert "2 vehicles round-robin" in text and "MSE m² per vehicle" in text and "0,0,5" in text
