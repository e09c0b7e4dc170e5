"""The array engine against the event engine, run by run, on the same index-addressed draws (docs/design.md §3).

Every built-in scheme, compositions, both VA-QOM budget readings and a small Q_max, the line, random, CSV and
.plan trajectories, and the K_max / T_rep sweep points, including (K_max - 1) T_rep = T and arrivals that spill
over several TTIs. Each run's MSE must agree to a relative 1e-9, and its transmissions, losses and the AoI of
every command at the start of its execution must be the same.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.model import generators
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import stream_key, stream_keys
from gsrc_mav.model.generators import make_generator
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import TargetTrajectory, build_trajectory
from gsrc_mav.rl.env import random_target
from gsrc_mav.sim.array import (
    ArrayEpisodes,
    choose_engine,
    numba_available,
    numba_missing,
    run_array,
    simulate_runs,
)
from gsrc_mav.sim.simulator import Episode, run_episode, run_scheme

from .conftest import DEAD, PERFECT

EXAMPLES = Path(__file__).parents[1] / "examples"
COMPOSED = ["schemes.fb_pro_vaqom.generator=feedback", "schemes.fb_pro_vaqom.link=proactive",
            "schemes.fb_pro_vaqom.queue=vaqom", "schemes.planned_pro_vaqom.generator=planned",
            "schemes.planned_pro_vaqom.link=proactive", "schemes.planned_pro_vaqom.queue=vaqom"]


def assert_same_runs(array_runs, event_runs):
    assert len(array_runs) == len(event_runs)
    for r, (a, e) in enumerate(zip(array_runs, event_runs)):
        assert a.commands == e.commands, f"run {r}"
        assert a.transmissions == e.transmissions, f"run {r}: transmissions {a.transmissions} != {e.transmissions}"
        assert a.lost == e.lost, f"run {r}: lost {a.lost} != {e.lost}"
        assert a.mse == pytest.approx(e.mse, rel=1e-9, abs=1e-12), f"run {r}: mse {a.mse!r} != {e.mse!r}"
        assert len(a.aoi_at_start) == len(e.aoi_at_start), f"run {r}: commands started"
        np.testing.assert_allclose(a.aoi_at_start, e.aoi_at_start, rtol=1e-9, atol=1e-15, err_msg=f"run {r}")


# Both backends must be the event engine's twin: the compiled TTI (Numba, a dependency; where it does not import,
# its tests show as skipped with the reason) and the numpy passes.
NEEDS_NUMBA = pytest.mark.skipif(not numba_available(), reason=f"backend numba: {numba_missing()}")


@pytest.fixture(params=[pytest.param("numba", marks=NEEDS_NUMBA), "numpy"])
def backend(request):
    return request.param


_EVENT: dict = {}


def check(sc, scheme, runs, seed, backend, vehicle=0):
    # The event engine's runs once for both backends (the digest leaves the fleet out: its section is in the key).
    key = (sc.digest(), repr(sc.fleet), scheme, runs, seed, vehicle)
    if key not in _EVENT:
        _EVENT[key] = run_scheme(sc, scheme, runs, seed, vehicle=vehicle)
    assert_same_runs(simulate_runs(sc, scheme, runs, seed, "array", backend=backend, vehicle=vehicle), _EVENT[key])


@pytest.mark.parametrize("scheme,runs", [("tucf", 25), ("vaqom", 25), ("feedback", 20), ("deeppro", 10),
                                         ("gsrc", 10)])
def test_every_builtin_scheme_equals_the_event_engine_run_by_run(scheme, runs, backend):
    check(load_scenario("paper"), scheme, runs, 0, backend)


@pytest.mark.parametrize("scheme", ["tucf", "vaqom", "gsrc", "fb_pro_vaqom"])
def test_random_trajectory_run_by_run(scheme, backend):
    sc = load_scenario("paper", ["trajectory.kind=random"] + COMPOSED)
    check(sc, scheme, 10 if scheme == "gsrc" else 20, seed=3, backend=backend)


@pytest.mark.parametrize("kind,file", [("csv", "figure8.csv"), ("plan", "square.plan")])
@pytest.mark.parametrize("scheme", ["tucf", "vaqom", "fb_pro_vaqom"])
def test_csv_and_plan_trajectories_run_by_run(kind, file, scheme, backend):
    sc = load_scenario("paper", [f"trajectory.kind={kind}", f"trajectory.file={EXAMPLES / file}"] + COMPOSED)
    check(sc, scheme, 10, seed=1, backend=backend)


@pytest.mark.parametrize("budget", ["true", "false"])
@pytest.mark.parametrize("q_max", [1, 2, 10])
def test_vaqom_both_budget_readings_and_small_q_max(budget, q_max, backend):
    sc = load_scenario("paper", [f"queue.budget={budget}", f"queue.q_max={q_max}"] + COMPOSED)
    for scheme in ("vaqom", "planned_pro_vaqom"):
        check(sc, scheme, 10, seed=2, backend=backend)


@pytest.mark.parametrize("k_max,t_rep", [(1, 5e-5), (5, 5e-5), (3, 1e-5), (3, 2.5e-4), (3, 5e-4), (2, 1e-3)])
def test_k_max_t_rep_sweep_points_with_every_scheme_proactive(k_max, t_rep, backend):
    # (3, 5e-4) and (2, 1e-3) put the last repetition at t_i itself, and its arrival in the next TTI.
    sc = load_scenario("paper", [f"link.k_max={k_max}", f"link.t_rep={t_rep!r}"] + COMPOSED).with_all_proactive()
    for scheme in ("tucf", "vaqom", "fb_pro_vaqom"):
        check(sc, scheme, 8, seed=4, backend=backend)


@pytest.mark.parametrize("bandwidth", [3e5, 1e5])
def test_arrivals_spilling_over_several_ttis(bandwidth, backend):
    # At 100 kHz a decodable command takes up to 3.8 ms (Eq. 4 at the threshold): up to four TTIs in flight.
    sc = load_scenario("paper", [f"channel.bandwidth_hz={bandwidth!r}", "link.t_rep=3e-4"] + COMPOSED)
    eps = ArrayEpisodes(sc, sc.scheme("planned_pro_vaqom"), stream_keys(0, 2))
    assert eps._w >= (5 if bandwidth == 1e5 else 3)
    for scheme in ("tucf", "vaqom", "planned_pro_vaqom", "fb_pro_vaqom"):
        check(sc, scheme, 8, seed=5, backend=backend)


@pytest.mark.parametrize("sharing", ["parallel", "round-robin"])
def test_a_fleet_of_three_every_vehicle_run_by_run(sharing, backend):
    sc = load_scenario("paper", ["fleet.vehicles=3", f"fleet.sharing={sharing}"] + COMPOSED)
    for scheme, runs in (("tucf", 8), ("vaqom", 8), ("fb_pro_vaqom", 8), ("gsrc", 4)):
        for v in range(3):
            check(sc, scheme, runs, seed=6, backend=backend, vehicle=v)


@pytest.mark.parametrize("extra", [["queue.budget=false", "trajectory.kind=random"],
                                   ["channel.bandwidth_hz=1e5", "link.t_rep=3e-4"]])
def test_a_round_robin_fleet_holding_commands_or_with_arrivals_spilling_over_ttis(extra, backend):
    # At 100 kHz a command may be in flight over up to five TTIs, so slots of TTIs without a command (two of
    # every three) are recycled among slots with one.
    sc = load_scenario("paper", ["fleet.vehicles=3", "fleet.sharing=round-robin"] + extra + COMPOSED)
    for scheme in ("tucf", "vaqom", "planned_pro_vaqom", "fb_pro_vaqom"):
        for v in range(3):
            check(sc, scheme, 6, seed=7, backend=backend, vehicle=v)


def test_an_episode_of_one_tti(backend):
    # The compiled open-loop path once counted the slot no command had used as a lost command.
    sc = load_scenario("paper", ["timing.n_tti=1"])
    for scheme in ("tucf", "vaqom"):
        check(sc, scheme, 20, seed=0, backend=backend)


def test_perfect_and_dead_channels_by_hand(backend):
    # Perfect: every command decoded at once, so the UAV flies the target exactly; dead: it hovers at p_0.
    for scheme in ("tucf", "vaqom"):
        for r in simulate_runs(load_scenario("paper", PERFECT), scheme, 5, 0, "array", backend=backend):
            assert r.lost == 0 and r.transmissions == r.commands == 99
            assert r.mse == pytest.approx(0.0, abs=1e-12)
    sc = load_scenario("paper", DEAD)
    target = build_trajectory(sc)
    hover = np.mean(np.sum((target.at(np.arange(1, 99 * 9 + 1) * 1e-3 / 9) - target.g(0)) ** 2, axis=1))
    for r in simulate_runs(sc, "vaqom", 3, 0, "array", backend=backend):
        assert r.lost == 99 and r.aoi_at_start == []
        assert r.mse == pytest.approx(hover, rel=1e-12)


def test_stepping_api_reports_the_event_engines_positions_every_tti(backend):
    sc = load_scenario("paper", COMPOSED)
    scheme = sc.scheme("fb_pro_vaqom")
    target = build_trajectory(sc)
    gen = make_generator("feedback", sc, target)
    eps = ArrayEpisodes(sc, scheme, stream_keys(9, 4), target, backend=backend)
    singles = [Episode(sc, scheme, stream_key(9, r), target) for r in range(4)]
    while not eps.done:
        i = eps.i + 1
        p = eps.run_tti(gen.commands(i, (i - 1) * eps.tti, eps.positions))
        for r, ep in enumerate(singles):
            ep.run_tti(gen.command(i, (i - 1) * ep.tti, ep.position))
            np.testing.assert_array_equal(p[r], ep.position)
    assert eps.done and eps.i == 99
    with pytest.raises(RuntimeError):
        eps.run_tti(np.zeros(3))
    res = eps.finish()
    assert_same_runs(res.runs(), [ep.finish() for ep in singles])


def test_per_run_targets_equal_one_episode_per_target(backend):
    sc = load_scenario("paper")
    rng = np.random.default_rng(4)
    targets = [random_target(sc, rng) for _ in range(5)]
    keys = stream_keys(2, 5)
    gen = make_generator("planned", sc, targets[0])
    res = run_array(sc, sc.scheme("vaqom"), keys, gen, np.stack([t.waypoints for t in targets]), backend=backend)
    event = [run_episode(sc, sc.scheme("vaqom"), int(k), make_generator("planned", sc, t), t)
             for k, t in zip(keys, targets)]
    assert_same_runs(res.runs(), event)


def test_targets_of_the_wrong_shape_and_unknown_backends_are_refused():
    sc = load_scenario("paper")
    with pytest.raises(ValueError, match="targets"):
        ArrayEpisodes(sc, sc.scheme("tucf"), stream_keys(0, 3), np.zeros((2, 100, 3)))
    with pytest.raises(ValueError, match="backend"):
        ArrayEpisodes(sc, sc.scheme("tucf"), stream_keys(0, 3), backend="gpu")


class CommandOnly:
    """A user's generator with no batched commands(): the array engine cannot run it."""

    def __init__(self, target: TargetTrajectory):
        self.target = target

    def reset(self):
        pass

    def command(self, i, t_gen, p_prev):
        return (self.target.g(i) - p_prev) / self.target.tti


def test_a_users_own_generator_falls_back_to_the_event_engine_and_says_so(monkeypatch):
    sc = load_scenario("paper")
    monkeypatch.setitem(generators.GENERATORS, "planned", lambda sc, target, **kw: CommandOnly(target))
    notes = []
    runs = simulate_runs(sc, "tucf", 3, 0, on_fallback=notes.append)
    assert len(notes) == 1 and "event engine" in notes[0] and "CommandOnly" in notes[0]
    assert hasattr(runs[0], "track_points")             # event-engine results
    with pytest.raises(ValueError, match="cannot run"):
        simulate_runs(sc, "tucf", 3, 0, "array")


def test_a_wrapped_channel_runs_on_the_event_engine():
    class Wrapped(A2GChannel):
        pass

    sc = load_scenario("paper")
    assert choose_engine("auto", make_generator("planned", sc, build_trajectory(sc)), Wrapped(sc.channel))[0] == \
        "event"
    assert choose_engine("auto", make_generator("planned", sc, build_trajectory(sc)), None)[0] == "array"
    with pytest.raises(ValueError, match="unknown engine"):
        choose_engine("fast", None, None)


def test_chunks_do_not_change_the_numbers(backend):
    sc = load_scenario("paper")
    whole = simulate_runs(sc, "vaqom", 25, 7, "array", backend=backend)
    chunked = simulate_runs(sc, "vaqom", 25, 7, "array", chunk=6, backend=backend)
    assert [r.mse for r in whole] == [r.mse for r in chunked]


def test_simulate_cli_engines_print_the_same_json(capsys):
    from gsrc_mav.cli.main import main

    out = {}
    for engine in ("array", "event"):
        assert main(["simulate", "--runs", "8", "--scheme", "tucf,vaqom", "--seed", "3", "--engine", engine,
                     "--json"]) == 0
        out[engine] = json.loads(capsys.readouterr().out)
    assert out["array"].keys() == out["event"].keys() == {"scenario", "results"}
    for name in ("tucf", "vaqom"):
        a, e = out["array"]["results"][name], out["event"]["results"][name]
        assert a.keys() == e.keys()
        for k in a:
            assert a[k] == pytest.approx(e[k], rel=1e-9)


# A process that runs the compiled TTI on 6 runs and says whether its first call compiled or loaded the cache.
KERNEL_CHILD = """
import json
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.sim import array_numba
from gsrc_mav.sim.array import simulate_runs
runs = simulate_runs(load_scenario("paper"), "vaqom", 6, 3, "array", backend="numba")
st = array_numba._run_block.stats
print(json.dumps({"mse": [r.mse for r in runs], "lost": [r.lost for r in runs],
                  "misses": sum(st.cache_misses.values()), "hits": sum(st.cache_hits.values())}))
"""


def _children(script, n, env):
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(n)]
    try:
        return [(p.communicate(timeout=250), p.returncode) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


@NEEDS_NUMBA
def test_two_fresh_processes_compiling_the_kernel_at_once_share_one_compile(tmp_path):
    # A fresh clone's first `reproduce --workers 2`: two processes reach the kernel at once with an empty cache.
    # The cache's lock lets one compile; the other waits and loads what it saved. Both give the event engine's runs.
    cache = tmp_path / "numba-cache"
    env = {k: v for k, v in os.environ.items() if k != "GSRC_MAV_NUMPY"} | {"NUMBA_CACHE_DIR": str(cache)}
    results = []
    for (out, err), rc in _children(KERNEL_CHILD, 2, env):
        assert rc == 0, err
        results.append(json.loads(out))
    event = run_scheme(load_scenario("paper"), "vaqom", 6, 3)
    for r in results:
        assert r["mse"] == pytest.approx([e.mse for e in event], rel=1e-9)
        assert r["lost"] == [e.lost for e in event]
    assert sorted((r["misses"], r["hits"]) for r in results) == [(0, 1), (1, 0)]
    assert len(list(cache.rglob("array_numba._run_block-*.nbi"))) == 1


NO_NUMBA_CHILD = """
import json, sys
sys.modules["numba"] = None            # import numba fails, as where its wheel is missing
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.sim.array import backend_choice, simulate_runs
runs = simulate_runs(load_scenario("paper"), "vaqom", 6, 3)
print(json.dumps({"choice": backend_choice(), "mse": [r.mse for r in runs], "lost": [r.lost for r in runs]}))
"""


def test_without_numba_the_numpy_passes_run_and_say_so_once():
    env = {k: v for k, v in os.environ.items() if k != "GSRC_MAV_NUMPY"}
    ((out, err), rc), = _children(NO_NUMBA_CHILD, 1, env)
    assert rc == 0, err
    r = json.loads(out)
    assert r["choice"][0] == "numpy" and r["choice"][1].startswith("the compiled TTI does not import (")
    assert err.splitlines() == [f"gsrc-mav: {r['choice'][1]}; the array engine runs its numpy passes (the same "
                                "numbers, slower)"]
    event = run_scheme(load_scenario("paper"), "vaqom", 6, 3)
    assert r["mse"] == pytest.approx([e.mse for e in event], rel=1e-9) and r["lost"] == [e.lost for e in event]


BENCH_SIM = ["bench", "sim", "--episodes", "2", "--runs", "4", "--scheme", "tucf", "--json"]


def test_bench_sim_names_the_numpy_backend_when_asked(monkeypatch, capsys):
    from gsrc_mav.cli.main import main

    monkeypatch.setenv("GSRC_MAV_NUMPY", "1")
    assert main(BENCH_SIM) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["array_backend"], out["array_backend_why"]) == ("numpy", "GSRC_MAV_NUMPY is set")


@NEEDS_NUMBA
def test_bench_sim_names_the_compiled_backend_by_default(monkeypatch, capsys):
    import numba

    from gsrc_mav.cli.main import main

    monkeypatch.delenv("GSRC_MAV_NUMPY", raising=False)
    assert main(BENCH_SIM) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["array_backend"], out["array_backend_why"]) == ("numba", f"the TTI compiled by Numba "
                                                                          f"{numba.__version__}")
