"""The array engine's record of each run's squared error at Eq. 9's samples, and the error-over-time curves built on
it (gsrc_mav/experiments/jobs.py::error_curves), against the event engine's tracks, run by run.

The recorded errors must be ``squared_errors`` of the event engine's track to a relative 1e-9 (the closed form per
straight piece against interpolating the track), on both backends; the curves must be those the event engine's
runs give, and run 0's track and lag the event engine's own.
"""

import numpy as np
import pytest

from gsrc_mav.experiments.jobs import error_curves
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import stream_key, stream_keys
from gsrc_mav.model.generators import make_generator
from gsrc_mav.model.metrics import ci95, interpolate_track, sample_times, squared_errors
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl.env import random_target
from gsrc_mav.sim import array, simulator
from gsrc_mav.sim.array import ArrayEpisodes, numba_available, numba_missing, run_array
from gsrc_mav.sim.simulator import run_episode

NEEDS_NUMBA = pytest.mark.skipif(not numba_available(), reason=f"backend numba: {numba_missing()}")


@pytest.fixture(params=[pytest.param("numba", marks=NEEDS_NUMBA), "numpy"])
def backend(request):
    return request.param


# The paper scenario's line and random trajectories, and a proactive point (every scheme over K_max = 4).
POINTS = {"line": ([], False), "random": (["trajectory.kind=random"], False), "k4": (["link.k_max=4"], True)}
RUNS, SEED = 6, 2


def point(name):
    overrides, proactive = POINTS[name]
    sc = load_scenario("paper", overrides)
    return sc.with_all_proactive() if proactive else sc


_EVENT: dict = {}


def event_squared_errors(name, scheme):
    """The event engine's squared errors of runs 0..RUNS-1 and their MSEs (once for both backends)."""
    if (name, scheme) not in _EVENT:
        sc = point(name)
        spec, target = sc.scheme(scheme), build_trajectory(sc)
        gen = make_generator(spec.generator, sc, target, scheme=spec)
        eps = [run_episode(sc, spec, stream_key(SEED, r), gen, target) for r in range(RUNS)]
        _EVENT[name, scheme] = (np.array([squared_errors(e.track_times, e.track_points, target, sc.timing.n_m)
                                          for e in eps]), np.array([e.mse for e in eps]))
    return _EVENT[name, scheme]


@pytest.mark.parametrize("name", list(POINTS))
@pytest.mark.parametrize("scheme", ["tucf", "vaqom"])
def test_recorded_squared_errors_equal_the_event_engines_run_by_run(name, scheme, backend):
    sc = point(name)
    spec, target = sc.scheme(scheme), build_trajectory(sc)
    gen = make_generator(spec.generator, sc, target, scheme=spec)
    res = run_array(sc, spec, stream_keys(SEED, RUNS), gen, target, backend=backend, record_errors=True)
    want, mse = event_squared_errors(name, scheme)
    assert res.errors.shape == (RUNS, sc.timing.n_tti * sc.timing.n_m) == want.shape
    assert not np.isnan(res.errors).any()                 # every sample scored
    for r in range(RUNS):
        np.testing.assert_allclose(res.errors[r], want[r], rtol=1e-9, atol=1e-12, err_msg=f"run {r}")
    np.testing.assert_allclose(res.errors.mean(axis=1), res.mse, rtol=1e-12)
    np.testing.assert_allclose(res.mse, mse, rtol=1e-9)


def test_recording_off_stores_nothing_and_leaves_the_mse_as_it_was(backend):
    sc = point("random")
    spec, target = sc.scheme("vaqom"), build_trajectory(sc)
    gen = make_generator(spec.generator, sc, target, scheme=spec)
    keys = stream_keys(SEED, RUNS)
    off = run_array(sc, spec, keys, gen, target, backend=backend)
    on = run_array(sc, spec, keys, gen, target, backend=backend, record_errors=True)
    assert off.errors is None and on.errors is not None
    np.testing.assert_array_equal(off.mse, on.mse)
    assert ArrayEpisodes(sc, spec, keys, target, backend=backend)._errors.size == 0


def test_recorded_errors_with_a_target_per_run(backend):
    sc = point("line")
    rng = np.random.default_rng(4)
    targets = [random_target(sc, rng) for _ in range(4)]
    keys = stream_keys(SEED, 4)
    res = run_array(sc, sc.scheme("vaqom"), keys, make_generator("planned", sc, targets[0]),
                    np.stack([t.waypoints for t in targets]), backend=backend, record_errors=True)
    for r, (k, t) in enumerate(zip(keys, targets)):
        e = run_episode(sc, sc.scheme("vaqom"), int(k), make_generator("planned", sc, t), t)
        np.testing.assert_allclose(res.errors[r], squared_errors(e.track_times, e.track_points, t, sc.timing.n_m),
                                   rtol=1e-9, atol=1e-12, err_msg=f"run {r}")


def reference_curves(sc, scheme, curve_runs, seed):
    """error_curves as it was: every run flown by the event engine and scored from its track."""
    first, stop = curve_runs
    spec, target = sc.scheme(scheme), build_trajectory(sc)
    channel = A2GChannel(sc.channel)
    gen = make_generator(spec.generator, sc, target, scheme=spec)
    eps = [run_episode(sc, spec, stream_key(seed, r), gen, target, channel) for r in range(first, stop)]
    errors = np.sqrt([squared_errors(e.track_times, e.track_points, target, sc.timing.n_m) for e in eps])
    t = sample_times(target.tti, target.n_tti, sc.timing.n_m)
    out = {"error_runs": len(eps), "error_times": t.tolist(), "error_mean": errors.mean(axis=0),
           "error_ci95": np.array([ci95(col) for col in errors.T]), "error_values": errors}
    if first == 0:
        heading = target.waypoints[-1] - target.waypoints[0]
        heading = heading / np.linalg.norm(heading)
        lag = (target.at(t) - interpolate_track(eps[0].track_times, eps[0].track_points, t)) @ heading
        out.update(lag=lag.tolist(), track=eps[0].track_points[:, :2].tolist(),
                   target=target.waypoints[:, :2].tolist())
    return out


def assert_same_curves(got, want):
    assert got.keys() == want.keys()
    assert got["error_runs"] == want["error_runs"] and got["error_times"] == want["error_times"]
    np.testing.assert_allclose(got["error_values"], want["error_values"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got["error_mean"], want["error_mean"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got["error_ci95"], want["error_ci95"], rtol=1e-7, atol=1e-9)
    for k in ("lag", "track", "target"):      # run 0 flown by the event engine, as before
        assert got.get(k) == want.get(k)


def counting_event_runs(monkeypatch):
    flown = []

    def counted(sc, scheme, stream, *a, **kw):
        flown.append(int(stream))
        return run_episode(sc, scheme, stream, *a, **kw)

    monkeypatch.setattr(simulator, "run_episode", counted)
    return flown


# A fixed scheme and a DQN flying the paper scenario's shipped checkpoint; first = 0 (with run 0's track) and not.
@pytest.mark.parametrize("name,scheme", [("line", "tucf"), ("random", "vaqom"), ("random", "gsrc"),
                                         ("line", "deeppro")])
@pytest.mark.parametrize("curve_runs", [(0, 6), (3, 9)])
def test_error_curves_equal_the_event_engines_and_fly_only_run_0_there(name, scheme, curve_runs, monkeypatch):
    sc = point(name)
    want = reference_curves(sc, scheme, curve_runs, SEED)
    flown = counting_event_runs(monkeypatch)
    got = error_curves(sc, scheme, curve_runs, SEED)
    assert flown == ([stream_key(SEED, 0)] if curve_runs[0] == 0 else [])
    assert_same_curves(got, want)
    assert got["error_mean"] == np.asarray(got["error_mean"]).tolist()      # the output's types as before
    assert isinstance(got["error_ci95"], list) and isinstance(got["error_values"], np.ndarray)


def test_a_scheme_the_array_engine_does_not_run_flies_every_run_in_the_event_engine(monkeypatch):
    sc = load_scenario("paper", ["channel.power_dbm=0", "schemes.th.queue=hold"])
    want = reference_curves(sc, "th", (0, 4), SEED)
    flown = counting_event_runs(monkeypatch)
    monkeypatch.setattr(array, "run_array", None)                # not reached
    got = error_curves(sc, "th", (0, 4), SEED)
    assert flown == [stream_key(SEED, r) for r in range(4)]
    assert_same_curves(got, want)
