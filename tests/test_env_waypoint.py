"""The DeepPro environment: Gymnasium's API, the 121 actions, Eq. 11's reward by hand, seeding, the two states."""

import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gsrc_mav.model.generators import PlannedGenerator
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl.env import ObservationSpec, WaypointEnv, action_table
from gsrc_mav.sim.simulator import run_episode

EXAMPLES = Path(__file__).parents[1] / "examples"
# Always decodes with t_CC ~ 1e-11 s: mean SNR ~ 1e29 against gamma_th = 3.55, B = 1e12 Hz.
PERFECT = ["channel.power_dbm=100", "channel.noise_dbm=-200", "channel.bandwidth_hz=1e12"]
# Never decodes: mean SNR ~ 1e-19.
DEAD = ["channel.power_dbm=-100", "channel.noise_dbm=50"]


def index_of(sc, v):
    return int(np.flatnonzero((action_table(sc) == np.asarray(v, float)).all(axis=1))[0])


def test_env_passes_gymnasium_checker_with_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(WaypointEnv(load_scenario("paper"), "deeppro"), skip_render_check=True)
        check_env(WaypointEnv(load_scenario("paper"), "gsrc", observation="relative", trajectories="random"),
                  skip_render_check=True)


def test_gym_make_with_no_arguments_is_the_paper_task():
    env = gym.make("gsrc_mav/Waypoint-v0")
    assert env.unwrapped.sc == load_scenario("paper")
    assert env.action_space.n == 121 and env.observation_space.shape == (4,)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == [0.0, 0.0, 0.0, 0.0]
    env.close()


def test_paper_observation_bounds_are_one_v_max_n_tti_t_and_the_episode_length():
    # x, y: at most 5000 m/s for 99 ms = 495 m = pos_scale from p_0; z: V^Z = {0}; t in [0, 99 ms] / 99 ms.
    box = WaypointEnv(load_scenario("paper")).observation_space
    assert box.high == pytest.approx([1, 1, 0, 1], abs=1e-5) and box.low == pytest.approx([-1, -1, 0, 0], abs=1e-5)
    assert np.all(box.high >= [1, 1, 0, 1]) and np.all(box.low <= [-1, -1, 0, 0])


@pytest.mark.parametrize("observation,trajectories,overrides", [
    ("paper", "fixed", []),
    ("relative", "fixed", []),
    ("relative", "random", []),
    ("relative", "fixed", ["trajectory.kind=csv", f"trajectory.file={EXAMPLES / 'figure8.csv'}"]),
    ("relative", "fixed", ["queue.budget=false"]),
])
def test_observation_space_contains_every_observation_at_the_extremes(observation, trajectories, overrides):
    # Flying one corner of V^X x V^Y for the whole episode over a perfect channel reaches the bound (within the
    # commands' ~1e-15 s delays); random actions cover the rest.
    sc = load_scenario("paper", PERFECT + overrides)
    env = WaypointEnv(sc, "gsrc", observation=observation, trajectories=trajectories)
    box = env.observation_space
    corners = [index_of(sc, (vx, vy, 0)) for vx in (-5000, 5000) for vy in (-5000, 5000)]
    policies = [lambda rng, a=a: a for a in corners] + [lambda rng: int(rng.integers(121))] * 3
    reached = np.zeros(box.shape)
    for k, policy in enumerate(policies):
        obs, _ = env.reset(seed=k)
        rng = np.random.default_rng(k)
        done = False
        while not done:
            assert box.contains(obs), (obs, box)
            reached = np.maximum(reached, np.abs(obs))
            obs, _, done, _, _ = env.step(policy(rng))
        assert box.contains(obs), (obs, box)
        reached = np.maximum(reached, np.abs(obs))
    if trajectories == "fixed" and not overrides:
        # The paper state reaches the corners: |x|, |y| = 1 - 1e-12 (the first command's delay), t = 1.
        assert reached[:4] == pytest.approx([1, 1, 0, 1], abs=1e-6)


def test_action_space_is_the_121_velocity_products_in_order():
    sc = load_scenario("paper")
    table = action_table(sc)
    assert table.shape == (121, 3)
    assert WaypointEnv(sc).action_space.n == 121
    assert table[0].tolist() == [-5000, -5000, 0] and table[-1].tolist() == [5000, 5000, 0]
    # itertools.product order: index = 11 * ix + iy, with ix = 8 for 3000 and iy = 7 for 2000.
    assert index_of(sc, (3000, 2000, 0)) == 8 * 11 + 7


def test_reward_is_minus_distance_to_waypoint_eq11_by_hand():
    sc = load_scenario("paper", PERFECT)
    env = WaypointEnv(sc, "deeppro")
    env.reset(seed=0)
    # TTI 1: fly (-5000, 0, 0) for T against a target step of (3, 2, 0) m: error (-8, -2, 0), reward -sqrt(68).
    _, r, *_ = env.step(index_of(sc, (-5000, 0, 0)))
    assert r == pytest.approx(-math.sqrt(68), abs=1e-6)
    # TTI 2: the target's own velocity keeps the error: p_2 - g_2 = (-8, -2, 0).
    _, r, *_ = env.step(index_of(sc, (3000, 2000, 0)))
    assert r == pytest.approx(-math.sqrt(68), abs=1e-6)
    # TTI 3: (5000, 4000, 0) closes it by (2, 2, 0): error (-6, 0, 0).
    _, r, *_ = env.step(index_of(sc, (5000, 4000, 0)))
    assert r == pytest.approx(-6.0, abs=1e-6)


def test_dead_channel_leaves_the_uav_at_p0_so_reward_is_minus_i_sqrt13():
    sc = load_scenario("paper", DEAD)
    env = WaypointEnv(sc, "deeppro")
    env.reset(seed=3)
    for i in range(1, 6):
        _, r, term, trunc, _ = env.step(index_of(sc, (3000, 2000, 0)))
        assert r == pytest.approx(-i * math.sqrt(13), rel=1e-12)
        assert not term and not trunc


def test_episode_is_n_tti_steps_and_matches_run_episode_with_the_same_seed():
    # Independent route to the same number: the planned sequence through run_episode on the draw stream the env
    # takes from its np_random (default_rng(seed), as Gymnasium seeds it).
    sc = load_scenario("paper")
    env = WaypointEnv(sc, "deeppro")
    env.reset(seed=42)
    planned = index_of(sc, (3000, 2000, 0))  # the line's (g_i - g_{i-1}) / T at every TTI
    steps, info = 0, {}
    while True:
        _, _, term, _, info = env.step(planned)
        steps += 1
        if term:
            break
    assert steps == sc.timing.n_tti == 99
    stream = int(np.random.default_rng(42).integers(0, 2**64, dtype=np.uint64))
    ref = run_episode(sc, sc.scheme("deeppro"), stream, PlannedGenerator(build_trajectory(sc)))
    assert info["mse"] == pytest.approx(ref.mse, rel=1e-12)
    assert info["transmissions"] == ref.transmissions
    with pytest.raises(RuntimeError):
        env.step(planned)


def test_same_seed_same_rewards_other_seed_other_rewards():
    sc = load_scenario("paper")

    def rewards(seed):
        env = WaypointEnv(sc, "gsrc")
        env.reset(seed=seed)
        return [env.step(a)[1] for a in range(0, 121, 7)]

    assert rewards(5) == rewards(5)
    assert rewards(5) != rewards(6)


def test_paper_state_and_relative_state_encode_by_hand():
    sc = load_scenario("paper")
    obs, _ = WaypointEnv(sc).reset(seed=0)
    assert obs.tolist() == [0.0, 0.0, 0.0, 0.0]  # at p_0, t = 0
    rel, _ = WaypointEnv(sc, observation="relative").reset(seed=0)
    # g_1 - p_0 = (3, 2, 0) m over v_max T = 5 m.
    assert rel == pytest.approx([0, 0, 0, 0, 0.6, 0.4, 0])
    spec = ObservationSpec.from_scenario(sc, "paper")
    assert spec.pos_scale == pytest.approx(5000 * 1e-3 * 99) and spec.t_scale == pytest.approx(0.099)
    # A UAV 49.5 m east of p_0 at t = 49.5 ms sits at 0.1 and 0.5.
    assert spec.encode(np.array([129.5, 80, 20]), 0.0495, np.zeros(3)) == pytest.approx([0.1, 0, 0, 0.5])


def test_random_trajectory_mode_draws_a_new_target_each_episode_from_np_random():
    sc = load_scenario("paper")
    env = WaypointEnv(sc, observation="relative", trajectories="random")
    env.reset(seed=1)
    first = env.target.waypoints.copy()
    env.reset()
    assert not np.array_equal(first, env.target.waypoints)
    env.reset(seed=1)
    assert np.array_equal(first, env.target.waypoints)
    assert np.array_equal(first[0], np.array(sc.trajectory.p0))
