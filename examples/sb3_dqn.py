"""Stable-Baselines3's DQN trained on the paper's task exactly as registered: ``gym.make("gsrc_mav/Waypoint-v0")``.

The environment is DeepPro's (the paper state S_i = (x, y, z, t), 121 actions, Eq. 11's reward, the deeppro
scheme's proactive link and latest queue); nothing is wrapped or changed for SB3. The greedy policy is then scored
by the MSE of Eq. 9 that the environment reports at the end of each episode, as ``gsrc-mav simulate`` scores it.

    pip install -e '.[bench]'                            # stable-baselines3
    .venv/bin/python examples/sb3_dqn.py --timesteps 5000 [--seed 0] [--eval-episodes 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import warnings

import gymnasium as gym
import numpy as np

import gsrc_mav.rl.env
from gsrc_mav.model.metrics import ci95

gym.register_envs(gsrc_mav.rl.env)  # importing the module registered gsrc_mav/Waypoint-v0


def train_and_evaluate(timesteps: int, seed: int, eval_episodes: int) -> dict:
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_checker import check_env
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)  # one core: the same seed gives the same weights
    env = gym.make("gsrc_mav/Waypoint-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # SB3's own checker, independent of Gymnasium's
    # Alg. 2's gamma (paper: 0.1); every other setting is SB3's default.
    model = DQN("MlpPolicy", env, gamma=0.1, seed=seed, device="cpu", verbose=0)
    model.set_logger(Logger(None, []))  # SB3's default logger makes an empty folder in /tmp per run
    untrained, _ = evaluate(model, env, seed, eval_episodes)     # the same episodes, before any learning
    model.learn(total_timesteps=timesteps)
    mses, steps = evaluate(model, env, seed, eval_episodes)
    env.close()
    return {"timesteps": model.num_timesteps, "episodes": model._episode_num, "seed": seed,
            "checker_warnings": [str(w.message) for w in caught], "eval_steps": steps,
            "eval_mse": mses, "eval_mse_mean": float(np.mean(mses)), "eval_mse_ci95": ci95(mses),
            "untrained_eval_mse": untrained, "untrained_eval_mse_mean": float(np.mean(untrained))}


def evaluate(model, env, seed: int, episodes: int) -> tuple[list[float], list[int]]:
    """The greedy policy's MSE (Eq. 9) and steps in each of ``episodes`` episodes on channel seeds not seen in
    training (10 000 + seed + k)."""
    mses, steps = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=10_000 + seed + k)
        done, n, info = False, 0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done, n = terminated or truncated, n + 1
        mses.append(float(info["mse"]))
        steps.append(n)
    return mses, steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=5000, help="training steps (99 per episode)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=20, help="greedy episodes scored after training")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = ap.parse_args()
    if args.timesteps < 1 or args.eval_episodes < 1:
        ap.error("--timesteps and --eval-episodes must be >= 1")
    out = train_and_evaluate(args.timesteps, args.seed, args.eval_episodes)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"SB3 DQN on gsrc_mav/Waypoint-v0: {out['timesteps']} steps ({out['episodes']} episodes), greedy MSE "
              f"{out['eval_mse_mean']:.1f} ± {out['eval_mse_ci95']:.1f} m^2 over {args.eval_episodes} episodes "
              f"(untrained: {out['untrained_eval_mse_mean']:.1f} m^2)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
