"""The vectorised DeepPro environment: gym.make_vec builds it, it equals SyncVectorEnv of scalar envs on the same
seeds (observations, rewards, ends, infos, both autoreset modes, both engines), Eq. 11 by hand, and bad input is a
clear error."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.env import WaypointEnv, action_table
from gsrc_mav.rl.vector_env import EventBatch, WaypointVectorEnv

from .conftest import DEAD, PERFECT


def index_of(sc, v):
    return int(np.flatnonzero((action_table(sc) == np.asarray(v, float)).all(axis=1))[0])


def test_make_vec_builds_the_batched_env_through_the_vector_entry_point_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        envs = gym.make_vec("gsrc_mav/Waypoint-v0", num_envs=4, sc=load_scenario("paper"))
    assert isinstance(envs, WaypointVectorEnv) and envs.num_envs == 4
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert envs.action_space == gym.spaces.MultiDiscrete([121] * 4)
    assert envs.single_observation_space == WaypointEnv(load_scenario("paper")).observation_space
    assert envs.observation_space.shape == (4, 4)
    obs, info = envs.reset(seed=0)
    assert obs in envs.observation_space and info == {}
    envs.close()


def play(envs, seed, steps, actions_seed=0):
    """Every return of reset and of ``steps`` random-action steps."""
    out = [envs.reset(seed=seed)]
    rng = np.random.default_rng(actions_seed)
    for _ in range(steps):
        out.append(envs.step(rng.integers(0, 121, size=envs.num_envs)))
    return out


@pytest.mark.parametrize("scheme, observation, trajectories, engine", [
    ("deeppro", "paper", "fixed", "array"),
    ("gsrc", "paper", "fixed", "array"),
    ("gsrc", "relative", "random", "array"),
    ("gsrc", "relative-plan", "random", "array"),
    ("gsrc", "relative-queue", "random", "array"),
    ("gsrc", "relative-queue", "fixed", "event"),
    ("gsrc", "relative-last", "random", "array"),
    ("deeppro", "relative-last", "fixed", "event"),
    ("deeppro", "relative", "random", "event"),
])
def test_vector_env_equals_sync_vector_env_of_scalar_envs_on_the_same_seeds(scheme, observation, trajectories,
                                                                           engine):
    # Sub-env j of both is a scalar env seeded with 7 + j; 2 episodes and a bit cross two autoresets, so the second
    # episode's target and draw stream come from each row's own np_random in the scalar env's order.
    sc = load_scenario("paper")
    n = 3
    ours = WaypointVectorEnv(n, sc, scheme, observation, trajectories, engine=engine)
    sync = SyncVectorEnv([lambda: WaypointEnv(sc, scheme, observation, trajectories) for _ in range(n)])
    a, b = play(ours, 7, 2 * 100 + 5), play(sync, 7, 2 * 100 + 5)
    ends = [k for k, r in enumerate(a[1:], 1) if r[2].any()]
    assert ends == [99, 199]                                  # N_TTI steps, then the reset step (NEXT_STEP)
    assert a[100][1].tolist() == [0.0] * n and not a[100][2].any()
    for k, (x, y) in enumerate(zip(a, b)):
        # Positions are the event engine's to the bit, so observations and rewards are identical; the array
        # engine's MSE sums Eq. 9 in another order (relative 1e-12).
        if len(x) == 5 and "mse" in x[4]:
            assert np.allclose(x[4]["mse"], y[4]["mse"], rtol=1e-12, atol=0)
            x[4]["mse"] = y[4]["mse"]
        assert data_equivalence(x, y, exact=True), k


def test_same_step_autoreset_matches_sync_vector_env_with_final_obs_and_final_info():
    sc = load_scenario("paper")
    ours = WaypointVectorEnv(2, sc, "deeppro", autoreset_mode="SameStep")
    sync = SyncVectorEnv([lambda: WaypointEnv(sc) for _ in range(2)], autoreset_mode=AutoresetMode.SAME_STEP)
    a, b = play(ours, 3, 120), play(sync, 3, 120)
    last = a[99]
    assert last[2].all() and set(last[4]) == {"final_obs", "_final_obs", "final_info", "_final_info"}
    assert last[0].tolist() == [[0.0] * 4] * 2                # already the next episode's S_1 at p_0, t = 0
    for x, y in zip(a, b):
        if len(x) == 5 and "final_info" in x[4]:
            assert np.allclose(x[4]["final_info"]["mse"], y[4]["final_info"]["mse"], rtol=1e-12, atol=0)
            x[4]["final_info"]["mse"] = y[4]["final_info"]["mse"]   # Eq. 9's sum order, as above
        assert data_equivalence(x, y, exact=True)


def test_dead_channel_rewards_are_minus_i_sqrt13_in_every_row():
    # Nothing decodes, so every UAV hovers at p_0 while the line moves (3, 2, 0) m per TTI: R_i = -i sqrt(13).
    sc = load_scenario("paper", DEAD)
    envs = WaypointVectorEnv(3, sc)
    envs.reset(seed=1)
    for i in range(1, 6):
        _, r, term, trunc, _ = envs.step(np.full(3, index_of(sc, (3000, 2000, 0))))
        assert r == pytest.approx([-i * math.sqrt(13)] * 3, rel=1e-12)
        assert not term.any() and not trunc.any()


def test_perfect_channel_planned_actions_track_the_line_and_other_rows_keep_their_own_error():
    # Row 0 flies the line's own velocity (error ~1e-12 m from the 1e-15 s delay); row 1 flies (-5000, 0, 0) at
    # TTI 1, then the line's velocity: error (-8, -2, 0) m for good, R = -sqrt(68), as the scalar env's test has it.
    sc = load_scenario("paper", PERFECT)
    envs = WaypointVectorEnv(2, sc)
    envs.reset(seed=0)
    planned, back = index_of(sc, (3000, 2000, 0)), index_of(sc, (-5000, 0, 0))
    _, r, *_ = envs.step(np.array([planned, back]))
    assert r == pytest.approx([0.0, -math.sqrt(68)], abs=1e-6)
    for _ in range(98):
        _, r, term, _, info = envs.step(np.array([planned, planned]))
    assert term.all() and r == pytest.approx([0.0, -math.sqrt(68)], abs=1e-6)
    # The first copy of every command is ACKed long before T_rep: one transmission each.
    assert info["mse"][0] == pytest.approx(0.0, abs=1e-6) and info["transmissions"].tolist() == [99, 99]


def test_reset_seeds_rows_like_sync_vector_env_and_an_unseeded_reset_continues():
    sc = load_scenario("paper")
    envs = WaypointVectorEnv(2, sc)
    first = play(envs, 5, 10)
    again = play(envs, 5, 10)
    other = play(envs, 6, 10)
    assert data_equivalence(first, again, exact=True) and not data_equivalence(first, other, exact=True)
    # An explicit list of seeds: row j seeded with seeds[j] (here the same as seed=5).
    assert data_equivalence(play(envs, [5, 6], 10), first, exact=True)
    envs.reset(seed=5)
    r1 = [envs.step(np.zeros(2, np.int64))[1] for _ in range(5)]
    envs.reset()  # no seed: each row draws its next episode from its own generator
    r2 = [envs.step(np.zeros(2, np.int64))[1] for _ in range(5)]
    assert not np.array_equal(r1, r2)


def test_event_batch_equals_the_array_engine_row_by_row():
    sc = load_scenario("paper")
    a = WaypointVectorEnv(4, sc, "gsrc", engine="array")
    e = WaypointVectorEnv(4, sc, "gsrc", engine="event")
    assert a.batch_type is not EventBatch and e.batch_type is EventBatch
    x, y = play(a, 11, 99), play(e, 11, 99)
    assert np.allclose(x[-1][4]["mse"], y[-1][4]["mse"], rtol=1e-12, atol=0)
    assert [r[1].tolist() for r in x[1:]] == [r[1].tolist() for r in y[1:]]


def test_bad_arguments_and_actions_are_clear_errors():
    sc = load_scenario("paper")
    with pytest.raises(ValueError, match="num_envs"):
        WaypointVectorEnv(0, sc)
    with pytest.raises(ValueError, match="unknown engine"):
        WaypointVectorEnv(2, sc, engine="gpu")
    with pytest.raises(ValueError, match="autoreset_mode"):
        WaypointVectorEnv(2, sc, autoreset_mode=AutoresetMode.DISABLED)
    envs = WaypointVectorEnv(2, sc)
    with pytest.raises(RuntimeError, match="before reset"):
        envs.step(np.zeros(2, np.int64))
    envs.reset(seed=0)
    for bad in (np.zeros(3, np.int64), np.array([0, 121]), np.array([-1, 0]), np.array([0.5, 1.0])):
        with pytest.raises(ValueError, match="actions must be 2 integers"):
            envs.step(bad)
    with pytest.raises(ValueError, match="3 seeds for 2 envs"):
        envs.reset(seed=[1, 2, 3])
