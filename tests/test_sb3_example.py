"""examples/sb3_dqn.py: Stable-Baselines3's DQN trains on gym.make("gsrc_mav/Waypoint-v0") unchanged, and what it
learns flies closer to the target than the same network untrained."""

import pytest

from .conftest import load_example

pytest.importorskip("stable_baselines3")


def test_sb3_dqn_trains_on_the_registered_env_and_the_same_seed_gives_the_same_scores():
    example = load_example("sb3_dqn")
    out = example.train_and_evaluate(timesteps=1000, seed=0, eval_episodes=2)
    assert out["timesteps"] == 1000
    assert out["episodes"] == 1000 // 99           # N_TTI = 99 steps per episode, the 11th still running
    assert out["checker_warnings"] == []           # SB3's env checker
    assert out["eval_steps"] == [99, 99]
    assert all(m > 0 for m in out["eval_mse"])
    again = example.train_and_evaluate(timesteps=1000, seed=0, eval_episodes=2)
    assert again["eval_mse"] == out["eval_mse"] and again["untrained_eval_mse"] == out["untrained_eval_mse"]


def test_sb3_dqns_trained_policy_scores_below_its_untrained_one():
    # The same greedy episodes (channel seeds 10 000..10 002) flown by the network before learn() and after 10 000
    # steps (101 episodes, SB3's defaults but gamma). Measured here: seed 0 untrained 67 600-68 100 m^2, trained
    # 800-1 150; seed 1 4 500-5 200 and 800-1 020 (docs/deeppro.md: 20 000 steps, 2 460 m^2). A learner whose
    # updates did nothing would score its untrained network's MSE; half of it is a bound a working one clears
    # ~60x over on seed 0. (At 3 000-6 000 steps SB3's scores were still above the untrained ones on some seeds.)
    out = load_example("sb3_dqn").train_and_evaluate(timesteps=10_000, seed=0, eval_episodes=3)
    assert out["untrained_eval_mse_mean"] > 10_000
    assert out["eval_mse_mean"] < 0.5 * out["untrained_eval_mse_mean"]
