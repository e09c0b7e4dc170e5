"""Ablation of the DQN trainer's ingredients (docs/deeppro.md): each variant trained on every (point, scheme,
seed), its final policy (the kept one where the variant selects) scored on the evaluation draws that Section V uses
(1000 runs of master seed 0, array engine) beside TUCF's at the same point. Every run is appended as one JSON line
to ``--out`` (runs already there are skipped, so an interrupted ablation resumes); ``--table`` prints the table.
Core-seconds are the training process's CPU time (``time.process_time``), not wall time, so a loaded machine
does not inflate them; a vectorised variant trains a point's seeds in one program (as reproduce does) and each
seed's row gets the program's core-seconds over the seeds (rows written before that were one program each).

    .venv/bin/python examples/ablation.py --variants robust,robust-double --seeds 1-5      # 2 processes
    .venv/bin/python examples/ablation.py --table                                           # docs/deeppro.md
    .venv/bin/python examples/ablation.py --variants robust --points fit-random --seeds 1 --out /tmp/a.jsonl
    .venv/bin/python examples/ablation.py --paths --out docs/deeppro-ablation-paths.jsonl    # per CPU path

Each row names the CPU path it trained on (numpy's and torch's SIMD paths, gsrc_mav.rl.backend.cpu_path), and a run
skips only the rows of its own path, so the same command under NPY_DISABLE_CPU_FEATURES / ATEN_CPU_CAPABILITY adds
the other path's. A variant with members > 1 also writes each member as its seed's row of the one-member variant.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from gsrc_mav.experiments.aggregate import within_floor
from gsrc_mav.experiments.plan import Point

OUT = Path(__file__).parents[1] / "docs" / "deeppro-ablation.jsonl"
EVAL_SEED, EVAL_RUNS = 0, 1000

# The hard points of Section V: the paper's scenario at B = 100 kHz on the random trajectory (paper-fit as the
# calibration chose it on the paper's state, and on the relative state at 640 episodes), the same on the line, and
# a sweep point (all links proactive) where seeds went astray in docs/reproduce-full. Pinned, not the built-in
# paper-fit, so the rows stay comparable.
POINTS = {
    "fit-random": Point("fit-random", ("channel.bandwidth_hz=100000.0", "trajectory.kind=random")),
    "B100k": Point("B100k", ("channel.bandwidth_hz=100000.0", "trajectory.kind=line")),
    "k4-t5e-05": Point("k4-t5e-05", ("link.k_max=4", "link.t_rep=5e-05"), all_proactive=True),
    # Section V's line-nobudget (VA-QOM's queue without the budget): the MSE below 1 m^2, the widest seed spread
    "line-nobudget": Point("line-nobudget", ("trajectory.kind=line", "queue.budget=false")),
}

AVERAGE_TAUS = (0.01, 0.002, 0.0005)    # weight_average's tau per gradient step, the variants robust+avg{tau}

def _branched(**overrides) -> tuple[str, dict]:
    """robust-long at 640 episodes on the relative state with the branched head (robust-long-relative-branched),
    ``overrides`` on top: the variants built on that preset."""
    return "robust-long", {"episodes": 640, "observation": "relative", "head": "branched", **overrides}


# name -> (preset, overrides on top of it). "robust" is the 500-episode preset the ablation is built on (the
# shipped default, robust-long, is "robust+e800"); "robust-X" removes or changes one ingredient, "robust+X" adds one;
# "vectorised" / "vectorised+..." are the trainer before robust at its size.
VARIANTS: dict[str, tuple[str, dict]] = {
    "vectorised": ("vectorised", {}),
    "vectorised+double+huber": ("vectorised", {"double_dqn": True, "loss": "huber"}),
    "robust": ("robust", {}),
    # robust before LayerNorm joined it (docs/deeppro-ablation.jsonl's "robust"), and LayerNorm added to that (the
    # name of those rows; today robust itself)
    "robust-layernorm": ("robust", {"layer_norm": False}),
    "robust+layernorm": ("robust", {"layer_norm": True}),
    # the cost levers, one at a time, on robust and on robust without LayerNorm: half the gradient steps per
    # transition, half the width, half the batch, 320 episodes instead of 500
    "robust-g4": ("robust", {"gradient_steps": 4}),
    "robust-w32": ("robust", {"hidden": (32, 32)}),
    "robust-e320": ("robust", {"episodes": 320}),
    "robust-e400": ("robust", {"episodes": 400}),
    # more episodes than robust's 500, where fit-random's validation scores are still falling at the end
    "robust+e640": ("robust-long", {"episodes": 640}),
    "robust+e800": ("robust-long", {}),                                    # the preset robust-long itself
    "robust-g4+e800": ("robust-long", {"gradient_steps": 4}),   # 0.8x robust's gradient steps
    # on robust-long: 40 validation scorings instead of 20 (the greedy score swings between scorings to the end),
    # and 1000 episodes
    "robust+e800+s40": ("robust-long", {"select_every": 40}),
    "robust+e1000": ("robust-long", {"episodes": 1000}),
    # on robust-long: twice the width (the seeds at fit-random reach 2-10x what their actions allow,
    # examples/action_grid.py)
    "robust+e800+w128": ("robust-long", {"hidden": (128, 128)}),
    # beyond the paper's state: S_i plus g_i - p_{i-1} (observation "relative"), the same trajectory every episode
    "robust+e800+relative": ("robust-long", {"observation": "relative"}),
    # the relative state with less compute: 500 and 640 episodes (640 is the default, robust-long-relative), and
    # 800 at three quarters of the gradient steps
    "robust+relative": ("robust", {"observation": "relative"}),
    "robust+e640+relative": ("robust-long", {"episodes": 640, "observation": "relative"}),   # the default itself
    "robust-g6+e800+relative": ("robust-long", {"gradient_steps": 6, "observation": "relative"}),
    # the default with M candidate trainings per seed, the best on held-out draws kept (members; M x the training)
    "robust+e640+relative+m2": ("robust-long", {"episodes": 640, "observation": "relative", "members": 2}),
    "robust+e640+relative+m3": ("robust-long", {"episodes": 640, "observation": "relative", "members": 3}),
    # the default scored twice as often: rounds of 16 episodes side by side (4 gradient steps per TTI: the same ratio
    # to transitions), 40 scorings, one after every round (the validation score swings by 10x between rounds)
    "robust+e640+relative+n16+s40": ("robust-long", {"episodes": 640, "observation": "relative", "num_envs": 16,
                                                     "select_every": 40}),
    # the default with lambda decayed linearly to 0 (smaller steps late, where fit-line's scorings swing by 10x)
    "robust+e640+relative+lr-linear": ("robust-long", {"episodes": 640, "observation": "relative",
                                                       "lr_schedule": "linear"}),
    # the default with the branched head (V plus one advantage per value of each action axis: each output learns
    # from every sample whose action has that axis value, 11 of the 121 actions, not from its one action's)
    "robust+e640+relative+branched": _branched(),
    "robust+e640+relative+branched+m2": _branched(members=2),
    # the default with TUCF's planned command g_i - g_{i-1} in the state too (the preset robust-long-relative-plan)
    "robust+e640+relative-plan": ("robust-long", {"episodes": 640, "observation": "relative-plan"}),
    # the default with the displacement the UAV's queue still holds at t_{i-1} in the state too, what Alg. 3's ACKs
    # tell the BS (the preset robust-long-relative-queue)
    "robust+e640+relative-queue": ("robust-long", {"episodes": 640, "observation": "relative-queue"}),
    # the branched default with one ingredient changed, where fit-line's seeds spread: 4x the batch, lambda 3e-4,
    # the Huber loss's delta 5 (25 m)
    **{f"robust+e640+relative+branched+{tag}": _branched(**ovr)
       for tag, ovr in (("b512", {"batch_size": 512}), ("lr3e-4", {"learning_rate": 3e-4}),
                        ("huber5", {"huber_delta": 5.0}))},
    # the branched default with a longer horizon than the paper's gamma = 0.1: at paper-fit a command reaches the
    # UAV 0.75-5.9 T after it is generated, so its effect on R_i is small and its later effect is discounted by
    # gamma^k
    **{f"robust+e640+relative+branched+g{g:g}": _branched(gamma=g) for g in (0.3, 0.5, 0.7, 0.9)},
    # the branched default learning from the squared distance, each TTI's term of the scored MSE (Eq. 11's
    # distance weighs a large lag, which dominates the MSE, only linearly)
    "robust+e640+relative+branched+sq": _branched(reward="squared"),
    # the branched default exploring partly along the closed loop: a share of the exploratory actions is the
    # feedback generator's command on the grid (what the BS would send in closed loop) instead of a uniform draw
    **{f"robust+e640+relative+branched+guide{g:g}": _branched(guide=g) for g in (0.25, 0.5, 0.9)},
    # the branched default with m_{i-1} T in the state (the command the BS sent last, still in flight or in the
    # UAV's queue when m_i is generated: at paper-fit t_CC is 0.75-5.9 T), at the paper's gamma and at 0.5
    **{f"robust+e640+relative-last+branched{tag}": _branched(observation="relative-last", **ovr)
       for tag, ovr in (("", {}), *((f"+g{g:g}", {"gamma": g}) for g in (0.3, 0.5, 0.7, 0.9)))},
    # the relative-queue state with the branched head (the default's head)
    "robust+e640+relative-queue+branched": _branched(observation="relative-queue"),
    # the greedy policy an exponential moving average of theta (Polyak averaging), tau per gradient step
    **{f"robust+avg{tau:g}": ("robust", {"weight_average": tau}) for tau in AVERAGE_TAUS},
    # cost-neutral or nearly: epsilon over 10 %, 640 episodes at 6 gradient steps per TTI (0.96x robust's gradient
    # steps), 800 at 5 (1.0x)
    "robust-x0.1": ("robust", {"exploration_fraction": 0.1}),
    "robust-g6+e640": ("robust-long", {"episodes": 640, "gradient_steps": 6}),
    "robust-g5+e800": ("robust-long", {"gradient_steps": 5}),
    "robust-layernorm-g4": ("robust", {"layer_norm": False, "gradient_steps": 4}),
    "robust-layernorm-w32": ("robust", {"layer_norm": False, "hidden": (32, 32)}),
    "robust-layernorm-b64": ("robust", {"layer_norm": False, "batch_size": 64}),
    "robust-layernorm-e320": ("robust", {"layer_norm": False, "episodes": 320}),
    # exploration of the cost levers (double + Huber throughout; scored 10 times on 50 validation runs, so each
    # run gives its kept and its last network)
    **{f"dh-w64-b128-e{e}-x{x}-lr{lr:g}": ("vectorised", {
        "double_dqn": True, "loss": "huber", "hidden": (64, 64), "batch_size": 128, "episodes": e,
        "exploration_fraction": x, "learning_rate": lr, "select_every": 10, "select_runs": 50})
       for e in (320, 500, 1000) for x in (0.2, 0.5) for lr in (2e-4, 5e-4, 1e-3, 2e-3)},
    # the e500 / x0.2 / w64 / b128 point with the linear LR schedule, and with one ingredient removed
    **{f"{tag}-w64-b128-e500-x0.2-lr{lr:g}": ("vectorised", {
        **ings, "hidden": (64, 64), "batch_size": 128, "episodes": 500, "exploration_fraction": 0.2,
        "learning_rate": lr, "select_every": 10, "select_runs": 50, **extra})
       for lr in (5e-4, 1e-3)
       for tag, ings, extra in (("h", {"loss": "huber"}, {}), ("d", {"double_dqn": True}, {}),
                                ("dhL", {"double_dqn": True, "loss": "huber"}, {"lr_schedule": "linear"}),
                                ("hL", {"loss": "huber"}, {"lr_schedule": "linear"}),
                                ("dL", {"double_dqn": True}, {"lr_schedule": "linear"}),
                                ("L", {}, {"lr_schedule": "linear"}),
                                ("dhS20", {"double_dqn": True, "loss": "huber"},
                                 {"select_every": 20, "select_runs": 100}),
                                ("hS20", {"loss": "huber"}, {"select_every": 20, "select_runs": 100}),
                                ("m", {}, {}))},
}


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def tucf_mse(point: str) -> float:
    from gsrc_mav.model.metrics import summarise
    from gsrc_mav.sim.array import simulate_runs

    return summarise(simulate_runs(POINTS[point].scenario(), "tucf", EVAL_RUNS, EVAL_SEED)).mse_mean


def _config(name: str, overrides: dict, budget: int):
    """A variant's configuration for Section V's budget: its preset's, with ``overrides`` (whose own episodes go
    beyond the preset's cap too)."""
    from gsrc_mav.rl.config import preset

    overrides = dict(overrides)
    own = overrides.pop("episodes", None)
    cfg = preset(name, own or budget, **overrides)
    return cfg if own is None else dataclasses.replace(cfg, episodes=own)


def run(job: tuple[str, str, str, tuple[int, ...], int]) -> list[dict]:
    """Train a variant at a point for every seed of ``job``, the seeds in one program where the variant is
    vectorised (train_stacked: each seed's training is its lone one; core-seconds are the program's over the seeds),
    and score each kept (and last) network on the evaluation draws."""
    import torch

    from gsrc_mav.model.draws import stream_keys
    from gsrc_mav.rl.backend import cpu_path
    from gsrc_mav.rl.fused import FusedStep
    from gsrc_mav.rl.selection import GreedyScorer, best_members, member_seeds
    from gsrc_mav.rl.train import train_policies

    torch.set_num_threads(1)
    # Where the training's CPU time goes: the gradient steps (FusedStep), the rest being the environment, the
    # epsilon-greedy forward passes and the validation scorings (timed by the trainer itself).
    grad_cpu = [0.0]
    steps = FusedStep.take_steps

    def timed(self, memory, rng, count):
        c = time.process_time()
        try:
            return steps(self, memory, rng, count)
        finally:
            grad_cpu[0] += time.process_time() - c

    FusedStep.take_steps = timed
    variant, point, scheme, seeds, budget = job
    sc = POINTS[point].scenario()
    cfg = _config(*VARIANTS[variant], budget)
    cpu0, t0 = time.process_time(), time.perf_counter()
    stacked = cfg.trainer == "vectorised"
    if cfg.members > 1:
        # The seeds' members trained as train_stacked trains them (one program, each its member seed's lone
        # training), kept here so that each is scored too: a member is the training of its seed by the variant's
        # configuration with one member, and is written as such a row.
        one = dataclasses.replace(cfg, members=1)
        members = [ms for seed in seeds for ms in member_seeds(seed, cfg.members)]
        trained = train_policies(sc, scheme, one, members)
        member_rows = [(ms, r, one) for ms, r in zip(members, trained)]
        results = best_members(sc, scheme, cfg, seeds, trained)
    else:
        results = train_policies(sc, scheme, cfg, seeds)
        member_rows = []
    cpu = (time.process_time() - cpu0) / len(seeds)
    wall = (time.perf_counter() - t0) / len(seeds)
    evaluation = None
    rows = []

    def row(name, seed, result, config, share):
        nonlocal evaluation
        evaluation = evaluation or GreedyScorer(sc, scheme, stream_keys(EVAL_SEED, EVAL_RUNS), result.obs_spec)
        out = {"variant": name, "point": point, "scheme": scheme, "seed": seed, "episodes_budget": budget,
               "config": config.to_dict(), "mse": evaluation(result.q_network), "train_core_seconds": cpu * share,
               "train_wall_seconds": wall * share, "grad_core_seconds": grad_cpu[0] / len(seeds) * share,
               "select_seconds": result.select_seconds, "steps": result.steps, "stacked": len(seeds) if stacked else 1,
               "step_backends": result.step_backends, "cpu": path_name(cpu_path()),
               "selected_episode": result.selected_episode, "selection": result.selection}
        if result.last_weights is not None:     # the last network too: the same run without selection
            kept = {k: v.clone() for k, v in result.q_network.state_dict().items()}
            result.q_network.load_state_dict(result.last_weights)
            out["mse_last"] = evaluation(result.q_network)
            result.q_network.load_state_dict(kept)
        return out

    # Members first (their networks are the kept ones' too); a member's row is its seed's training by the variant
    # with one member, named by that configuration's variant where one has it.
    same = next((v for v, (n, o) in VARIANTS.items() if member_rows and _config(n, o, budget) == member_rows[0][2]),
                None)
    member_mse = {}
    for ms, result, config in member_rows:
        r = row(same or f"{variant}/member", ms, result, config, 1 / cfg.members)
        member_mse[ms] = r["mse"]
        rows.append(r)
    for seed, result in zip(seeds, results):
        out = row(variant, seed, result, cfg, 1.0)
        if result.members:
            out["members"] = [{**m, "mse": member_mse[m["seed"]]} for m in result.members]
        rows.append(out)
    return rows


def path_name(path: dict[str, str]) -> str:
    """A CPU path as one word, numpy's and torch's: "AVX512_ICL/AVX512", "X86_V3/AVX2"."""
    return f"{path['numpy']}/{path['torch']}"


def done_keys(path: Path) -> set:
    """(variant, point, scheme, seed, budget, CPU path) of every run in ``path`` (rows before the path was recorded:
    None, the machine's default path)."""
    if not path.is_file():
        return set()
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {(r["variant"], r["point"], r["scheme"], r["seed"], r["episodes_budget"], r.get("cpu")) for r in rows
            if "variant" in r}


def table(path: Path) -> str:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    tucf = {r["point"]: r["tucf"] for r in rows if "tucf" in r}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if "variant" in r:
            groups.setdefault((r["point"], r["scheme"], r["variant"], r["episodes_budget"]), []).append(r)
    lines = ["| point | scheme | variant | episodes | greedy MSE per seed (m²) | worst/best | beat TUCF | "
             "mean vs TUCF | core-s / training |", "|---|---|---|---|---|---|---|---|---|"]
    for (point, scheme, variant, budget), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        t = tucf.get(point, float("nan"))
        from gsrc_mav.rl.config import preset

        same = rs[0]["config"] == preset("robust", budget).to_dict()
        rows_of = [(f"{variant} (= robust)" if same else variant, [r["mse"] for r in rs])]
        if all("mse_last" in r for r in rs):   # the same runs' last networks: the variant without selection
            rows_of.append((f"{variant}, last network (no selection)", [r["mse_last"] for r in rs]))
        for name, ms in rows_of:
            m = np.array(ms)
            per = ", ".join(f"{x:.0f}" for x in m)
            lines.append(f"| {point} (TUCF {t:.0f}) | {scheme} | {name} | {rs[0]['config']['episodes']} | {per} | "
                         f"{m.max() / m.min():.1f} | {int((m < t).sum())}/{len(m)} | "
                         f"{100 * (m.mean() / t - 1):+.0f} % | "
                         f"{np.mean([r['train_core_seconds'] for r in rs]):.1f} |")
    return "\n".join(lines)


# docs/deeppro.md's tables: (variant, scheme, what it is against robust, its last networks instead of the kept
# ones). "hS20-…" is robust's configuration under its exploration name; "robust" the preset itself.
DOC_ROWS = [
    ("hS20-w64-b128-e500-x0.2-lr0.001", "deeppro", "**robust**", False),
    ("robust", "deeppro", "**robust**", False),
    ("hS20-w64-b128-e500-x0.2-lr0.001", "deeppro", "robust without model selection (the same runs' last networks)",
     True),
    ("robust", "deeppro", "robust without model selection (the same runs' last networks)", True),
    ("robust+layernorm", "deeppro", "robust + LayerNorm (no affine) after each hidden Linear", False),
    ("robust+layernorm", "deeppro", "robust + LayerNorm, last networks", True),
    ("h-w64-b128-e500-x0.2-lr0.001", "deeppro",
     "robust, 10 scorings of 50 runs instead of 20 of 100 (base of the rows below)", False),
    ("m-w64-b128-e500-x0.2-lr0.001", "deeppro", "… − Huber (Eq. 12's squared error)", False),
    ("m-w64-b128-e500-x0.2-lr0.001", "deeppro", "… − Huber, last networks", True),
    ("dh-w64-b128-e500-x0.2-lr0.001", "deeppro", "… + Double DQN", False),
    ("dhL-w64-b128-e500-x0.2-lr0.001", "deeppro", "… + Double DQN + λ decayed linearly to 0", False),
    ("dh-w64-b128-e500-x0.2-lr0.0005", "deeppro", "… + Double DQN, λ 5e-4", False),
    ("dh-w64-b128-e320", "deeppro", "Double DQN + Huber, 320 episodes, ε over 50 %, λ 2e-4, no selection", False),
    ("robust", "gsrc", "**robust**, GSRC's policy (its link and queue)", False),
    ("robust", "gsrc", "robust without model selection, GSRC", True),
]


# docs/deeppro-ablation-stacked.jsonl's table (seeds trained in one program, at the version where LayerNorm joined
# robust): (variant, label, its last networks instead of the kept ones). "robust@hand-ln" is robust with the
# LayerNorm arithmetic written out op by op (var_mean, rsqrt, ...) instead of torch's kernels: the same function to
# float rounding, which is all that tells its rows from robust's.
STACKED_ROWS = [
    ("robust", "**robust** (LayerNorm before each hidden ReLU)", False),
    ("robust", "robust, last networks (no selection)", True),
    ("robust@hand-ln", "robust, LayerNorm written out op by op (float rounding apart, the same function)", False),
    ("robust-layernorm", "robust without LayerNorm (`robust` before it)", False),
    ("robust-layernorm", "robust without LayerNorm, last networks", True),
    ("robust-g4", "robust, half the gradient steps (4 per TTI)", False),
    ("robust-w32", "robust, 32-wide", False),
    ("robust-e400", "robust, 400 episodes", False),
    ("robust-e320", "robust, 320 episodes", False),
    ("robust+e640", "robust, 640 episodes", False),
    ("robust+e800", "robust, 800 episodes", False),
    ("robust+e800", "robust, 800 episodes, last networks", True),
    ("robust-g4+e800", "robust, 800 episodes at 4 gradient steps per TTI (0.8× robust's gradient steps)", False),
    ("robust-x0.1", "robust, ε over the first 10 % of the episodes", False),
    ("robust-g6+e640", "robust, 640 episodes at 6 gradient steps per TTI (0.96× robust's gradient steps)", False),
    ("robust-g5+e800", "robust, 800 episodes at 5 gradient steps per TTI (1.0× robust's gradient steps)", False),
    *[(f"robust+avg{tau:g}", f"robust, the greedy policy a moving average of θ (τ = {tau:g})", False)
      for tau in AVERAGE_TAUS],
    *[(f"robust+avg{tau:g}", f"robust, moving average τ = {tau:g}, last networks", True)
      for tau in (AVERAGE_TAUS[0], AVERAGE_TAUS[-1])],
    ("robust-layernorm-g4", "without LayerNorm, half the gradient steps", False),
    ("robust-layernorm-w32", "without LayerNorm, 32-wide", False),
    ("robust-layernorm-e320", "without LayerNorm, 320 episodes", False),
    ("robust+e800+s40", "robust, 800 episodes, 40 scorings instead of 20", False),
    ("robust+e1000", "robust, 1000 episodes", False),
    ("robust+e1000", "robust, 1000 episodes, last networks", True),
    ("robust+e800+w128", "robust, 800 episodes, 128-wide", False),
    ("robust+e800+relative", "robust, 800 episodes, the relative state (beyond the paper: S_i and g_i − p_{i−1})",
     False),
    ("robust+e640+relative", "robust, 640 episodes, the relative state (**the default**)", False),
    ("robust+relative", "robust, 500 episodes, the relative state", False),
    ("robust-g6+e800+relative", "robust, 800 episodes at 6 gradient steps per TTI, the relative state", False),
]


def points_table(rows: list[dict], entries: list[tuple[str, str, str, bool]], scheme_column: bool) -> str:
    """A table per point of ``entries`` (variant, scheme, label, last networks instead of the kept ones) found in
    ``rows``: each one's per-seed MSEs, worst/best, seeds below TUCF, mean vs TUCF and core-s per training."""
    tucf = {r["point"]: r["tucf"] for r in rows if "tucf" in r}
    lines = []
    for point in POINTS:
        if point not in tucf:
            continue
        t = tucf[point]
        head = "| scheme " if scheme_column else ""
        lines += [f"**{point}** (TUCF {t:.0f} m²):", "",
                  f"{head}| trainer | greedy MSE per seed 1–5 (m²) | worst/best | below TUCF | mean vs TUCF | core-s |",
                  "|---" * (6 + scheme_column) + "|"]
        for variant, scheme, label, last in entries:
            rs = sorted((r for r in rows if r.get("variant") == variant and r["point"] == point
                         and r["scheme"] == scheme), key=lambda r: r["seed"])
            if not rs:
                continue
            m = np.array([r["mse_last" if last else "mse"] for r in rs])
            cell = f"| {scheme} " if scheme_column else ""
            lines.append(f"{cell}| {label} | {', '.join(f'{x:.0f}' for x in m)} | {m.max() / m.min():.1f} | "
                         f"{int((m < t).sum())}/{len(m)} | {100 * (m.mean() / t - 1):+.0f} % | "
                         f"{np.mean([r['train_core_seconds'] for r in rs]):.1f} |")
        lines.append("")
    return "\n".join(lines)


def doc_table(path: Path) -> str:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if any(r.get("stacked", 1) > 1 for r in rows):
        entries = [(v, scheme, label, last) for scheme in ("deeppro", "gsrc") for v, label, last in STACKED_ROWS]
        return points_table(rows, entries, scheme_column=True)
    return points_table(rows, DOC_ROWS, scheme_column=False)


def paths_table(path: Path) -> str:
    """Per point, scheme and variant, the seeds on each CPU path: their range, worst/best against the floor, the
    mean and its training CI (Student's t over the seeds), and whether the other path's mean lies inside it."""
    from gsrc_mav.model.metrics import ci95

    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    tucf = {r["point"]: r["tucf"] for r in rows if "tucf" in r}
    groups: dict[tuple, dict[str, list[dict]]] = {}
    seen = set()
    for r in rows:
        # A member of an M-member run is also its seed's run with one member: one row per training.
        key = (r.get("variant"), r.get("point"), r.get("scheme"), r.get("seed"), r.get("episodes_budget"), r.get("cpu"))
        if "variant" in r and key not in seen:
            seen.add(key)
            groups.setdefault((r["point"], r["scheme"], r["variant"]), {}).setdefault(r.get("cpu"), []).append(r)
    lines = ["| point | scheme | trainer | CPU path (numpy/torch) | seeds | MSE best–worst (m²) | worst/best | "
             "within floor | mean ± training CI | other path's mean inside |", "|---" * 10 + "|"]
    for (point, scheme, variant), by_path in sorted(groups.items()):
        stats = {}
        for cpu, rs in by_path.items():
            m = np.array([r["mse"] for r in sorted(rs, key=lambda r: r["seed"])])
            stats[cpu] = (m, m.mean(), ci95(m))
        for cpu, (m, mean, ci) in stats.items():
            others = [o for c, o in stats.items() if c != cpu]
            inside = ", ".join("yes" if abs(o[1] - mean) <= ci else f"no ({o[1]:.2f})" for o in others) or "—"
            lines.append(f"| {point} (TUCF {tucf.get(point, float('nan')):.0f}) | {scheme} | {variant} | {cpu} | "
                         f"{len(m)} | {m.min():.2f}–{m.max():.2f} | {m.max() / m.min():.2f} | "
                         f"{'yes' if within_floor(m) else 'no'} | {mean:.2f} ± {ci:.2f} | {inside} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="robust", help=f"comma list of {', '.join(VARIANTS)}")
    ap.add_argument("--points", default="fit-random,B100k", help=f"comma list of {', '.join(POINTS)}")
    ap.add_argument("--schemes", default="deeppro", help="comma list of deeppro, gsrc")
    ap.add_argument("--seeds", default="1-5", help="training seeds: 1-5 or 1,3,7")
    ap.add_argument("--episodes", type=int, default=1000, help="the budget passed to the preset (Section V's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--table", action="store_true", help="print the table of every run in --out and exit")
    ap.add_argument("--docs", action="store_true", help="print docs/deeppro.md's table from --out and exit")
    ap.add_argument("--paths", action="store_true", help="print the seed spread per CPU path from --out and exit")
    args = ap.parse_args()
    if args.table or args.docs or args.paths:
        print(table(args.out) if args.table else doc_table(args.out) if args.docs else paths_table(args.out))
        return
    variants, points = args.variants.split(","), args.points.split(",")
    unknown = [v for v in variants if v not in VARIANTS] + [p for p in points if p not in POINTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) or point(s): {', '.join(unknown)}")
    from gsrc_mav.rl.backend import cpu_path

    done, here = done_keys(args.out), path_name(cpu_path())
    have_tucf = {json.loads(x)["point"] for x in args.out.read_text().splitlines() if '"tucf"' in x} \
        if args.out.is_file() else set()
    with args.out.open("a") as f:
        for p in points:
            if p not in have_tucf:
                f.write(json.dumps({"point": p, "tucf": tucf_mse(p)}) + "\n")
                f.flush()
        # One job per (variant, point, scheme): its seeds not yet in --out, trained in one program.
        jobs = [(v, p, s, seeds, args.episodes) for v in variants for p in points for s in args.schemes.split(",")
                if (seeds := tuple(seed for seed in parse_seeds(args.seeds)
                                   if (v, p, s, seed, args.episodes, here) not in done))]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            for rows in pool.map(run, jobs):
                for r in rows:
                    f.write(json.dumps(r) + "\n")
                    f.flush()
                    last = f", last {r['mse_last']:.0f}" if "mse_last" in r else ""
                    print(f"{r['variant']:28} {r['point']:11} {r['scheme']:8} seed {r['seed']}: {r['mse']:8.0f} "
                          f"m^2{last}, {r['train_core_seconds']:.1f} core-s", flush=True)


if __name__ == "__main__":
    main()
