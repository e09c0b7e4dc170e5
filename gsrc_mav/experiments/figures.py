"""The figures of Section V (matplotlib, Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .aggregate import reduction
from .plan import LABELS, PAPER_REDUCTIONS, SCHEMES, Plan, Point, describe, experiment_points

STYLES = {"tucf": "C3", "vaqom": "C1", "deeppro": "C2", "gsrc": "C0", "feedback": "C7"}


LINES = {"tucf": "-", "vaqom": "--", "deeppro": "-", "gsrc": "--", "feedback": ":"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _seeds_note(plan: Plan) -> str:
    return (f"DQNs: mean over training {plan.seeds_note()}, {plan.episodes} episodes and "
            f"{plan.dqn_runs or plan.runs} runs each; {plan.runs} runs otherwise; "
            f"bars and bands: 95 % CI incl. training variance" + (" (QUICK sizes)" if plan.quick else ""))


def draw_comparison(d: dict[str, dict], point: Point, plan: Plan, base_overrides, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.8))
    line = point.scenario(base_overrides).trajectory.kind == "line"
    if line:
        # On the line every track lies on the target line: the lag along it is what differs.
        for s in SCHEMES:
            ax[0].plot(1e3 * np.asarray(d[s]["error_times"]), d[s]["lag"], color=STYLES[s], ls=LINES[s],
                       label=LABELS[s])
        ax[0].axhline(0, color="k", lw=1.5, ls="--", label="target")
        ax[0].set(title="(a) along-track lag behind the target (run 0)", xlabel="t (ms)", ylabel="lag (m)")
    else:
        tgt = np.asarray(d["tucf"]["target"])
        ax[0].plot(tgt[:, 0], tgt[:, 1], "k--", lw=2, label="target")
        ax[0].plot(*tgt[-1], "k*", ms=12)
        for s in SCHEMES:
            tr = np.asarray(d[s]["track"])
            ax[0].plot(tr[:, 0], tr[:, 1], color=STYLES[s], ls=LINES[s], lw=1.2, label=LABELS[s])
            ax[0].plot(*tr[-1], "o", color=STYLES[s], ms=7, mec="k")
        ax[0].set(title="(a) trajectories (run 0; markers: end points)", xlabel="x (m)", ylabel="y (m)")
    for s in SCHEMES:
        t = 1e3 * np.asarray(d[s]["error_times"])
        m, c = np.asarray(d[s]["error_mean"]), np.asarray(d[s]["error_ci95"])
        ax[1].plot(t, m, color=STYLES[s], ls=LINES[s], label=LABELS[s])
        ax[1].fill_between(t, np.maximum(m - c, 1e-3), m + c, color=STYLES[s], alpha=0.25, lw=0)
    ax[1].set(title=f"(b) mean error over the first {d['tucf']['error_runs']} runs, 95 % CI bands", xlabel="t (ms)",
              ylabel="||p(t) - g(t)|| (m)", yscale="log")
    ms = [d[s]["mse_mean"] for s in SCHEMES]
    ax[2].bar(range(len(SCHEMES)), ms, yerr=[d[s]["mse_ci95"] for s in SCHEMES], color=[STYLES[s] for s in SCHEMES],
              capsize=4)
    tucf = d["tucf"]["mse_mean"]
    paper = [(i, tucf * (1 + PAPER_REDUCTIONS[s] / 100)) for i, s in enumerate(SCHEMES) if s in PAPER_REDUCTIONS]
    ax[2].plot([i for i, _ in paper], [v for _, v in paper], "kD", ms=8, label="paper's reduction on our TUCF")
    for i, s in enumerate(SCHEMES):
        if s != "tucf":
            ax[2].annotate(f"{reduction(d[s], d['tucf'])[0]:+.1f} %", (i, ms[i]), textcoords="offset points",
                           xytext=(0, 4), ha="center", fontsize=8)
    ax[2].set_xticks(range(len(SCHEMES)), [LABELS[s] for s in SCHEMES], rotation=20)
    ax[2].set(title="(c) MSE (Eq. 9) and reduction vs TUCF", ylabel="MSE (m$^2$), ours ± 95 % CI", yscale="log")
    ax[2].legend(fontsize=8)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"Fig. Comparison — {describe(point, base_overrides)}\n{_seeds_note(plan)}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_figures(res, plan: Plan, out_dir: Path, base_overrides: tuple[str, ...] = ()) -> list[Path]:
    plt = _plt()
    exps = experiment_points(plan)
    paths = [draw_comparison(res[p.key], p, plan, base_overrides, out_dir / f"fig_comparison_{p.key}.png")
             for p in exps["comparison"]]
    k_desc = describe(exps["k_sweep"][0], base_overrides).split(", TUCF/VA-QOM")[0]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.8))
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ax[0].errorbar(plan.k_values, [r["mse_mean"] for r in ks], yerr=[r["mse_ci95"] for r in ks], marker="o",
                       color=STYLES[s], ls=LINES[s], label=LABELS[s], capsize=3)
        ts = [res[p.key][s] for p in exps["t_sweep"]]
        ax[1].errorbar([1e6 * t for t in plan.t_rep_values], [r["mse_mean"] for r in ts],
                       yerr=[r["mse_ci95"] for r in ts], marker="o", color=STYLES[s], ls=LINES[s], label=LABELS[s],
                       capsize=3)
    ax[0].set_xticks(list(plan.k_values))
    ax[0].set(title=f"(a) T_rep = {plan.t_rep_for_k:g} s", xlabel="K_max", ylabel="MSE (m$^2$)", yscale="log")
    ax[1].set(title=f"(b) K_max = {plan.k_for_t_rep}", xlabel="T_rep (µs)", ylabel="MSE (m$^2$)", yscale="log")
    ax[0].legend(fontsize=8)
    fig.suptitle(f"Fig. MSE_K_T — {k_desc}, every scheme proactive\n{_seeds_note(plan)}", fontsize=10)
    fig.tight_layout()
    paths.append(out_dir / "fig_mse_k_t.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7.5, 5))
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ax.errorbar([r["avg_transmissions"] for r in ks], [r["mse_mean"] for r in ks],
                    yerr=[r["mse_ci95"] for r in ks], marker="o", color=STYLES[s], ls=LINES[s], label=LABELS[s],
                    capsize=3)
    ax.set(title=f"Fig. Ave_MSE — K_max = {', '.join(map(str, plan.k_values))}\n{k_desc}",
           xlabel="average transmissions per C&C datum", ylabel="MSE (m$^2$), 95 % CI incl. training",
           yscale="log")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "fig_ave_mse.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
