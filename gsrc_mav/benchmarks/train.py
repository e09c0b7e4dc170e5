"""DQN training speed: environment steps/s, and wall time to reach a target MSE on a trivially learnable case.

The case: a perfect channel (every command arrives after ~1e-15 s) and the constant-velocity ``line`` target with
V^X = {0, 3000}, V^Y = {0, 2000}, so A = (3000, 2000, 0) is optimal in every state and a learned policy reaches
MSE 0. Our DQN (gsrc_mav.rl.dqn) and, where it is installed (``pip install -e .[bench]``), Stable-Baselines3's DQN
train on the same :class:`~gsrc_mav.rl.env.WaypointEnv` with the same hyper-parameters and seeds, one after the other
in this process; the greedy policy is scored every ``--eval-every`` episodes once learning has started (an
untrained network picks some constant action, right by chance one time in four here), and that scoring is not
counted in the training time. SB3 differs where its DQN is fixed: Huber loss instead of the squared TD error of
Eq. 12, and gradient-norm clipping at 10.

There is no vectorised twin of the environment: the episode is event-driven (a repetition stops at the first
decoded copy's ACK, VA-QOM re-ranks at every arrival), and an array version would write the model a second time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ..cli.commands.common import nonneg_float, positive_int, print_json

# Always decodes after ~1e-15 s: mean SNR ~ 1e29 against gamma_th, B = 1e15 Hz (as tests/conftest.py's PERFECT).
PERFECT_CHANNEL = ["channel.power_dbm=100", "channel.noise_dbm=-200", "channel.bandwidth_hz=1e15"]
CASE = PERFECT_CHANNEL + ["actions.vx=[0,3000]", "actions.vy=[0,2000]"]


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=positive_int, default=80, help="training budget per run (the epsilon "
                   "schedule spans it)")
    p.add_argument("--target-mse", type=nonneg_float, default=1.0, help="greedy MSE (m^2) that counts as learned")
    p.add_argument("--eval-every", type=positive_int, default=2, help="episodes between greedy scorings")
    p.add_argument("--seeds", type=positive_int, default=5, help="training runs per trainer (seeds 0..N-1)")
    p.add_argument("--throughput-episodes", type=positive_int, default=10,
                   help="episodes of a fixed-length training (no early stop) for the training steps/s")
    p.add_argument("--env-episodes", type=positive_int, default=100,
                   help="episodes of random actions for the env steps/s (paper scenario)")
    p.add_argument("--json", action="store_true")


def config(episodes: int):
    from ..rl.dqn import DqnConfig

    # Sizes for a case learned in seconds (ours): one small layer, a short exploration phase.
    return DqnConfig(episodes=episodes, hidden=(32,), learning_starts=200, exploration_fraction=0.2,
                     learning_rate=1e-3, target_every=1, batch_size=32)


def env_steps_per_s(sc, episodes: int) -> float:
    """Scalar env, uniformly random actions: the simulator's cost per TTI as the DQN sees it."""
    from ..rl.env import WaypointEnv

    env = WaypointEnv(sc, "deeppro")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps = 0
    t0 = time.perf_counter()
    for e in range(episodes):
        done = False
        while not done:
            _, _, done, _, _ = env.step(int(rng.integers(env.action_space.n)))
            steps += 1
        env.reset(seed=e + 1)
    return steps / (time.perf_counter() - t0)


def greedy_mse(sc, act, observation: str = "paper") -> float:
    """One greedy episode (the perfect channel makes it deterministic) with ``act(obs) -> action``."""
    from ..rl.env import WaypointEnv

    env = WaypointEnv(sc, "deeppro", observation)
    obs, _ = env.reset(seed=0)
    while True:
        obs, _, done, _, info = env.step(act(obs))
        if done:
            return float(info["mse"])


class Clock:
    """Training wall time with the greedy scorings taken out."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.excluded = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0 - self.excluded


def run_ours(sc, cfg, seed: int, target: float, every: int) -> dict:
    import torch

    from ..rl.dqn import train

    clock = Clock()
    reached: dict = {}

    def stop(log, q_network) -> bool:
        if log.episode % every or log.episode * sc.timing.n_tti <= cfg.learning_starts:
            return False
        t = time.perf_counter()
        with torch.no_grad():
            mse = greedy_mse(sc, lambda o: int(q_network(torch.from_numpy(o)).argmax()), cfg.observation)
        clock.excluded += time.perf_counter() - t
        if mse <= target:
            reached.update(episode=log.episode, seconds=clock.elapsed(), mse=mse)
            return True
        return False

    result = train(sc, "deeppro", cfg, seed, stop=stop)
    return {"steps": result.steps, "train_seconds": clock.elapsed(), "steps_per_s": result.steps / clock.elapsed(),
            "reached": reached or None}


def sb3_available() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def run_sb3(sc, cfg, seed: int, target: float, every: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    from ..rl.env import WaypointEnv

    torch.set_num_threads(1)
    env = gym.wrappers.TransformReward(WaypointEnv(sc, "deeppro", cfg.observation, cfg.trajectories),
                                       lambda r: r * cfg.reward_scale)
    n_tti = sc.timing.n_tti
    model = DQN("MlpPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.memory_size,
                learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=1.0, gamma=cfg.gamma,
                train_freq=cfg.train_frequency, gradient_steps=1, target_update_interval=cfg.target_every * n_tti,
                exploration_fraction=cfg.exploration_fraction, exploration_initial_eps=cfg.epsilon_start,
                exploration_final_eps=cfg.epsilon_end, seed=seed, device="cpu", verbose=0,
                policy_kwargs=dict(net_arch=list(cfg.hidden), optimizer_class=torch.optim.RMSprop))
    clock = Clock()
    reached: dict = {}

    class Stop(BaseCallback):
        episodes = 0

        def _on_step(self) -> bool:
            if not self.locals["dones"][0]:
                return True
            self.episodes += 1
            if self.episodes % every or self.episodes * n_tti <= cfg.learning_starts:
                return True
            t = time.perf_counter()
            mse = greedy_mse(sc, lambda o: int(model.predict(o, deterministic=True)[0]), cfg.observation)
            clock.excluded += time.perf_counter() - t
            if mse <= target:
                reached.update(episode=self.episodes, seconds=clock.elapsed(), mse=mse)
                return False
            return True

    clock.t0 = time.perf_counter()
    model.learn(total_timesteps=cfg.episodes * n_tti, callback=Stop())
    steps = model.num_timesteps
    return {"steps": steps, "train_seconds": clock.elapsed(), "steps_per_s": steps / clock.elapsed(),
            "reached": reached or None}


def summarise(runs: list[dict], throughput: dict) -> dict:
    hit = [r["reached"]["seconds"] for r in runs if r["reached"]]
    return {"runs": runs, "steps_per_s": throughput["steps_per_s"],
            "reached": f"{len(hit)}/{len(runs)}",
            "median_seconds_to_target": float(np.median(hit)) if len(hit) == len(runs) else None,
            "median_episodes_to_target": float(np.median([r["reached"]["episode"] for r in runs]))
            if len(hit) == len(runs) else None}


def run(args: argparse.Namespace) -> int:
    from ..model.scenario import load_scenario

    paper, case = load_scenario("paper"), load_scenario("paper", CASE)
    cfg = config(args.episodes)
    out: dict = {"env_steps_per_s": {"scalar": env_steps_per_s(paper, args.env_episodes), "vectorised": None},
                 "case": CASE, "target_mse": args.target_mse, "hyperparameters": cfg.to_dict()}
    trainers = {"gsrc_mav": run_ours}
    if sb3_available():
        trainers["sb3"] = run_sb3
    # Warm up first: torch's first optimiser step imports much of torch (seconds), which no trainer should pay.
    for fn in trainers.values():
        fn(case, config(3), 0, -1.0, 10**9)
    # Training steps/s over a fixed length (learning from step learning_starts on), no scoring, no early stop;
    # the trainers alternate and each keeps its best of three, so a burst of load on the shared machine does not
    # decide the ratio.
    rates: dict[str, list[dict]] = {name: [] for name in trainers}
    for _ in range(3):
        for name, fn in trainers.items():
            rates[name].append(fn(case, config(args.throughput_episodes), 0, -1.0, 10**9))
    for name, fn in trainers.items():
        best = max(rates[name], key=lambda r: r["steps_per_s"])
        out[name] = summarise([fn(case, cfg, s, args.target_mse, args.eval_every) for s in range(args.seeds)], best)
    if "sb3" not in out:
        out["sb3"] = "not installed (pip install -e .[bench])"
    else:
        ours, sb3 = out["gsrc_mav"], out["sb3"]
        out["ratio"] = {"steps_per_s": ours["steps_per_s"] / sb3["steps_per_s"],
                        "time_to_target": (sb3["median_seconds_to_target"] / ours["median_seconds_to_target"]
                                           if ours["median_seconds_to_target"] and sb3["median_seconds_to_target"]
                                           else None)}
    if args.json:
        print_json(out)
        return 0
    from rich.console import Console

    c = Console()
    c.print(f"env steps/s (paper scenario, random actions, scalar env): {out['env_steps_per_s']['scalar']:.0f}; "
            "vectorised twin: none (see the module's docstring)")
    c.print(f"trivially learnable case (perfect channel, line, 4 actions), target greedy MSE <= {args.target_mse} "
            f"m^2, {args.seeds} seeds, <= {args.episodes} episodes each:")
    for name in trainers:
        s = out[name]
        t = f"{s['median_seconds_to_target']:.2f} s" if s["median_seconds_to_target"] is not None else "-"
        e = f"{s['median_episodes_to_target']:.0f}" if s["median_episodes_to_target"] is not None else "-"
        c.print(f"  {name:9s} training steps/s ({args.throughput_episodes} episodes) {s['steps_per_s']:5.0f}   "
                f"reached {s['reached']}   median time {t}   median episodes {e}")
    if "ratio" in out:
        r = out["ratio"]
        tt = f"{r['time_to_target']:.2f}x" if r["time_to_target"] else "- (a trainer missed the target)"
        c.print(f"  ratio gsrc_mav / sb3: steps/s {r['steps_per_s']:.2f}x; time to target (sb3 / ours) {tt}")
    else:
        c.print(f"  sb3: {out['sb3']}", markup=False)  # keep ".[bench]" from being read as markup
    return 0
