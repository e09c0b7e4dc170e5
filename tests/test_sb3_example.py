"""examples/sb3_dqn.py: Stable-Baselines3's DQN trains on gym.make("gsrc_mav/Waypoint-v0") unchanged."""

import pytest

from .conftest import load_example

pytest.importorskip("stable_baselines3")


def test_sb3_dqn_trains_on_the_registered_env_and_the_same_seed_gives_the_same_scores():
    example = load_example("sb3_dqn")
    out = example.train_and_evaluate(timesteps=3000, seed=0, eval_episodes=3)
    assert out["timesteps"] == 3000
    assert out["episodes"] == 3000 // 99           # N_TTI = 99 steps per episode, the 31st still running
    assert out["checker_warnings"] == []           # SB3's env checker
    assert out["eval_steps"] == [99, 99, 99]
    assert all(m > 0 for m in out["eval_mse"])
    again = example.train_and_evaluate(timesteps=3000, seed=0, eval_episodes=3)
    assert again["eval_mse"] == out["eval_mse"]
