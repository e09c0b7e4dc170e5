"""DQN training speed on the paper scenario: wall time to a greedy-MSE target, ours one episode at a time (as the
shipped checkpoints were trained), ours vectorised, ours robust (the default preset, robust-long-relative: it learns
on the relative state, the others on the paper's, and each is scored on its own), robust with ``--stack`` seeds
trained in one program (as reproduce trains a point's seeds; ``stacked-eager`` the same with FusedStep's eager
arithmetic instead of the compiled one), and Stable-Baselines3's DQN, side by side in one run.

The task is the scenario's (default: ``paper``, ``line``, DeepPro) with Alg. 2's hyper-parameters as the shipped
checkpoints record them (:class:`~gsrc_mav.rl.config.DqnConfig` defaults, ``--episodes`` of budget). The vectorised
trainer adds :data:`~gsrc_mav.rl.config.VECTORISED` (num_envs episodes side by side, fewer and larger gradient steps
per transition); the robust trainer is :func:`~gsrc_mav.rl.config.preset` of the default preset for the same
budget (its
model selection's validation scorings are part of its training time); ``stacked`` is the robust trainer of seeds
1..``--stack`` at once (:func:`~gsrc_mav.rl.train.train_stacked`), each seed's time to the target being the program's
time until that seed met it over the number of seeds (its share), and it stops when every seed has; SB3's DQN (``pip
install -e .[bench]``) trains on the scalar :class:`~gsrc_mav.rl.env.WaypointEnv` with our hyper-parameters, and
differs where its DQN is fixed: Huber loss instead of the squared TD error of Eq. 12, gradient-norm clipping at 10.
Every trainer's greedy policy is scored on the array engine over ``--eval-runs`` runs of fixed channel draws (the
same for every scoring, so the trainers are compared on common draws) at least every ``--eval-every`` training
episodes; the scorings are not counted in the training time. The trainers take turns seed by seed, so a burst of
load on a shared machine falls on all.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from ..cli.commands.common import (
    add_scenario_args,
    nonneg_float,
    positive_int,
    print_json,
    scenario_from_args,
    stderr_console,
)

TRAINERS = ("scalar", "vectorised", "robust", "stacked", "stacked-eager", "sb3")
FAST = ("stacked", "robust", "vectorised")   # the trainers whose speed-ups over the others are printed
RATIO_KEY = {"vectorised": "ratio", "robust": "ratio_robust", "stacked": "ratio_stacked"}
# stacked-eager: the stacked trainer on FusedStep's eager arithmetic, beside stacked on GSRC_MAV_STEP's backend
STEP_BACKEND = {"stacked-eager": "eager"}


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    p.add_argument("--scheme", default="deeppro", help="a dqn scheme (deeppro, gsrc)")
    p.add_argument("--target-mse", type=nonneg_float, default=110.0,
                   help="greedy MSE (m^2) that counts as learned (the shipped deeppro-line scores 96 +- 14)")
    p.add_argument("--episodes", type=positive_int, default=1000,
                   help="training budget per trainer (the epsilon schedule spans it; the shipped policies: 1000)")
    p.add_argument("--eval-runs", type=positive_int, default=200, help="runs of each greedy scoring")
    p.add_argument("--eval-every", type=positive_int, default=20, help="training episodes between greedy scorings")
    p.add_argument("--seeds", type=positive_int, default=1, help="training runs per trainer (seeds 1..N)")
    p.add_argument("--trainers", default=",".join(TRAINERS), help=f"comma list of {', '.join(TRAINERS)}")
    p.add_argument("--stack", type=positive_int, default=5,
                   help="seeds the stacked trainer trains in one program (seeds 1..N; reproduce: a point's seeds)")
    p.add_argument("--env-episodes", type=positive_int, default=64,
                   help="episodes of random actions for the env steps/s, scalar and vectorised")
    p.add_argument("--num-envs", type=positive_int, default=None,
                   help="the vectorised trainer's num_envs (default: VECTORISED's); gradient steps per TTI scale "
                        "with it, keeping the ratio to transitions")
    p.add_argument("--json", action="store_true")


class Clock:
    """Training wall time with the greedy scorings taken out."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.excluded = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0 - self.excluded


class Scorer:
    """Greedy MSE of a Q-network on the array engine, on the same ``runs`` draw streams every time (the trainer's
    own :class:`~gsrc_mav.rl.selection.GreedyScorer`, for the state ``observation`` its trainer learns on)."""

    def __init__(self, sc, scheme_name: str, runs: int, observation: str = "paper", seed: int = 10_001):
        from ..model.draws import stream_keys
        from ..rl.env import ObservationSpec
        from ..rl.selection import GreedyScorer

        self.scorer = GreedyScorer(sc, scheme_name, stream_keys(seed, runs),
                                   ObservationSpec.from_scenario(sc, observation))

    def __call__(self, q_network) -> float:
        return self.scorer(q_network)


def trial(clock: Clock, scorer: Scorer, target: float, every: int):
    """``score(episode, q_network) -> bool`` (True: reached) recording the first time the target is met."""
    reached: dict = {}
    last = [0]

    def score(episode: int, q_network) -> bool:
        if episode - last[0] < every:
            return False
        last[0] = episode
        t = time.perf_counter()
        mse = scorer(q_network)
        clock.excluded += time.perf_counter() - t
        if mse <= target:
            reached.update(episode=episode, seconds=clock.elapsed(), mse=mse)
            return True
        return False

    return score, reached


def run_ours(sc, scheme: str, cfg, seed: int, scorer: Scorer, target: float, every: int) -> dict:
    from ..rl.train import train_policy

    clock = Clock()
    score, reached = trial(clock, scorer, target, every)
    result = train_policy(sc, scheme, cfg, seed, stop=lambda log, q: score(log.episode, q))
    seconds = clock.elapsed()
    return {"episodes": len(result.history), "steps": result.steps, "train_seconds": seconds,
            "steps_per_s": result.steps / seconds, "reached": reached or None, "step_backends": result.step_backends}


def run_stacked(sc, scheme: str, cfg, seeds: int, scorer: Scorer, target: float, every: int,
                backend: str | None = None) -> list[dict]:
    """The robust trainer of seeds 1..``seeds`` in one program; one entry per seed, as :func:`run_ours` gives.
    ``backend``: its steps' (None: GSRC_MAV_STEP's, compiled where torch.compile works)."""
    from ..rl.train import train_stacked

    clock = Clock()
    reached: list[dict] = [{} for _ in range(seeds)]
    last = [0]

    def score(logs, networks) -> bool:
        if logs[0].episode - last[0] < every:
            return False
        last[0] = logs[0].episode
        for k, (log, q) in enumerate(zip(logs, networks)):
            if reached[k]:
                continue
            t = time.perf_counter()
            mse = scorer(q)
            clock.excluded += time.perf_counter() - t
            if mse <= target:
                reached[k].update(episode=log.episode, seconds=clock.elapsed() / seeds, mse=mse)
        return all(reached)

    results = train_stacked(sc, scheme, cfg, tuple(range(1, seeds + 1)), stop=score, backend=backend)
    seconds = clock.elapsed() / seeds
    return [{"episodes": len(r.history), "steps": r.steps, "train_seconds": seconds,
             "steps_per_s": r.steps / seconds, "reached": reached[k] or None, "step_backends": r.step_backends}
            for k, r in enumerate(results)]


def sb3_available() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def run_sb3(sc, scheme: str, cfg, seed: int, scorer: Scorer, target: float, every: int) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger

    from ..rl.env import WaypointEnv

    torch.set_num_threads(1)
    env = gym.wrappers.TransformReward(WaypointEnv(sc, scheme, cfg.observation, cfg.trajectories),
                                       lambda r: r * cfg.reward_scale)
    n_tti = sc.timing.n_tti
    model = DQN("MlpPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.memory_size,
                learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=1.0, gamma=cfg.gamma,
                train_freq=cfg.train_frequency, gradient_steps=cfg.gradient_steps,
                target_update_interval=cfg.target_every * n_tti, exploration_fraction=cfg.exploration_fraction,
                exploration_initial_eps=cfg.epsilon_start, exploration_final_eps=cfg.epsilon_end, seed=seed,
                device="cpu", verbose=0,
                policy_kwargs=dict(net_arch=list(cfg.hidden), optimizer_class=torch.optim.RMSprop))
    clock = Clock()
    score, reached = trial(clock, scorer, target, every)

    class Greedy(torch.nn.Module):
        """SB3's Q-network as the scorer's DqnGenerator calls it (it also passes single observations)."""

        def forward(self, x):
            return model.q_net(x[None])[0] if x.ndim == 1 else model.q_net(x)

    greedy = Greedy()

    class Stop(BaseCallback):
        episodes = 0

        def _on_step(self) -> bool:
            if not self.locals["dones"][0]:
                return True
            self.episodes += 1
            return not score(self.episodes, greedy)

    stop = Stop()
    clock.t0 = time.perf_counter()
    model.set_logger(Logger(None, []))  # SB3's default logger makes an empty folder in /tmp per run
    model.learn(total_timesteps=cfg.episodes * n_tti, callback=stop)
    seconds = clock.elapsed()
    return {"episodes": stop.episodes, "steps": model.num_timesteps, "train_seconds": seconds,
            "steps_per_s": model.num_timesteps / seconds, "reached": reached or None}


def env_steps_per_s(sc, scheme: str, episodes: int, num_envs: int) -> dict:
    """Uniformly random actions: the env's cost per transition as a trainer sees it, scalar and vectorised."""
    from ..rl.env import WaypointEnv
    from ..rl.vector_env import WaypointVectorEnv

    rng = np.random.default_rng(0)
    env = WaypointEnv(sc, scheme)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(episodes):
        done = False
        while not done:
            done = env.step(int(rng.integers(env.action_space.n)))[2]
        env.reset()
    scalar = episodes * sc.timing.n_tti / (time.perf_counter() - t0)
    envs = WaypointVectorEnv(num_envs, sc, scheme)
    envs.reset(seed=0)
    rounds = max(1, episodes // num_envs)
    t0 = time.perf_counter()
    for _ in range(rounds * (sc.timing.n_tti + 1)):  # + the autoreset step of each round
        envs.step(rng.integers(len(envs.actions), size=num_envs))
    vectorised = rounds * num_envs * sc.timing.n_tti / (time.perf_counter() - t0)
    return {"scalar": scalar, "vectorised": vectorised, "num_envs": num_envs, "ratio": vectorised / scalar}


def summarise(runs: list[dict]) -> dict:
    hit = [r["reached"] for r in runs if r["reached"]]
    every = len(hit) == len(runs)
    return {"runs": runs, "reached": f"{len(hit)}/{len(runs)}",
            "steps_per_s": float(np.median([r["steps_per_s"] for r in runs])),
            "median_seconds_to_target": float(np.median([h["seconds"] for h in hit])) if every else None,
            "median_episodes_to_target": float(np.median([h["episode"] for h in hit])) if every else None}


def run(args: argparse.Namespace) -> int:
    from ..cli.main import CliError
    from ..rl.config import DEFAULT_PRESET, DqnConfig, preset, vectorised

    sc = scenario_from_args(args)
    if sc.scheme(args.scheme).generator != "dqn":
        raise CliError(f"--scheme {args.scheme} is not a dqn scheme")
    names = [n.strip() for n in args.trainers.split(",") if n.strip()]
    unknown = sorted(set(names) - set(TRAINERS))
    if unknown or not names:
        raise CliError(f"--trainers: unknown {', '.join(unknown) or '(none)'}; known: {', '.join(TRAINERS)}")
    scalar_cfg = DqnConfig(episodes=args.episodes)
    configs = {"scalar": scalar_cfg, "vectorised": vectorised(args.episodes, args.num_envs),
               "robust": preset(DEFAULT_PRESET, args.episodes), "stacked": preset(DEFAULT_PRESET, args.episodes),
               "stacked-eager": preset(DEFAULT_PRESET, args.episodes), "sb3": scalar_cfg}
    fns = {"scalar": run_ours, "vectorised": run_ours, "robust": run_ours, "sb3": run_sb3}
    out: dict = {"scenario": sc.name, "scheme": args.scheme, "target_mse": args.target_mse,
                 "eval_runs": args.eval_runs, "episodes_budget": args.episodes,
                 "hyperparameters": {n: configs[n].to_dict() for n in names}}
    if "sb3" in names and not sb3_available():
        names.remove("sb3")
        out["sb3"] = "not installed (pip install -e .[bench])"
    # One scorer per state: the same draws, each trainer's networks seeing the state they were trained on.
    by_state = {o: Scorer(sc, args.scheme, args.eval_runs, o) for o in {configs[n].observation for n in names}}
    scorer = {n: by_state[configs[n].observation] for n in names}
    out["env_steps_per_s"] = env_steps_per_s(sc, args.scheme, args.env_episodes, configs["vectorised"].num_envs)
    # Warm up first: torch's first optimiser step imports much of torch (seconds), which no trainer should pay.
    per_seed = [n for n in names if not n.startswith("stacked")]
    for n in names:
        # (the compiled step's kernels too: compiled once per process, loaded from torch's cache after)
        warm = dataclasses.replace(configs[n], episodes=configs[n].num_envs, learning_starts=50)
        if n.startswith("stacked"):
            run_stacked(sc, args.scheme, warm, args.stack, scorer[n], -1.0, 10**9, STEP_BACKEND.get(n))
        else:
            fns[n](sc, args.scheme, warm, 0, scorer[n], -1.0, 10**9)
    runs: dict[str, list[dict]] = {n: [] for n in names}
    log = stderr_console()

    def logged(n: str, seed: int, r: dict) -> None:
        got = (f"reached {r['reached']['mse']:.1f} m^2 at episode {r['reached']['episode']} after "
               f"{r['reached']['seconds']:.1f} s" if r["reached"] else "missed the target")
        log.print(f"{n} seed {seed}: {got}; {r['episodes']} episodes in {r['train_seconds']:.1f} s", markup=False)

    for seed in range(1, args.seeds + 1):
        for n in per_seed:
            runs[n].append(fns[n](sc, args.scheme, configs[n], seed, scorer[n], args.target_mse, args.eval_every))
            logged(n, seed, runs[n][-1])
    for n in (n for n in names if n.startswith("stacked")):
        runs[n] = run_stacked(sc, args.scheme, configs[n], args.stack, scorer[n], args.target_mse, args.eval_every,
                              STEP_BACKEND.get(n))
        for seed, r in enumerate(runs[n], 1):
            logged(n, seed, r)
    for n in names:
        out[n] = summarise(runs[n])
    # ratio[other] (vectorised) and ratio_robust[other]: how much faster each is than ``other`` (training
    # steps/s; median time to the target).
    for f in FAST:
        if isinstance(out.get(f), dict):
            out[RATIO_KEY[f]] = {n: {"steps_per_s": out[f]["steps_per_s"] / out[n]["steps_per_s"],
                                     "time_to_target": time_ratio(out[n], out[f])}
                                 for n in names if n != f and isinstance(out.get(n), dict)}
    if args.json:
        print_json(out)
        return 0
    print_table(out, names, args)
    return 0


def time_ratio(slow: dict, fast: dict) -> float | None:
    """slow's median time to the target over fast's; None when either missed it in some seed."""
    a, b = slow["median_seconds_to_target"], fast["median_seconds_to_target"]
    return a / b if a is not None and b else None


def print_table(out: dict, names: list[str], args: argparse.Namespace) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    e = out["env_steps_per_s"]
    c.print(f"env steps/s ({args.scheme}, random actions): scalar {e['scalar']:.0f}, vectorised "
            f"({e['num_envs']} envs, array engine) {e['vectorised']:.0f}: {e['ratio']:.1f}x")
    t = Table(title=f"bench train: {out['scenario']} / {args.scheme}, greedy MSE <= {args.target_mse:g} m^2 over "
                    f"{args.eval_runs} runs, <= {args.episodes} episodes, {args.seeds} seed(s)"
                    + (f" (stacked: {args.stack} in one program)" if "stacked" in names else ""))
    fast = [f for f in FAST if RATIO_KEY[f] in out]
    for col in ("trainer", "reached", "median s to target", "median episodes", "training steps/s",
                *(f"{f} is faster by" for f in fast)):
        t.add_column(col, justify="left" if col == "trainer" else "right")
    for n in names:
        s = out[n]
        secs = f"{s['median_seconds_to_target']:.1f}" if s["median_seconds_to_target"] is not None else "-"
        eps = f"{s['median_episodes_to_target']:.0f}" if s["median_episodes_to_target"] is not None else "-"
        ratios = []
        for f in fast:
            r = out[RATIO_KEY[f]].get(n, {}).get("time_to_target")
            ratios.append(f"{r:.1f}x" if r else ("" if n == f else "-"))
        t.add_row(n, s["reached"], secs, eps, f"{s['steps_per_s']:.0f}", *ratios)
    c.print(t)
    if isinstance(out.get("sb3"), str):
        c.print(f"sb3: {out['sb3']}", markup=False)  # keep ".[bench]" from being read as markup
