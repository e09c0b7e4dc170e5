"""Section V reproduced: Fig. Comparison (a-c) on both trajectories, Fig. MSE_K_T (a, b) and Fig. Ave_MSE.

Every experiment is a list of *points* (a scenario = the paper scenario plus ``--set`` overrides). At each point
the planned schemes (TUCF, VA-QOM) and the feedback baseline are simulated as they are, and DeepPro and GSRC are
first trained for that point's link condition (Alg. 2), in parallel processes, then simulated greedily. The
sweeps apply the same K_max and T_rep to every scheme (``Scenario.with_all_proactive``), as docs/design.md §3 says.
Fig. Comparison uses the checkpoints shipped in the package when they match the point's scenario (they are what
``gsrc-mav simulate`` runs), and trains otherwise.

Outputs in DIR: PNG figures, CSV and JSON numbers, and ``report.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SCHEMES = ("tucf", "vaqom", "deeppro", "gsrc", "feedback")
DQN_SCHEMES = ("deeppro", "gsrc")
SWAPS = ("deeppro@gsrc", "gsrc@deeppro")  # a DQN scheme's link and queue flown by the other scheme's policy
FEEDBACK_PROACTIVE = "feedback@proactive"  # the closed-loop baseline over the DQNs' proactive link
PAPER_REDUCTIONS = {"deeppro": -86.92, "vaqom": -40.61, "gsrc": -91.51}  # Fig. Comparison (c), vs TUCF, in %


@dataclass(frozen=True)
class Plan:
    """What one reproduce run does; ``quick`` shrinks every size so the whole run takes minutes."""

    runs: int = 1000
    episodes: int = 1000
    train_seed: int = 1
    eval_seed: int = 0
    k_values: tuple[int, ...] = (1, 2, 3, 4, 5)
    t_rep_values: tuple[float, ...] = (1e-5, 5e-5, 1e-4, 2e-4, 3e-4, 4e-4, 5e-4)
    k_for_t_rep: int = 3
    t_rep_for_k: float = 5e-5
    workers: int = 2
    quick: bool = False

    @classmethod
    def quick_plan(cls, **kw) -> Plan:
        base = dict(runs=50, episodes=80, k_values=(1, 3, 5), t_rep_values=(1e-5, 5e-5, 2.5e-4, 5e-4), quick=True)
        base.update({k: v for k, v in kw.items() if v is not None})
        return cls(**base)


@dataclass(frozen=True)
class Point:
    """One scenario of an experiment: built-in ``paper`` plus overrides; ``all_proactive`` for the sweeps."""

    key: str
    overrides: tuple[str, ...]
    all_proactive: bool = False

    def scenario(self, base: str = "paper", base_overrides: tuple[str, ...] = ()):
        from ..model.scenario import load_scenario

        sc = load_scenario(base, [*base_overrides, *self.overrides])
        return sc.with_all_proactive() if self.all_proactive else sc


# ---- work done in the worker processes -------------------------------------------------------------------

def evaluate(sc, scheme: str, runs: int, seed: int, generator_kwargs: dict | None = None) -> dict[str, Any]:
    """Monte Carlo of one scheme: the summary, the mean error ||p(t) - g(t)|| over time, run 0's track."""
    from ..model.metrics import sample_times, squared_errors, summarise
    from ..model.trajectories import build_trajectory
    from .simulator import run_scheme

    eps = run_scheme(sc, scheme, runs, seed, generator_kwargs=generator_kwargs)
    target = build_trajectory(sc)
    errors = np.mean([np.sqrt(squared_errors(r.track_times, r.track_points, target, sc.timing.n_m)) for r in eps],
                     axis=0)
    out = summarise(eps).as_dict()
    out["error_times"] = sample_times(target.tti, target.n_tti, sc.timing.n_m).tolist()
    out["error_mean"] = errors.tolist()
    out["track"] = eps[0].track_points[:, :2].tolist()
    out["target"] = target.waypoints[:, :2].tolist()
    return out


def _job(kind: str, point: Point, scheme: str, plan: Plan, base: str, base_overrides: tuple[str, ...],
         out_dir: str) -> dict[str, Any]:
    """One unit of parallel work: evaluate a scheme at a point, training its DQN first when it has one."""
    import torch

    torch.set_num_threads(1)
    from ..rl.dqn import CheckpointError, DqnConfig, save_checkpoint, shipped_checkpoint, train

    sc = point.scenario(base, base_overrides)
    t0 = time.perf_counter()
    info: dict[str, Any] = {"point": point.key, "scheme": scheme}
    kwargs: dict[str, Any] = {}
    if kind == "proactive":
        scheme = scheme.split("@")[0]
        sc = dataclasses.replace(sc, schemes={**sc.schemes, scheme: dataclasses.replace(sc.scheme(scheme),
                                                                                        link="proactive")})
    elif kind == "swap":
        # Same policy on the other queue: tells the queue's share of the GSRC - DeepPro gap from the policy's.
        scheme, policy_of = scheme.split("@")
        try:
            ckpt = shipped_checkpoint(sc, sc.scheme(policy_of))
        except CheckpointError:
            return None  # only where both shipped policies match the point
        info["checkpoint"] = f"shipped: {ckpt.name}"
        kwargs = {"checkpoint": str(ckpt), "allow_scenario_mismatch": True}
    elif scheme in DQN_SCHEMES:
        ckpt = None
        if kind == "shipped":
            try:
                ckpt = shipped_checkpoint(sc, sc.scheme(scheme))  # only one trained on this very scenario
                info["checkpoint"] = f"shipped: {ckpt.name}"
            except CheckpointError:
                ckpt = None
        if ckpt is None:
            cfg = DqnConfig(episodes=plan.episodes)
            result = train(sc, scheme, cfg, plan.train_seed)
            ckpt = Path(out_dir) / "checkpoints" / f"{point.key}-{scheme}.pt"
            save_checkpoint(ckpt, result, sc, scheme, plan.train_seed,
                            f"gsrc-mav train --scheme {scheme} --episodes {plan.episodes} --seed {plan.train_seed} "
                            + " ".join(f"--set {o}" for o in (*base_overrides, *point.overrides)) + f" --out {ckpt}")
            info["checkpoint"] = str(ckpt.relative_to(out_dir))
            info["train_seconds"] = result.seconds
            info["train_episodes"] = plan.episodes
        kwargs = {"checkpoint": str(ckpt)}
    t1 = time.perf_counter()
    info.update(evaluate(sc, scheme, plan.runs, plan.eval_seed, kwargs))
    info["eval_seconds"] = time.perf_counter() - t1
    info["seconds"] = time.perf_counter() - t0
    return info


# ---- the experiments -------------------------------------------------------------------------------------

def _g(x: float) -> str:
    return f"{x:g}"


def experiment_points(plan: Plan) -> dict[str, list[Point]]:
    comparison = [Point("line", ("trajectory.kind=line",)), Point("random", ("trajectory.kind=random",))]
    # VA-QOM's unsettled budget reading (docs/design.md §3): both are reported wherever VA-QOM is shown.
    nobudget = [Point("line-nobudget", ("trajectory.kind=line", "queue.budget=false")),
                Point("random-nobudget", ("trajectory.kind=random", "queue.budget=false"))]
    k_sweep = [Point(f"k{k}-t{_g(plan.t_rep_for_k)}", (f"link.k_max={k}", f"link.t_rep={plan.t_rep_for_k!r}"), True)
               for k in plan.k_values]
    t_sweep = [Point(f"k{plan.k_for_t_rep}-t{_g(t)}", (f"link.k_max={plan.k_for_t_rep}", f"link.t_rep={t!r}"), True)
               for t in plan.t_rep_values]
    return {"comparison": comparison, "nobudget": nobudget, "k_sweep": k_sweep, "t_sweep": t_sweep}


@dataclass
class Outcome:
    results: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)   # point -> scheme -> numbers
    wall_seconds: float = 0.0


def run_all(plan: Plan, out_dir: Path, base: str = "paper", base_overrides: tuple[str, ...] = (),
            progress: Callable[[int, int, str], None] | None = None) -> Outcome:
    """Run every job of every experiment in a process pool (DQN trainings first: they take longest)."""
    exps = experiment_points(plan)
    jobs: dict[tuple[str, str], tuple[str, Point]] = {}
    for p in exps["comparison"]:
        for s in SCHEMES:
            jobs[(p.key, s)] = ("shipped", p)
        for s in SWAPS:
            jobs[(p.key, s)] = ("swap", p)
        jobs[(p.key, FEEDBACK_PROACTIVE)] = ("proactive", p)
    for p in exps["nobudget"]:
        for s in ("vaqom", "gsrc"):
            jobs[(p.key, s)] = ("shipped", p)
    for p in [*exps["k_sweep"], *exps["t_sweep"]]:
        for s in SCHEMES:
            jobs.setdefault((p.key, s), ("train", p))
    order = sorted(jobs, key=lambda k: (k[1] not in DQN_SCHEMES, jobs[k][0] == "shipped"))
    out = Outcome()
    t0 = time.perf_counter()
    done = 0
    with ProcessPoolExecutor(max_workers=plan.workers) as pool:
        futures = {pool.submit(_job, jobs[k][0], jobs[k][1], k[1], plan, base, base_overrides, str(out_dir)): k
                   for k in order}
        for fut in as_completed(futures):
            key = futures[fut]
            result = fut.result()
            if result is not None:
                out.results.setdefault(key[0], {})[key[1]] = result
            done += 1
            if progress is not None:
                progress(done, len(futures), f"{key[0]} {key[1]}")
    out.wall_seconds = time.perf_counter() - t0
    return out


# ---- numbers: reductions vs TUCF with a delta-method CI ------------------------------------------------

def reduction(r: dict, base: dict) -> tuple[float, float]:
    """100 (m / m_TUCF - 1) and its 95 % half-width by the delta method (independent means: conservative for the
    paired seeds we use)."""
    m, b = r["mse_mean"], base["mse_mean"]
    se_m, se_b = r["mse_ci95"] / 1.96, base["mse_ci95"] / 1.96
    ratio = m / b
    se = ratio * math.sqrt((se_m / m) ** 2 + (se_b / b) ** 2) if m > 0 and b > 0 else 0.0
    return 100 * (ratio - 1), 100 * 1.96 * se


def write_numbers(outcome: Outcome, plan: Plan, out_dir: Path) -> dict[str, Any]:
    exps = experiment_points(plan)
    res = outcome.results
    rows = []
    for p in [*exps["comparison"], *exps["nobudget"], *exps["k_sweep"], *exps["t_sweep"]]:
        base = res[p.key].get("tucf") or res[p.key.replace("-nobudget", "")]["tucf"]
        for s, r in res[p.key].items():
            red, red_ci = reduction(r, base)
            rows.append({"point": p.key, "overrides": " ".join(p.overrides), "scheme": s,
                         "mse_mean": r["mse_mean"], "mse_ci95": r["mse_ci95"], "reduction_vs_tucf_pct": red,
                         "reduction_ci95_pct": red_ci, "avg_transmissions": r["avg_transmissions"],
                         "loss_rate": r["loss_rate"], "aoi_mean_s": r["aoi_mean"], "runs": r["runs"],
                         "checkpoint": r.get("checkpoint", ""), "train_seconds": r.get("train_seconds", "")})
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(out_dir / "error_over_time.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point", "scheme", "t_s", "mean_error_m"])
        for p in exps["comparison"]:
            for s, r in res[p.key].items():
                for t, e in zip(r["error_times"], r["error_mean"]):
                    w.writerow([p.key, s, f"{t:.6g}", f"{e:.6g}"])
    slim = {pk: {s: {k: v for k, v in r.items() if k not in ("error_times", "error_mean", "track", "target")}
                 for s, r in d.items()} for pk, d in res.items()}
    data = {"plan": plan.__dict__, "wall_seconds": outcome.wall_seconds, "rows": rows, "points": slim}
    (out_dir / "results.json").write_text(json.dumps(data, indent=1, default=list) + "\n")
    return data


# ---- figures (matplotlib, Agg) -------------------------------------------------------------------------

LABELS = {"tucf": "TUCF", "vaqom": "VA-QOM", "deeppro": "DeepPro", "gsrc": "GSRC", "feedback": "feedback (ours)"}
EXTRA_LABELS = {"deeppro@gsrc": "DeepPro's link and queue, GSRC's policy",
                "gsrc@deeppro": "GSRC's link and queue, DeepPro's policy",
                FEEDBACK_PROACTIVE: "feedback (ours), proactive link"}
STYLES = {"tucf": "C3", "vaqom": "C1", "deeppro": "C2", "gsrc": "C0", "feedback": "C7"}


def draw_figures(outcome: Outcome, plan: Plan, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = outcome.results
    exps = experiment_points(plan)
    paths = []
    for p in exps["comparison"]:
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        d = res[p.key]
        tgt = np.asarray(d["tucf"]["target"])
        ax[0].plot(tgt[:, 0], tgt[:, 1], "k--", lw=2, label="target")
        for s in SCHEMES:
            tr = np.asarray(d[s]["track"])
            ax[0].plot(tr[:, 0], tr[:, 1], color=STYLES[s], lw=1.2, label=LABELS[s])
            ax[1].plot(1e3 * np.asarray(d[s]["error_times"]), d[s]["error_mean"], color=STYLES[s], label=LABELS[s])
        ax[0].set(title="(a) trajectories (run 0)", xlabel="x (m)", ylabel="y (m)")
        ax[1].set(title=f"(b) mean error over {d['tucf']['runs']} runs", xlabel="t (ms)", ylabel="||p(t) - g(t)|| (m)",
                  yscale="log")
        ms = [d[s]["mse_mean"] for s in SCHEMES]
        ci = [d[s]["mse_ci95"] for s in SCHEMES]
        ax[2].bar([LABELS[s] for s in SCHEMES], ms, yerr=ci, color=[STYLES[s] for s in SCHEMES], capsize=4)
        ax[2].set(title="(c) MSE (Eq. 9), 95 % CI", ylabel="MSE (m$^2$)", yscale="log")
        ax[2].tick_params(axis="x", rotation=20)
        ax[0].legend(fontsize=8)
        fig.suptitle(f"Fig. Comparison, {p.key} trajectory" + (" (quick)" if plan.quick else ""))
        fig.tight_layout()
        path = out_dir / f"fig_comparison_{p.key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ax[0].errorbar(plan.k_values, [r["mse_mean"] for r in ks], yerr=[r["mse_ci95"] for r in ks], marker="o",
                       color=STYLES[s], label=LABELS[s], capsize=3)
        ts = [res[p.key][s] for p in exps["t_sweep"]]
        ax[1].errorbar([1e6 * t for t in plan.t_rep_values], [r["mse_mean"] for r in ts],
                       yerr=[r["mse_ci95"] for r in ts], marker="o", color=STYLES[s], label=LABELS[s], capsize=3)
    ax[0].set(title=f"(a) T_rep = {plan.t_rep_for_k:g} s", xlabel="K_max", ylabel="MSE (m$^2$)", yscale="log")
    ax[1].set(title=f"(b) K_max = {plan.k_for_t_rep}", xlabel="T_rep (us)", ylabel="MSE (m$^2$)", yscale="log")
    ax[0].legend(fontsize=8)
    fig.suptitle("Fig. MSE_K_T, line trajectory, every scheme proactive" + (" (quick)" if plan.quick else ""))
    fig.tight_layout()
    path = out_dir / "fig_mse_k_t.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ax.plot([r["avg_transmissions"] for r in ks], [r["mse_mean"] for r in ks], marker="o", color=STYLES[s],
                label=LABELS[s])
    ax.set(title=f"Fig. Ave_MSE: K_max = {', '.join(map(str, plan.k_values))}, T_rep = {plan.t_rep_for_k:g} s",
           xlabel="average transmissions per C&C datum", ylabel="MSE (m$^2$)", yscale="log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / "fig_ave_mse.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


# ---- report.md ------------------------------------------------------------------------------------------

ASSUMPTIONS = [
    "Channel constants the paper omits (docs/design.md §3): Al-Hourani urban a = 9.61, b = 0.16, eta_LoS = 1 dB, "
    "eta_NLoS = 20 dB; path-loss exponent alpha = 2; bandwidth B = 1 MHz (sets t_CC of Eq. 4); BS at (0, 0, 0).",
    "Path loss read as a loss: SNR = P |beta|^2 / (PL sigma^2); LoS state and Rayleigh fading drawn per transmission.",
    "Default link for DeepPro and GSRC: K_max = 3, T_rep = 5e-5 s; TUCF and VA-QOM transmit once (Fig. Comparison).",
    "In Figs. MSE_K_T and Ave_MSE every scheme (TUCF and VA-QOM included) uses the same K_max and T_rep.",
    "ACKs return on an ideal uplink with zero delay; the UAV reports p_i at every TTI end (ideal uplink).",
    "TUCF's latest queue: a decoded command replaces the executing one and runs for T from its arrival, then hover.",
    "VA-QOM budget reading: each command executes for at most T, then leaves the queue (budget: true, default); "
    "budget: false is reported beside it.",
    "Trajectories: line g_i = p_0 + i T (3000, 2000, 0); random = per-step velocity uniform over V^X x V^Y, seed 7, "
    "reflected into the disk R = 500 m. The paper's own trajectories are not published.",
    "The sweeps run on the line trajectory.",
    "DQN state S_i = (x, y, z, t) normalised: (p - p_0) / (v_max N_TTI T) and t / (N_TTI T); reward Eq. 11 scaled by "
    "1 / (v_max T) for learning (the greedy policy does not change).",
    "DQN sizes the paper omits (ours): Q-network 4 -> 128 -> 128 -> 121 (ReLU), replay memory 50 000, batch 64, "
    "learning starts after 1 000 transitions, one gradient step per TTI, N_theta = 5 episodes, epsilon linear from "
    "1 to 0.02 over the first half of the episodes, squared TD loss (Eq. 12), RMSprop lr 1e-4 (paper), gamma 0.1 "
    "(paper).",
    "Training episodes N^I (ours): as in the plan below; DeepPro and GSRC are retrained at every sweep point with the "
    "same seed; Fig. Comparison uses the shipped checkpoints (trained on the paper scenario) where they match.",
    "Reduction CIs: delta method on the two means treated as independent (the runs share channel seeds, so this is "
    "conservative).",
    "feedback (beyond the paper): m_i = (g_i - p_{i-1}) / T clipped to the velocity range, a closed-loop baseline.",
]


def _fmt(r: dict) -> str:
    return f"{r['mse_mean']:.2f} ± {r['mse_ci95']:.2f}"


def write_report(data: dict[str, Any], outcome: Outcome, plan: Plan, out_dir: Path, figures: list[Path],
                 command: str) -> Path:
    res = outcome.results
    exps = experiment_points(plan)
    lines = ["# gsrc-mav reproduce: Section V of Wu et al., IEEE TWC 2024", ""]
    quick_note = (" — QUICK: smoke-test sizes; the DQNs retrained here are undertrained and their sweep numbers "
                  "are not meaningful" if plan.quick else "")
    lines += [f"Command: `{command}`", "",
              f"Plan: {plan.runs} runs per point, {plan.episodes} training episodes per DQN retrained, "
              f"{plan.workers} worker processes{quick_note}.",
              f"Wall time: {outcome.wall_seconds:.0f} s.", ""]
    train_s = [r["train_seconds"] for d in res.values() for r in d.values() if "train_seconds" in r]
    eval_s = [r["eval_seconds"] for d in res.values() for r in d.values()]
    if train_s:
        per_ep = sum(train_s) / (len(train_s) * plan.episodes)
        full = Plan()
        fe = experiment_points(full)
        sweep_keys = {p.key for p in [*fe["k_sweep"], *fe["t_sweep"]]}
        n_train = len(DQN_SCHEMES) * len(sweep_keys) + len(fe["nobudget"])  # + GSRC on each budget: false queue
        n_eval = len(SCHEMES) * (len(sweep_keys) + len(fe["comparison"])) + 2 * len(fe["nobudget"])
        est = (n_train * full.episodes * per_ep + n_eval * full.runs * np.mean(eval_s) / plan.runs) / full.workers
        lines += [f"Measured cost: {per_ep * 1e3:.1f} ms per training episode ({len(train_s)} trainings), "
                  f"{np.mean(eval_s) / plan.runs * 1e3:.2f} ms per evaluated episode. Estimated time of the full run "
                  f"(`gsrc-mav reproduce` without --quick: {full.episodes} episodes, {full.runs} runs, "
                  f"{len(full.k_values)} K_max x {len(full.t_rep_values)} T_rep points, {full.workers} workers): "
                  f"about {est / 60:.0f} min on this machine.", ""]
    lines += ["## Fig. Comparison (c): MSE and reduction against TUCF", ""]
    for p in exps["comparison"]:
        d = res[p.key]
        nb = res.get(f"{p.key}-nobudget", {})
        lines += [f"### {p.key} trajectory", "",
                  "| scheme | MSE (m²) ± 95 % CI | ours vs TUCF | paper vs TUCF | tx/command | loss | DQN |",
                  "|---|---|---|---|---|---|---|"]
        for s in SCHEMES:
            red, ci = reduction(d[s], d["tucf"])
            paper = f"{PAPER_REDUCTIONS[s]:+.2f} %" if s in PAPER_REDUCTIONS else ("0 %" if s == "tucf" else "—")
            lines.append(f"| {LABELS[s]} | {_fmt(d[s])} | {red:+.2f} ± {ci:.2f} % | {paper} | "
                         f"{d[s]['avg_transmissions']:.3f} | {d[s]['loss_rate']:.3f} | {d[s].get('checkpoint', '')} |")
        for s, r in nb.items():
            red, ci = reduction(r, d["tucf"])
            lines.append(f"| {LABELS[s]}, budget: false | {_fmt(r)} | {red:+.2f} ± {ci:.2f} % | — | "
                         f"{r['avg_transmissions']:.3f} | {r['loss_rate']:.3f} | {r.get('checkpoint', '')} |")
        for s in (*SWAPS, FEEDBACK_PROACTIVE):
            if s in d:
                red, ci = reduction(d[s], d["tucf"])
                lines.append(f"| {EXTRA_LABELS[s]} | {_fmt(d[s])} | {red:+.2f} ± {ci:.2f} % | — | "
                             f"{d[s]['avg_transmissions']:.3f} | {d[s]['loss_rate']:.3f} | "
                             f"{d[s].get('checkpoint', '')} |")
        order = sorted(("tucf", "vaqom", "deeppro", "gsrc"), key=lambda s: d[s]["mse_mean"])
        paper_order = ["gsrc", "deeppro", "vaqom", "tucf"]
        verdict = "matches" if order == paper_order else "differs from"
        lines += ["", f"Our order (lowest MSE first): {' < '.join(LABELS[s] for s in order)} — {verdict} the paper's "
                      f"GSRC < DeepPro < VA-QOM < TUCF.", ""]
    lines += why_we_differ(res, exps)
    lines += ["## Fig. MSE_K_T (a): MSE against K_max, T_rep = " + f"{plan.t_rep_for_k:g} s", "",
              "| K_max | " + " | ".join(LABELS[s] for s in SCHEMES) + " |", "|---|" + "---|" * len(SCHEMES)]
    for k, p in zip(plan.k_values, exps["k_sweep"]):
        lines.append(f"| {k} | " + " | ".join(_fmt(res[p.key][s]) for s in SCHEMES) + " |")
    lines += ["", f"## Fig. MSE_K_T (b): MSE against T_rep, K_max = {plan.k_for_t_rep}", "",
              "| T_rep (s) | " + " | ".join(LABELS[s] for s in SCHEMES) + " |", "|---|" + "---|" * len(SCHEMES)]
    for t, p in zip(plan.t_rep_values, exps["t_sweep"]):
        lines.append(f"| {t:g} | " + " | ".join(_fmt(res[p.key][s]) for s in SCHEMES) + " |")
    lines += ["", "## Fig. Ave_MSE: average transmissions per C&C datum and MSE", "",
              "| K_max | " + " | ".join(f"{LABELS[s]} tx, MSE" for s in SCHEMES) + " |",
              "|---|" + "---|" * len(SCHEMES)]
    for k, p in zip(plan.k_values, exps["k_sweep"]):
        lines.append(f"| {k} | " + " | ".join(
            f"{res[p.key][s]['avg_transmissions']:.2f}, {res[p.key][s]['mse_mean']:.1f}" for s in SCHEMES) + " |")
    lines += ["", "## Trends the paper states, checked on our numbers", ""]
    lines += trend_checks(res, plan, exps)
    lines += ["", "## Every assumption we filled in", ""] + [f"- {a}" for a in ASSUMPTIONS]
    lines += ["", "## Files", ""] + [f"- `{p.name}`" for p in figures] + \
             ["- `results.csv`, `results.json`: every point and scheme", "- `error_over_time.csv`: Fig. Comparison (b)",
              "- `checkpoints/`: the DQNs trained by this run (weights + JSON)"]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _overlap(a: dict, b: dict) -> bool:
    return abs(a["mse_mean"] - b["mse_mean"]) <= a["mse_ci95"] + b["mse_ci95"]


def why_we_differ(res, exps) -> list[str]:
    """Our reading of the gaps to the paper, each tied to a number of this run (docs/design.md §3)."""
    out = ["## Where and why our numbers differ from the paper's", ""]
    for p in exps["comparison"]:
        d, nb = res[p.key], res.get(f"{p.key}-nobudget", {})
        va, _ = reduction(d["vaqom"], d["tucf"])
        line = (f"- {p.key}: VA-QOM {va:+.1f} % vs TUCF (paper −40.61 %). Our reading gives every command an "
                f"execution budget of T (docs/design.md §3: a command left in the queue is dropped after T), so the "
                f"queue rarely holds more than one command and VA-QOM's ranking has little to choose from; this is our "
                f"reading of the paper, not a tuning.")
        if "vaqom" in nb:
            line += (f" Under the other reading (`queue.budget: false`: commands stay queued, the head runs until the "
                     f"next re-rank) VA-QOM gets {_fmt(nb['vaqom'])} m² here, "
                     f"{reduction(nb['vaqom'], d['tucf'])[0]:+.1f} % vs TUCF.")
        out.append(line)
        tie = _overlap(d["gsrc"], d["deeppro"])
        line = (f"- {p.key}: GSRC {_fmt(d['gsrc'])} vs DeepPro {_fmt(d['deeppro'])} m²"
                + (" (equal within the CIs)" if tie else "") + ". GSRC is a DQN over VA-QOM's queue, DeepPro one "
                "over TUCF's; each is trained on its own queue. A command younger than T has SI = 1 (Eq. 22) and "
                "outranks every older one, and with budget T a lost command leaves both queues to hover after the "
                "previous command's T, so VA-QOM mostly acts as the latest-wins queue.")
        if all(k in d for k in SWAPS):
            # GSRC vs GSRC's policy on the latest queue: the queue's part; vs DeepPro's policy on VA-QOM: the policy's.
            queue_part = abs(d["gsrc"]["mse_mean"] - d["deeppro@gsrc"]["mse_mean"])
            policy_part = abs(d["gsrc"]["mse_mean"] - d["gsrc@deeppro"]["mse_mean"])
            big, small = ("the policies", "the queues") if policy_part > queue_part else ("the queues", "the policies")
            line += (f" Swapping policies measures it: GSRC's policy on the latest queue gets "
                     f"{_fmt(d['deeppro@gsrc'])} m², DeepPro's on VA-QOM's queue {_fmt(d['gsrc@deeppro'])} m²"
                     + (", all within the CIs of each other: no part can be told apart at these runs." if tie and
                        _overlap(d["gsrc"], d["deeppro@gsrc"]) and _overlap(d["gsrc"], d["gsrc@deeppro"]) else
                        f", so the gap is mostly {big}, not {small}."))
        out.append(line)
        fb = d["feedback"]
        out.append(f"- {p.key}: the feedback baseline (single transmission, beyond the paper) gets {_fmt(fb)} m² "
                   f"against DeepPro's {_fmt(d['deeppro'])}: " +
                   ("the closed loop beats the paper-state DQN even without repetitions." if
                    fb["mse_mean"] < d["deeppro"]["mse_mean"] else
                    "the DQN's K_max repetitions (loss rate "
                    f"{d['deeppro']['loss_rate']:.3f} vs {fb['loss_rate']:.3f}) outweigh feedback's closed loop.")
                   + (f" Over the same proactive link (K_max repetitions) feedback gets {_fmt(d[FEEDBACK_PROACTIVE])} "
                      f"m²." if FEEDBACK_PROACTIVE in d else ""))
    out += ["- The DQN's state is the paper's (x, y, z, t): it never sees the target, so it must learn the trajectory "
            "as a function of time; on a 1 000 m/s action grid (1 m per TTI) that costs metres of error the "
            "closed-loop feedback generator does not have. The paper gives its MSEs only as plots (its text states "
            "the reductions), and its channel constants, trajectories and DQN sizes are not given (see the assumptions "
            "below), so only the ordering and the rough size of the reductions are comparable.", ""]
    return out


def trend_checks(res, plan: Plan, exps) -> list[str]:
    out = []
    for s in SCHEMES:
        ks = [res[p.key][s]["mse_mean"] for p in exps["k_sweep"]]
        ts = [res[p.key][s]["mse_mean"] for p in exps["t_sweep"]]
        falls = all(b <= a for a, b in zip(ks, ks[1:]))
        rises = all(b >= a for a, b in zip(ts, ts[1:]))
        out.append(f"- {LABELS[s]}: MSE {'falls' if falls else 'does not fall monotonically'} with K_max "
                   f"({', '.join(f'{v:.1f}' for v in ks)}); {'rises' if rises else 'does not rise monotonically'} "
                   f"with T_rep ({', '.join(f'{v:.1f}' for v in ts)}).")
    lowest = []
    for p in [*exps["k_sweep"], *exps["t_sweep"]]:
        best = min(("tucf", "vaqom", "deeppro", "gsrc"), key=lambda s: res[p.key][s]["mse_mean"])
        lowest.append(best == "gsrc")
    out.append(f"- GSRC lowest of the paper's four at {sum(lowest)} of {len(lowest)} sweep points (paper: all).")
    return out


def reproduce(plan: Plan, out_dir: Path, command: str, base: str = "paper", base_overrides: tuple[str, ...] = (),
              progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    outcome = run_all(plan, out_dir, base, base_overrides, progress)
    data = write_numbers(outcome, plan, out_dir)
    figures = draw_figures(outcome, plan, out_dir)
    report = write_report(data, outcome, plan, out_dir, figures, command)
    return {"out": str(out_dir), "report": str(report), "figures": [str(p) for p in figures],
            "wall_seconds": outcome.wall_seconds, "cpus": os.cpu_count()}
