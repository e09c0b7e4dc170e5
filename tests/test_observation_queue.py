"""The relative-queue state: S_i, g_i - p_{i-1} and the displacement the UAV's receiver queue still holds at t_{i-1}
(velocity x remaining budget, summed over the queued commands), over v_max T. By hand on scripted arrivals; the event
engine and both backends of the array engine feed the generator the same feature run by run; a short training's
checkpoint loads and simulates; the socket BS refuses it."""

import json
import math

import numpy as np
import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model.channel import A2GChannel, Transmission
from gsrc_mav.model.draws import stream_keys
from gsrc_mav.model.generators import SOCKET_QUEUE_REFUSAL
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl.config import preset
from gsrc_mav.rl.dqn import init_networks
from gsrc_mav.rl.env import ObservationSpec, WaypointEnv, action_table, observation_bound
from gsrc_mav.rl.policy import DqnGenerator
from gsrc_mav.sim.array import numba_available, run_array
from gsrc_mav.sim.simulator import run_episode

T = 1e-3


class ScriptedArrivals(A2GChannel):
    """Every copy of the command generated in TTI i decodes and arrives at ``arrivals[i]`` (seconds)."""

    def __init__(self, cfg, arrivals):
        super().__init__(cfg)
        self.arrivals, self.t = arrivals, 0.0

    def transmit(self, position, u_los, fading):
        t_cc = self.arrivals[math.floor(self.t / T + 1e-9) + 1] - self.t
        return Transmission(True, 1e3, True, t_cc)


def scripted_env(scheme, arrivals):
    sc = load_scenario("paper")
    env = WaypointEnv(sc, scheme, "relative-queue")
    env.channel = ScriptedArrivals(sc.channel, arrivals)
    env.reset(seed=0)
    ep = env.episode
    send = ep._send

    def timed_send(i, t0, velocity):          # the scripted channel reads the send time from the episode
        env.channel.t = t0
        send(i, t0, velocity)
    ep._send = timed_send
    return sc, env


@pytest.mark.parametrize("scheme, at_t2", [
    # TUCF's latest queue: m_2 (arrived 1.2 T) replaced m_1; at t_2 it has T - 0.8 T = 0.2 T left: 0.2 T v_2.
    ("deeppro", (-0.6, 0.8, 0.0)),
    # VA-QOM: m_1 (arrived 0.3 T, 0.1 T left at 1.2 T) stays queued behind the fresh m_2: 0.2 T v_2 + 0.1 T v_1.
    ("gsrc", (-0.4, 0.7, 0.0)),
])
def test_queued_displacement_by_hand(scheme, at_t2):
    # m_1 = (2000, -1000, 0) m/s arrives at 0.3 T: at t_1 = T it has run 0.7 T of its budget T, 0.3 T is left, so
    # the queue still holds 0.3 T v_1 = (0.6, -0.3, 0) m; over v_max T = 5 m that is (0.12, -0.06, 0).
    sc, env = scripted_env(scheme, {1: 0.3 * T, 2: 1.2 * T, 3: 2.5 * T})
    table = action_table(sc)
    v1, v2 = [int(np.flatnonzero((table == v).all(axis=1))[0]) for v in ([2000, -1000, 0], [-3000, 4000, 0])]
    obs, *_ = env.step(v1)
    assert obs[7:] == pytest.approx([0.12, -0.06, 0.0], rel=1e-9, abs=1e-12)
    assert env.episode.queued_displacement() == pytest.approx([0.6, -0.3, 0.0], rel=1e-9)
    obs, *_ = env.step(v2)
    assert env.episode.queued_displacement() == pytest.approx(at_t2, rel=1e-9, abs=1e-12)
    assert obs[7:] == pytest.approx(np.array(at_t2) / 5.0, rel=1e-6, abs=1e-7)
    assert obs[4:7] == pytest.approx((build_trajectory(sc).g(3) - env.episode.position) / 5.0, rel=1e-6)


def test_relative_queue_preset_bound_and_refusal_without_a_budget():
    assert preset("robust-long-relative-queue", 1000).observation == "relative-queue"
    assert preset("robust-long-relative-queue", 1000).episodes == 640
    sc = load_scenario("paper")
    spec = ObservationSpec.from_scenario(sc, "relative-queue")
    assert spec.dim == 10 and spec.uses_queue and not ObservationSpec.from_scenario(sc, "relative").uses_queue
    # Q_max = 10 commands with at most T left at 5000 m/s: 50 m per axis over v_max T = 5 m, 10 (z: V^Z = {0}).
    bound = observation_bound(sc, spec, build_trajectory(sc), "fixed")
    assert bound[7:] == pytest.approx([10, 10, 0], rel=1e-5, abs=2e-6)
    with pytest.raises(ValueError, match="needs the queued displacement"):
        spec.encode(np.zeros(3), 0.0, np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="needs a queue with an execution budget"):
        WaypointEnv(load_scenario("paper", ["queue.budget=false"]), "gsrc", "relative-queue")
    WaypointEnv(load_scenario("paper", ["queue.budget=false"]), "deeppro", "relative-queue")   # TUCF's: always T


class Recording(DqnGenerator):
    """The DQN generator, keeping every queued displacement the engine handed it, run by run."""

    def __init__(self, *args):
        super().__init__(*args)
        self.seen = []

    def command(self, i, t_gen, p_prev, queue=None):
        self.seen.append(np.array(queue, float))
        return super().command(i, t_gen, p_prev, queue)

    def commands(self, i, t_gen, p_prev, targets=None, queue=None):
        self.seen.append(np.array(queue, float))
        return super().commands(i, t_gen, p_prev, targets, queue)


@pytest.mark.parametrize("scheme", ["deeppro", "gsrc"])
def test_event_and_array_engines_feed_the_same_queue_feature_run_by_run(scheme):
    # At 100 kHz t_CC is 0.75-5.9 T, so at t_{i-1} the queue holds what is left of earlier commands.
    sc = load_scenario("paper", ["channel.bandwidth_hz=100000.0"])
    spec = ObservationSpec.from_scenario(sc, "relative-queue")
    q, _ = init_networks(spec.dim, len(action_table(sc)), preset("robust-long-relative-queue", 4),
                         np.random.default_rng(11))
    target = build_trajectory(sc)
    streams = stream_keys(3, 12)
    event = Recording(q, spec, action_table(sc), target)
    results = [run_episode(sc, sc.scheme(scheme), int(s), event, target) for s in streams]
    seen_event = np.stack(event.seen).reshape(len(streams), -1, 3)
    backends = ["numpy"] + (["numba"] if numba_available() else [])
    for backend in backends:
        gen = Recording(q, spec, action_table(sc), target)
        got = run_array(sc, sc.scheme(scheme), streams, gen, target, backend=backend)
        seen = np.stack(gen.seen).transpose(1, 0, 2)
        assert np.array_equal(seen, seen_event), backend
        assert got.transmissions.tolist() == [r.transmissions for r in results]
        assert [a.tolist() for a in got.aoi_at_start] == [r.aoi_at_start for r in results]
        assert np.allclose(got.mse, [r.mse for r in results], rtol=1e-12, atol=0)
    # The feature is not trivially zero: most TTI starts find what is left of a command in the queue.
    assert np.mean(np.abs(seen_event).sum(axis=2) > 0) > 0.5


def test_a_short_training_saves_a_checkpoint_that_loads_simulates_and_up_refuses(tmp_path, capsys):
    from gsrc_mav.model.generators import make_generator
    from gsrc_mav.rl.checkpoint import load_checkpoint, save_checkpoint
    from gsrc_mav.rl.train import train_policy
    from gsrc_mav.sim.array import simulate_runs
    from gsrc_mav.station import ServedVehicle

    sc = load_scenario("paper-fit")
    cfg = preset("robust-long-relative-queue", 4, num_envs=2, learning_starts=50, select_every=2, select_runs=2)
    result = train_policy(sc, "gsrc", cfg, seed=2)
    assert result.steps > 0 and result.obs_spec.kind == "relative-queue"
    path, jpath = save_checkpoint(tmp_path / "q.pt", result, sc, "gsrc", 2, "test")
    assert json.loads(jpath.read_text())["preset"] is None     # num_envs moved it off the preset
    loaded = load_checkpoint(path, sc, scheme=sc.scheme("gsrc"))
    assert loaded.obs_spec == result.obs_spec
    gen = make_generator("dqn", sc, build_trajectory(sc), scheme=sc.scheme("gsrc"), checkpoint=str(path))
    assert gen.uses_queue
    kw = {"checkpoint": str(path)}
    array = simulate_runs(sc, "gsrc", 6, 0, "array", generator_kwargs=kw)
    event = simulate_runs(sc, "gsrc", 6, 0, "event", generator_kwargs=kw)
    assert [r.transmissions for r in array] == [r.transmissions for r in event]
    assert np.allclose([r.mse for r in array], [r.mse for r in event], rtol=1e-12, atol=0)
    # The socket BS: the BS process refuses it, and `up` before anything starts, on one line.
    with pytest.raises(ValueError, match="ACK timing"):
        ServedVehicle(sc, sc.scheme("gsrc"), 1, build_trajectory(sc), kw)
    assert main(["up", "--scenario", "paper-fit", "--scheme", "gsrc", "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and SOCKET_QUEUE_REFUSAL in err
