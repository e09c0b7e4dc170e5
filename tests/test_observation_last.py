"""The relative-last state: S_i, g_i - p_{i-1} and m_{i-1} T, the command the BS sent last, over v_max T. By hand
in the encoder and the envs; the DQN generator carries it from TTI to TTI the same way in the event engine, both
backends of the array engine and the socket BS's per-vehicle generator; a short training's checkpoint loads,
simulates and the socket BS takes it. And the two trainer fields measured beside it: the squared reward and the
closed-loop share of the exploratory actions."""

import numpy as np
import pytest

from gsrc_mav.model.draws import stream_keys
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl.config import DqnConfig, preset
from gsrc_mav.rl.dqn import init_networks
from gsrc_mav.rl.env import ObservationSpec, WaypointEnv, action_table, observation_bound
from gsrc_mav.rl.policy import DqnGenerator
from gsrc_mav.rl.vector_env import WaypointVectorEnv
from gsrc_mav.sim.array import numba_available, run_array
from gsrc_mav.sim.simulator import run_episode

T = 1e-3    # the paper's TTI; v_max T = 5000 m/s x 1 ms = 5 m


def index_of(sc, velocity) -> int:
    return int(np.flatnonzero((action_table(sc) == velocity).all(axis=1))[0])


def test_encoder_and_bound_by_hand():
    sc = load_scenario("paper")
    spec = ObservationSpec.from_scenario(sc, "relative-last")
    assert spec.dim == 10 and spec.uses_last and not spec.uses_queue
    assert not ObservationSpec.from_scenario(sc, "relative").uses_last
    p, g = np.array([10.0, 20.0, 0.0]), np.array([13.0, 16.0, 0.0])
    # m_{i-1} = (2000, -1000, 0) m/s: m_{i-1} T = (2, -1, 0) m, over 5 m (0.4, -0.2, 0); g_i - p_{i-1} = (3, -4, 0)
    obs = spec.encode(p, 0.0, g, g, last=np.array([2.0, -1.0, 0.0]))
    assert obs[4:7] == pytest.approx([0.6, -0.8, 0.0]) and obs[7:] == pytest.approx([0.4, -0.2, 0.0])
    assert spec.encode(p, 0.0, g, g)[7:].tolist() == [0.0, 0.0, 0.0]      # nothing sent yet
    rows = spec.encode_batch(np.stack([p, p]), 0.0, g, g, last=np.array([[2.0, -1.0, 0.0], [0.0, 5.0, 0.0]]))
    assert rows[0].tolist() == obs.tolist() and rows[1, 7:] == pytest.approx([0.0, 1.0, 0.0])
    # max|V^a| T per axis over v_max T: 1, 1 and 0 (V^Z = {0}), with the bound's headroom
    assert observation_bound(sc, spec, build_trajectory(sc), "fixed")[7:] == pytest.approx([1, 1, 0], abs=3e-6)
    assert preset("robust-long-relative-last", 1000).observation == "relative-last"


@pytest.mark.parametrize("make", ["scalar", "vector"])
def test_envs_carry_the_last_action(make):
    sc = load_scenario("paper")
    a1, a2 = index_of(sc, [2000, -1000, 0]), index_of(sc, [-3000, 4000, 0])
    if make == "scalar":
        env = WaypointEnv(sc, "gsrc", "relative-last")
        obs, _ = env.reset(seed=3)
        assert obs[7:].tolist() == [0.0, 0.0, 0.0]
        assert env.step(a1)[0][7:] == pytest.approx([0.4, -0.2, 0.0])
        assert env.step(a2)[0][7:] == pytest.approx([-0.6, 0.8, 0.0])
        env.reset(seed=4)
        assert env._obs()[7:].tolist() == [0.0, 0.0, 0.0]                 # a new episode: nothing sent
    else:
        env = WaypointVectorEnv(2, sc, "gsrc", "relative-last")
        obs, _ = env.reset(seed=3)
        assert not obs[:, 7:].any()
        obs = env.step(np.array([a1, a2]))[0]
        assert obs[:, 7:] == pytest.approx(np.array([[0.4, -0.2, 0.0], [-0.6, 0.8, 0.0]]))


class Recording(DqnGenerator):
    """The DQN generator, keeping every state it encoded, run by run."""

    def __init__(self, *args):
        super().__init__(*args)
        self.seen = []

    def command(self, i, t_gen, p_prev, queue=None):
        self.seen.append(self.obs_spec.encode(p_prev, t_gen, self.target.g(i), self.target.g(i - 1), None,
                                              self.last))
        return super().command(i, t_gen, p_prev, queue)

    def commands(self, i, t_gen, p_prev, targets=None, queue=None):
        out = super().commands(i, t_gen, p_prev, targets, queue)
        self.seen.append(out * self.target.tti)
        return out


@pytest.mark.parametrize("scheme", ["deeppro", "gsrc"])
def test_event_and_array_engines_run_the_same_policy_run_by_run(scheme):
    sc = load_scenario("paper-fit")
    spec = ObservationSpec.from_scenario(sc, "relative-last")
    q, _ = init_networks(spec.dim, len(action_table(sc)), preset("robust-long-relative-last", 4),
                         np.random.default_rng(5), (11, 11, 1))
    target = build_trajectory(sc)
    streams = stream_keys(3, 10)
    event = Recording(q, spec, action_table(sc), target)
    results = []
    for s in streams:
        results.append(run_episode(sc, sc.scheme(scheme), int(s), event, target))
        # The state at TTI i holds m_{i-1} T: zeros at TTI 1, then the command sent one TTI before.
        episode = np.stack(event.seen[-sc.timing.n_tti:])
        assert not episode[0, 7:].any()
    seen = np.stack(event.seen).reshape(len(streams), sc.timing.n_tti, -1)
    sent = seen[:, 1:, 7:] * spec.rel_scale                     # m_1 T ... m_{N-1} T of every run
    assert np.abs(sent).sum() > 0 and len({tuple(r) for r in sent.reshape(-1, 3)}) > 1
    backends = ["numpy"] + (["numba"] if numba_available() else [])
    for backend in backends:
        gen = Recording(q, spec, action_table(sc), target)
        got = run_array(sc, sc.scheme(scheme), streams, gen, target, backend=backend)
        commands = np.stack(gen.seen).transpose(1, 0, 2)        # m_i T of every run and TTI
        assert np.allclose(commands[:, :-1], sent, rtol=1e-6, atol=1e-9), backend
        assert got.transmissions.tolist() == [r.transmissions for r in results]
        assert np.allclose(got.mse, [r.mse for r in results], rtol=1e-12, atol=0)


def test_a_short_training_saves_a_checkpoint_that_simulates_and_the_socket_bs_takes(tmp_path):
    from gsrc_mav.rl.checkpoint import load_checkpoint, save_checkpoint
    from gsrc_mav.rl.train import train_policy
    from gsrc_mav.sim.array import simulate_runs
    from gsrc_mav.station import ServedVehicle

    sc = load_scenario("paper-fit")
    cfg = preset("robust-long-relative-last", 4, num_envs=2, learning_starts=50, select_every=2, select_runs=2)
    result = train_policy(sc, "gsrc", cfg, seed=2)
    assert result.steps > 0 and result.obs_spec.kind == "relative-last"
    path, _ = save_checkpoint(tmp_path / "q.pt", result, sc, "gsrc", 2, "test")
    assert load_checkpoint(path, sc, scheme=sc.scheme("gsrc")).obs_spec == result.obs_spec
    kw = {"checkpoint": str(path)}
    array = simulate_runs(sc, "gsrc", 6, 0, "array", generator_kwargs=kw)
    event = simulate_runs(sc, "gsrc", 6, 0, "event", generator_kwargs=kw)
    assert [r.transmissions for r in array] == [r.transmissions for r in event]
    assert np.allclose([r.mse for r in array], [r.mse for r in event], rtol=1e-12, atol=0)
    # The BS knows what it sent: the socket BS's generator keeps m_{i-1} itself, one per vehicle.
    vehicle = ServedVehicle(sc, sc.scheme("gsrc"), 1, build_trajectory(sc), kw)
    m1 = vehicle.generator.command(1, 0.0, build_trajectory(sc).g(0))
    assert vehicle.generator.last == pytest.approx(m1 * sc.timing.tti)
    vehicle.generator.reset()
    assert vehicle.generator.last is None


def test_learned_rewards_by_hand():
    assert DqnConfig().learned_rewards(-10.0) == pytest.approx(-2.0)          # Eq. 11 x 1 / (v_max T)
    assert DqnConfig(reward="squared").learned_rewards(np.array([-10.0, -0.5])) == pytest.approx([-4.0, -0.01])
    with pytest.raises(ScenarioError, match="dqn.reward"):
        DqnConfig(reward="cubed")


def test_closed_loop_actions_by_hand():
    sc = load_scenario("paper")
    env = WaypointVectorEnv(3, sc, "deeppro", "relative")
    env.reset(seed=0)
    g1 = env.waypoints[:, 1]
    # (g_1 - p_0) / T: (2.6, -1.4) m in 1 ms is (2600, -1400) m/s -> (3000, -1000); 9 m -> 9000, clipped to 5000;
    # 2.5 m -> 2500, a tie between 2000 and 3000 -> the lower
    env.positions = g1 - np.array([[2.6, -1.4, 0.0], [9.0, 0.0, 0.0], [2.5, -0.2, 0.0]])
    want = [[3000, -1000, 0], [5000, 0, 0], [2000, 0, 0]]
    assert env.closed_loop_actions().tolist() == [index_of(sc, w) for w in want]
    with pytest.raises(ScenarioError, match="dqn.guide"):
        DqnConfig(guide=1.5)
