"""The relative-plan state: S_i, g_i - p_{i-1} and TUCF's planned command g_i - g_{i-1}, each over v_max T, by hand;
its bounds hold for Gymnasium's checker; the batched policy picks what the single forward pass picks."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.config import DqnConfig, preset
from gsrc_mav.rl.dqn import init_networks
from gsrc_mav.rl.env import ObservationSpec, WaypointEnv, action_table, random_target
from gsrc_mav.rl.policy import DqnGenerator


def test_relative_plan_encodes_the_planned_command_by_hand():
    sc = load_scenario("paper")
    obs, _ = WaypointEnv(sc, observation="relative-plan").reset(seed=0)
    # At p_0 = g_0, t = 0: g_1 - p_0 = g_1 - g_0 = (3, 2, 0) m over v_max T = 5 m.
    assert obs == pytest.approx([0, 0, 0, 0, 0.6, 0.4, 0, 0.6, 0.4, 0])
    spec = ObservationSpec.from_scenario(sc, "relative-plan")
    got = spec.encode(np.array([81.0, 80, 20]), 0.001, np.array([86.0, 84, 20]), np.array([83.0, 82, 20]))
    assert got[4:] == pytest.approx([1.0, 0.8, 0, 0.6, 0.4, 0])
    assert preset("robust-long-relative-plan", 1000).observation == "relative-plan"
    assert preset("robust-long-relative-plan", 1000).episodes == 640


def test_relative_plan_env_passes_the_checker_on_random_trajectories():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(WaypointEnv(load_scenario("paper"), "gsrc", observation="relative-plan", trajectories="random"),
                  skip_render_check=True)


def test_batched_relative_plan_policy_picks_the_single_passes_action():
    sc = load_scenario("paper", ["trajectory.kind=random"])
    spec = ObservationSpec.from_scenario(sc, "relative-plan")
    cfg = DqnConfig(hidden=(16,), observation="relative-plan")
    q, _ = init_networks(spec.dim, len(action_table(sc)), cfg, np.random.default_rng(3))
    targets = np.stack([random_target(sc, np.random.default_rng(s)).waypoints for s in range(4)])
    rng = np.random.default_rng(0)
    for i in (1, 2, 50):
        p = targets[:, i - 1] + rng.normal(scale=2.0, size=(4, 3))
        gen = DqnGenerator(q, spec, action_table(sc), random_target(sc, np.random.default_rng(0)))
        batch = gen.commands(i, (i - 1) * 1e-3, p, targets)
        for r in range(4):
            row = DqnGenerator(q, spec, action_table(sc), random_target(sc, np.random.default_rng(r)))
            assert np.array_equal(batch[r], row.command(i, (i - 1) * 1e-3, p[r]))
