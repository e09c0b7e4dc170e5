"""The numbers (results.csv, results.json, error_over_time.csv) and report.md.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..rl.config import DEFAULT_PRESET, OBSERVATIONS, DqnConfig, preset
from .aggregate import (
    CURVES,
    SPREAD_FLOOR_M2,
    _tucf_of,
    below,
    lowest_verdict,
    reduction,
    seed_spread,
    trend_verdict,
    within_floor,
)
from .jobs import same_trainings, training_groups
from .plan import (
    DQN_SCHEMES,
    EXTRA_LABELS,
    FEEDBACK_PROACTIVE,
    LABELS,
    PAPER_FOUR,
    PAPER_REDUCTIONS,
    SCHEMES,
    SWAPS,
    TRACK_RUNS,
    Plan,
    _all_points,
    describe,
    experiment_points,
    reproduce_jobs,
    trained_episodes,
)


def trend_checks(res, plan: Plan, exps) -> list[str]:
    out = ["Each claim is tested on the 95 % CIs that include training variance (docs/reproduction.md): a trend is "
           "held when the first and last points differ beyond their CIs and no step reverses beyond its CIs.", ""]
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ts = [res[p.key][s] for p in exps["t_sweep"]]
        k_ok, k_txt = trend_verdict([r["mse_mean"] for r in ks], [r["mse_ci95"] for r in ks], -1)
        t_ok, t_txt = trend_verdict([r["mse_mean"] for r in ts], [r["mse_ci95"] for r in ts], +1)
        out.append(f"- {LABELS[s]}: MSE falls with K_max — {k_txt} ({', '.join(fmt_mse(r) for r in ks)}); rises with "
                   f"T_rep — {t_txt} ({', '.join(fmt_mse(r) for r in ts)}).")
    sweep = list({p.key: p for p in [*exps["k_sweep"], *exps["t_sweep"]]}.values())
    verdicts = {p.key: lowest_verdict(res[p.key]) for p in sweep}
    held = all(v in ("lowest", "lowest within CIs") for v in verdicts.values())
    out.append(f"- GSRC lowest of the paper's four at every sweep point — {'held' if held else 'not held'}: "
               + ", ".join(f"{k}: {v}" for k, v in verdicts.items()) + ".")
    return out


def seed_failures(res, exps) -> list[str]:
    """The training seeds whose policy did worse than TUCF at its point, which is what a wide training CI means,
    then every DQN point's seed spread.

    A seed's MSE above TUCF's (the paper's baseline, same draws) is a policy that did not learn within the
    budget; the median over seeds, beside the mean, shows how much the mean rests on such seeds. The spread is the
    worst seed's MSE over the best's (1: every seed flies alike)."""
    rows, spread, beyond = [], [], []
    entries = 0
    for p in _all_points(exps):
        tucf = _tucf_of(res, p.key)["mse_mean"]
        cells = []
        for s in DQN_SCHEMES:
            r = res[p.key].get(s)
            if not r or not r.get("per_seed"):
                cells.append("—")
                continue
            worst, best, ratio = seed_spread(r)
            entries += 1
            within = within_floor([x["mse_mean"] for x in r["per_seed"]])
            if not within:
                beyond.append(f"{p.key} {LABELS[s]} ({ratio:.2f}, {len(r['per_seed'])} seeds)")
            cells.append(f"{worst['mse_mean']:.2f} (seed {worst['seed']}) / {best['mse_mean']:.2f} "
                         f"(seed {best['seed']}) = {ratio:.2f}" + ("" if within else " (beyond the floor)"))
            bad = [f"{x['seed']} ({x['mse_mean']:.0f})" for x in r["per_seed"] if x["mse_mean"] > tucf]
            if bad:
                median = float(np.median([x["mse_mean"] for x in r["per_seed"]]))
                rows.append(f"| {p.key} | {LABELS[s]} | {r['mse_mean']:.2f} | {median:.2f} | {', '.join(bad)} "
                            f"of {len(r['per_seed'])} (TUCF {tucf:.2f}) |")
        if any(c != "—" for c in cells):
            spread.append(f"| {p.key} | " + " | ".join(cells) + " |")
    if not spread:
        return ["No DQN point was trained.", ""]
    out = (["Seeds scoring above TUCF at their point: none.", ""] if not rows else
           ["A seed whose greedy policy scores above TUCF at the same point (same draws) did not learn within the "
            "training budget; the median over seeds is beside the mean.", "",
            "| point | scheme | mean | median | seeds above TUCF (their MSE, m²) |", "|---|---|---|---|---|",
            *rows, ""])
    floor = (f"The aim (docs/deeppro.md): every seed within max(2 x best, best + {SPREAD_FLOOR_M2:g} m²); met at "
             f"{entries - len(beyond)} of {entries} DQN entries" + (f"; beyond it: {', '.join(beyond)}." if beyond
                                                                   else "."))
    return out + ["Seed spread: the worst training seed's MSE over the best's at each DQN point (m², same draws).",
                  "", "| point | " + " | ".join(f"{LABELS[s]} worst / best" for s in DQN_SCHEMES) + " |",
                  "|---|" + "---|" * len(DQN_SCHEMES), *spread, "", floor, ""]


def write_numbers(res, plan: Plan, out_dir: Path, wall_seconds: float, executor: str,
                  jobs: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    exps = experiment_points(plan)
    rows = []
    for p in _all_points(exps):
        base = _tucf_of(res, p.key)
        for s, r in res[p.key].items():
            red, red_ci = reduction(r, base)
            rows.append({"point": p.key, "scenario": p.base, "overrides": " ".join(p.overrides), "scheme": s,
                         "digest": r["digest"], "seeds_trained": " ".join(map(str, r["seeds_trained"])),
                         "mse_mean": r["mse_mean"], "mse_ci95": r["mse_ci95"], "mse_ci95_eval": r["mse_ci95_eval"],
                         "mse_ci95_training": r["mse_ci95_training"], "reduction_vs_tucf_pct": red,
                         "reduction_ci95_pct": red_ci, "avg_transmissions": r["avg_transmissions"],
                         "loss_rate": r["loss_rate"], "aoi_mean_s": r["aoi_mean"], "runs": r["runs"],
                         "seconds": r["seconds"], "train_seconds": r.get("train_seconds", "")})
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(out_dir / "error_over_time.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point", "scheme", "t_s", "mean_error_m", "ci95_m"])
        for p in exps["comparison"]:
            for s, r in res[p.key].items():
                for t, e, c in zip(r.get("error_times", ()), r.get("error_mean", ()), r.get("error_ci95", ())):
                    w.writerow([p.key, s, f"{t:.6g}", f"{e:.6g}", f"{c:.6g}"])
    slim = {pk: {s: {k: v for k, v in r.items() if k not in CURVES} for s, r in d.items()} for pk, d in res.items()}
    data = {"plan": plan.to_dict(), "executor": executor, "wall_seconds": wall_seconds, "rows": rows, "points": slim,
            "jobs": jobs or []}
    (out_dir / "results.json").write_text(json.dumps(data, indent=1) + "\n")
    return data


ASSUMPTIONS = [
    "Channel constants the paper omits (docs/design.md §3): Al-Hourani urban a = 9.61, b = 0.16, eta_LoS = 1 dB, "
    "eta_NLoS = 20 dB; path-loss exponent alpha = 2; bandwidth B (sets t_CC of Eq. 4): 1 MHz in `paper`, the "
    "calibrated value in `paper-fit`; BS at (0, 0, 0).",
    "Path loss read as a loss: SNR = P |beta|^2 / (PL sigma^2); LoS state and Rayleigh fading drawn per transmission.",
    "Default link for DeepPro and GSRC: K_max = 3, T_rep = 5e-5 s. In Fig. Comparison TUCF and VA-QOM transmit once "
    "in `paper`; in `paper-fit` they use the link the calibration chose (see its figure titles).",
    "In Figs. MSE_K_T and Ave_MSE every scheme (TUCF and VA-QOM included) uses the same K_max and T_rep.",
    "ACKs return on an ideal uplink with zero delay; the UAV reports p_i at every TTI end (ideal uplink).",
    "TUCF's latest queue: a decoded command replaces the executing one and runs for T from its arrival, then hover.",
    "VA-QOM budget reading: each command executes for at most T, then leaves the queue (budget: true, default); "
    "budget: false is reported beside it.",
    "Trajectories: line g_i = p_0 + i T (3000, 2000, 0); random = per-step velocity uniform over V^X x V^Y, seed 7, "
    "reflected into the disk R = 500 m. The paper's own trajectories are not published.",
    "The sweeps run on the line trajectory of the `paper` scenario.",
    "{state}",  # the state the preset's DQNs see (_dqn_state)
    "{dqn}",    # written from the configuration train_policy uses (_dqn_sizes)
    "Training: DeepPro and GSRC are retrained at every point (comparison and sweeps) with every training seed of the "
    "plan; all seeds are evaluated on the same channel draws as the fixed schemes (eval seed of the plan).",
    "CIs: evaluation CI = Student's t over runs (mean over seeds for a DQN); training CI = Student's t over the seeds' "
    "MSEs; the CI shown is sqrt(training^2 + evaluation^2). Reduction CIs: delta method on the two means treated as "
    "independent (the runs share channel draws, so this is conservative).",
    "Fig. Comparison (a, b): the curves are over the first {track} runs, their errors at Eq. 9's samples recorded "
    "by the array engine, and run 0's track is flown again by the event engine (every number of the tables is the "
    "array engine's, over all runs); a DQN's training seeds share those runs out (seed k of n "
    "flies the k-th of n shares), so its curve covers the same draws as TUCF's and its band is Student's t over "
    "them; run 0's track is the first seed's. No other point has curves.",
    "feedback (beyond the paper): m_i = (g_i - p_{i-1}) / T clipped to the velocity range, a closed-loop baseline.",
]


def _selection(c) -> str:
    if not c.select_every:
        return ""
    return (f", the greedy policy scored {c.select_every} times on {c.select_runs} validation runs (seeds disjoint "
            "from the evaluation draws) and the best kept")


UNCAPPED = 10**6    # a budget above every preset's cap: the preset's configuration shows its own


def _config(name: str):
    """The configuration train_policy uses for preset ``name`` (its own cap, if any, as its episodes)."""
    return preset(name, UNCAPPED)


def _dqn_state(observation: str) -> str:
    """The DQN-state line of the assumptions, for the state (``observation``) the preset's DQNs see."""
    relative = observation != "paper"
    return ("DQN state S_i = (x, y, z, t) normalised: (p - p_0) / (v_max N_TTI T) and t / (N_TTI T)"
            + ("; with it (beyond the paper's S_i) the next waypoint relative to the UAV, (g_i - p_{i-1}) / (v_max T)"
               " (the relative state; the BS knows g_i)" if relative else "")
            + ("; and the planned command g_i - g_{i-1} over v_max T" if observation == "relative-plan" else "")
            + ("; and the displacement the UAV's queue still holds at t_{i-1} (velocity x remaining budget, summed) "
               "over v_max T" if observation == "relative-queue" else "")
            + ("; and m_{i-1} T, the command the BS sent last, over v_max T" if observation == "relative-last"
               else "")
            + "; reward Eq. 11 scaled by 1 / (v_max T) for learning (the greedy policy does not change).")


def _dqn_sizes(name: str = DEFAULT_PRESET) -> str:
    """The DQN line of the assumptions, from the configuration train_policy uses."""
    c = _config(name)
    inputs = f"{OBSERVATIONS[c.observation]}" + (
        "" if c.observation == "paper" else " (the relative state S_i, g_i - p_{i-1}"
        + (", m_{i-1} T" if c.observation == "relative-last" else "") + ": beyond the paper)")
    norm = ", LayerNorm without affine parameters before each hidden ReLU" if c.layer_norm else ""
    head = ("one output per action" if c.head == "joint" else
            "V and one advantage per value of each action axis, Q = V + the axes' advantages less their means "
            "(the branched head, beyond the paper)")
    gamma_note = "paper" if c.gamma == DqnConfig().gamma else "paper: 0.1; ours, docs/deeppro.md"
    return (f"DQN sizes the paper omits (ours): Q-network {inputs} -> {' -> '.join(map(str, c.hidden))} -> {head} "
            f"(ReLU{norm}), "
            f"replay memory {c.memory_size:,}, learning starts after {c.learning_starts:,} "
            f"transitions, N_theta = {c.target_every} episodes, epsilon linear from {c.epsilon_start:g} to "
            f"{c.epsilon_end:g} over the first {c.exploration_fraction:.0%} of the transitions, "
            f"{'squared TD loss (Eq. 12)' if c.loss == 'mse' else f'Huber TD loss (delta {c.huber_delta:g})'}"
            f"{', Double DQN target' if c.double_dqn else ''}, gamma {c.gamma:g} ({gamma_note})"
            f"{f', at most {c.episodes:,} episodes' if c.episodes < UNCAPPED else ''}"
            f"{_selection(c)}"
            f". Preset `{name}`, over vectorised environments (episodes below "
            f"{c.num_envs}: that many): {c.num_envs} episodes side by side, {c.gradient_steps} gradient steps of "
            f"{c.batch_size} transitions per TTI of all {c.num_envs} (one per "
            f"{c.num_envs * c.train_frequency / c.gradient_steps:g} transitions, Alg. 2: one per transition), "
            f"RMSprop lr {c.learning_rate:g} (paper: 1e-4, for a batch of 64; docs/deeppro.md)"
            + ("; a point's seeds train in one program, each seed's training the one it would be alone."
               if c.num_envs > 1 else "."))


def _track_runs(plan: Plan) -> int:
    return min(plan.runs, TRACK_RUNS)   # a DQN's seeds: min(dqn_runs, TRACK_RUNS) in all


def fmt_mse(r: dict) -> str:
    """An entry's MSE as the report prints it: mean ± 95 % CI (training variance included)."""
    return f"{r['mse_mean']:.2f} ± {r['mse_ci95']:.2f}"


def _fmt2(r: dict) -> str:
    return (f"{r['mse_mean']:.2f} ± {r['mse_ci95']:.2f} (eval ± {r['mse_ci95_eval']:.2f})" if r["seeds_trained"]
            else fmt_mse(r))


def cost(jobs: list[dict[str, Any]]) -> dict[str, float]:
    """What the jobs measured of themselves, in core-seconds: per training (and per training episode), per
    evaluated run (of the fixed schemes and of the DQNs apart)."""
    # A job that repeats another's training (same_as) ran nothing: it is neither a training nor evaluated runs.
    jobs = [j for j in jobs if "same_as" not in j]
    trained = [j for j in jobs if j["train_seed"] is not None]
    fixed = [j for j in jobs if j["train_seed"] is None]
    per_run = lambda js: (sum(j["eval_seconds"] for j in js) / max(sum(j["runs_evaluated"] for j in js), 1))
    return {"trainings": len(trained), "train_seconds": sum(j["train_seconds"] for j in trained),
            "per_training": sum(j["train_seconds"] for j in trained) / max(len(trained), 1),
            "per_episode": sum(j["train_seconds"] for j in trained) / max(sum(j["episodes"] for j in trained), 1),
            "evaluated_runs": sum(j["runs_evaluated"] for j in jobs),
            "eval_seconds": sum(j["eval_seconds"] for j in jobs), "per_run": per_run(jobs),
            "per_run_fixed": per_run(fixed), "per_run_dqn": per_run(trained)}


def _cost_lines(data: dict[str, Any], plan: Plan) -> list[str]:
    jobs = data.get("jobs") or []
    if not jobs:
        return []
    c = cost(jobs)
    full = Plan()
    full_jobs = reproduce_jobs(full)
    # The full run at these costs: every training scaled by its episodes, every evaluation by its runs.
    repeated = same_trainings(full_jobs, training_groups(full_jobs))
    cpu = sum(full.episodes * c["per_episode"] * (j.train_seed is not None)
              + j.runs * (c["per_run_dqn"] if j.train_seed is not None else c["per_run_fixed"]) * (1 + j.swap)
              for i, j in enumerate(full_jobs) if i not in repeated)
    # every backend a training's steps ran on (results written before the list name one, "step_backend")
    backends = sorted({b["backend"] for j in jobs for b in j.get("step_backends") or []}
                      | {j["step_backend"] for j in jobs if j.get("step_backend")})
    steps = f", gradient steps {' and '.join(backends)}" if backends else ""
    # The SIMD paths the trainings ran on: the same seed trains to another network on another path.
    paths = sorted({f"numpy {p['numpy']} / torch {p['torch']}" for j in jobs if (p := j.get("cpu_path"))})
    steps += f", CPU path {' and '.join(paths)}" if paths else ""
    same = sorted({(j["point"], j["same_as"]) for j in jobs if "same_as" in j})
    repeats = "".join(f" ({p}'s DQNs are {o}'s: the same trainings on the same draws, run once)" for p, o in same)
    return [f"Measured by the jobs (core-seconds): {c['trainings']} trainings{repeats}, {c['per_training']:.1f} s per "
            f"training ({c['per_episode'] * 1e3:.1f} ms per episode{steps}); {c['evaluated_runs']} evaluated runs, "
            f"{c['per_run'] * 1e3:.2f} ms per evaluated run ({c['per_run_fixed'] * 1e3:.2f} ms for the fixed "
            f"schemes, {c['per_run_dqn'] * 1e3:.2f} ms for the DQNs); {c['train_seconds']:.0f} s training and "
            f"{c['eval_seconds']:.0f} s evaluating in all, in {data['wall_seconds']:.0f} s of wall time. "
            f"The full run (`gsrc-mav reproduce` without --quick: {len(full_jobs)} jobs, {full.episodes} episodes x "
            f"{len(full.train_seeds)} seeds per DQN point, {full.runs} runs) needs about {cpu / 3600:.1f} CPU-hours "
            f"at these costs: {cpu / 3600 / 2:.1f} h on 2 cores, {cpu / 3600 / 64:.2f} h on a 64-CPU Ray cluster.", ""]


def write_report(data: dict[str, Any], res, plan: Plan, out_dir: Path, figures: list[Path], command: str,
                 base_overrides: tuple[str, ...] = ()) -> Path:
    exps = experiment_points(plan)
    comp = {p.key: p for p in exps["comparison"]}
    lines = ["# gsrc-mav reproduce: Section V of Wu et al., IEEE TWC 2024", ""]
    quick_note = (" — QUICK: smoke-test sizes; the DQNs are undertrained and their numbers are not meaningful"
                  if plan.quick else "")
    lines += [f"Command: `{command}`", "",
              f"Plan: {plan.runs} runs per point; DeepPro and GSRC trained at every point with "
              f"{plan.seeds_note()}, {trained_episodes(plan.preset, plan.episodes)} episodes each "
              f"(DQN preset `{plan.preset}`); "
              f"executor: {data['executor']}"
              f"{quick_note}.", f"Wall time: {data['wall_seconds']:.0f} s.", ""]
    lines += _cost_lines(data, plan)
    lines += ["## Fig. Comparison (c): reductions against TUCF, `paper` and `paper-fit` side by side", "",
              "Mean over training seeds; ± is the 95 % CI including training variance.", ""]
    kinds = [k for k in ("line", "random") if k in comp]
    head = ["scheme", "paper"]
    cols = [(k, k) for k in kinds] + [(f"fit-{k}", f"fit-{k}") for k in kinds if f"fit-{k}" in comp]
    head += [f"`{comp[c].base}` {comp[c].scenario(base_overrides).trajectory.kind}" for c, _ in cols]
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for s in ("vaqom", "deeppro", "gsrc"):
        cells = [LABELS[s], f"{PAPER_REDUCTIONS[s]:+.2f} %"]
        for c, _ in cols:
            red, ci = reduction(res[c][s], res[c]["tucf"])
            cells.append(f"{red:+.2f} ± {ci:.2f} %")
        lines.append("| " + " | ".join(cells) + " |")
    dist = []
    for c, _ in cols:
        diffs = [reduction(res[c][s], res[c]["tucf"])[0] - PAPER_REDUCTIONS[s] for s in PAPER_REDUCTIONS]
        dist.append(f"{c}: {max(abs(x) for x in diffs):.1f} pp")
    lines += ["", "Distance to the paper (largest of the three differences, percentage points): " + ", ".join(dist)
              + ".", ""]
    for key, p in comp.items():
        d = res[key]
        nb = res.get(f"{key}-nobudget", {})
        lines += [f"### {key}: {describe(p, base_overrides)}", "",
                  "| scheme | MSE (m²) ± 95 % CI (evaluation CI) | ours vs TUCF | paper vs TUCF | tx/command | loss | "
                  "seeds |", "|---|---|---|---|---|---|---|"]
        for s in SCHEMES:
            red, ci = reduction(d[s], d["tucf"])
            paper = f"{PAPER_REDUCTIONS[s]:+.2f} %" if s in PAPER_REDUCTIONS else ("0 %" if s == "tucf" else "—")
            lines.append(f"| {LABELS[s]} | {_fmt2(d[s])} | {red:+.2f} ± {ci:.2f} % | {paper} | "
                         f"{d[s]['avg_transmissions']:.3f} | {d[s]['loss_rate']:.3f} | "
                         f"{len(d[s]['seeds_trained']) or '—'} |")
        for s, r in nb.items():
            red, ci = reduction(r, d["tucf"])
            lines.append(f"| {LABELS[s]}, budget: false | {_fmt2(r)} | {red:+.2f} ± {ci:.2f} % | — | "
                         f"{r['avg_transmissions']:.3f} | {r['loss_rate']:.3f} | {len(r['seeds_trained']) or '—'} |")
        for s in (*SWAPS, FEEDBACK_PROACTIVE):
            if s in d:
                red, ci = reduction(d[s], d["tucf"])
                lines.append(f"| {EXTRA_LABELS[s]} | {_fmt2(d[s])} | {red:+.2f} ± {ci:.2f} % | — | "
                             f"{d[s]['avg_transmissions']:.3f} | {d[s]['loss_rate']:.3f} | "
                             f"{len(d[s]['seeds_trained']) or '—'} |")
        order = sorted(PAPER_FOUR, key=lambda s: d[s]["mse_mean"])
        verdict = "matches" if order == ["gsrc", "deeppro", "vaqom", "tucf"] else "differs from"
        lines += ["", f"Our order (lowest mean MSE first): {' < '.join(LABELS[s] for s in order)} — {verdict} the "
                      f"paper's GSRC < DeepPro < VA-QOM < TUCF; GSRC among the four: {lowest_verdict(d)}.", ""]
    observation = _config(plan.preset).observation
    lines += why_we_differ(res, exps, observation)
    lines += ["## Fig. MSE_K_T (a): MSE against K_max, T_rep = " + f"{plan.t_rep_for_k:g} s", "",
              "| K_max | " + " | ".join(LABELS[s] for s in SCHEMES) + " |", "|---|" + "---|" * len(SCHEMES)]
    for k, p in zip(plan.k_values, exps["k_sweep"]):
        lines.append(f"| {k} | " + " | ".join(_fmt2(res[p.key][s]) for s in SCHEMES) + " |")
    lines += ["", f"## Fig. MSE_K_T (b): MSE against T_rep, K_max = {plan.k_for_t_rep}", "",
              "| T_rep (s) | " + " | ".join(LABELS[s] for s in SCHEMES) + " |", "|---|" + "---|" * len(SCHEMES)]
    for t, p in zip(plan.t_rep_values, exps["t_sweep"]):
        lines.append(f"| {t:g} | " + " | ".join(_fmt2(res[p.key][s]) for s in SCHEMES) + " |")
    lines += ["", "## Fig. Ave_MSE: average transmissions per C&C datum and MSE", "",
              "| K_max | " + " | ".join(f"{LABELS[s]} tx, MSE" for s in SCHEMES) + " |",
              "|---|" + "---|" * len(SCHEMES)]
    for k, p in zip(plan.k_values, exps["k_sweep"]):
        lines.append(f"| {k} | " + " | ".join(f"{res[p.key][s]['avg_transmissions']:.2f}, {fmt_mse(res[p.key][s])}"
                                             for s in SCHEMES) + " |")
    lines += ["", "## Trends the paper states, tested on our CIs", ""]
    lines += trend_checks(res, plan, exps)
    lines += ["", "## Training seeds that did not learn", ""]
    lines += seed_failures(res, exps)
    filled = {"{dqn}": _dqn_sizes(plan.preset), "{state}": _dqn_state(observation)}
    lines += ["", "## Every assumption we filled in", ""] + [
        f"- {filled.get(a, a).replace('{track}', str(_track_runs(plan)))}" for a in ASSUMPTIONS]
    lines += ["", "## Files", ""] + [f"- `{p.name}`" for p in figures] + \
             ["- `results.csv`, `results.json`: every point and scheme (digest, seeds, MSE, both CIs, seconds)",
              f"- `error_over_time.csv`: Fig. Comparison (b) with its CI (the schemes drawn, the first "
              f"{_track_runs(plan)} runs)", "- `checkpoints/`: every DQN trained by this "
              "run, one per point, scheme and seed (weights + JSON)"]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _overlap(a: dict, b: dict) -> bool:
    return not below(a, b) and not below(b, a)


def _state_reading(observation: str) -> str:
    """The last reading of why_we_differ: what the DQNs' state lets them learn."""
    if observation != "paper":
        state = ("- The DQNs see the relative state, S_i and g_i - p_{i-1} (beyond the paper's S_i = (x, y, z, t); the "
                 "BS knows g_i): the good action is nearly a function of their input, so where TUCF leaves much to "
                 "gain they can beat the paper's reductions. "
                 + ("They see m_{i-1} T too, the command the BS sent last: a command reaches the UAV up to "
                    "several TTIs after it is sent, and the one in flight decides where the UAV goes next. "
                    if observation == "relative-last" else ""))
    else:
        state = ("- The DQN's state is the paper's (x, y, z, t): it never sees the target, so it must learn the "
                 "trajectory as a function of time. ")
    return (state + "The paper gives its MSEs only as plots (its text states the reductions), and its channel "
            "constants, trajectories and DQN sizes are not given, so `paper-fit` fits only what it omits.")


def why_we_differ(res, exps, observation: str) -> list[str]:
    """Our reading of the gaps to the paper, each tied to a number of this run (docs/design.md §3)."""
    out = ["## Where and why our numbers differ from the paper's", ""]
    for p in exps["comparison"]:
        if p.base != "paper":
            continue
        d, nb = res[p.key], res.get(f"{p.key}-nobudget", {})
        va, _ = reduction(d["vaqom"], d["tucf"])
        line = (f"- {p.key}: VA-QOM {va:+.1f} % vs TUCF (paper −40.61 %). At B = 1 MHz t_CC ≈ 0.19 ms ≪ T, and our "
                f"reading gives every command an execution budget of T (docs/design.md §3), so the queue rarely holds "
                f"a real choice; the calibration measures how this changes with B (docs/reproduce-calibration).")
        if "vaqom" in nb:
            line += (f" Under the other budget reading (`queue.budget: false`) VA-QOM gets {fmt_mse(nb['vaqom'])} m² "
                     f"here, {reduction(nb['vaqom'], d['tucf'])[0]:+.1f} % vs TUCF.")
        out.append(line)
        tie = _overlap(d["gsrc"], d["deeppro"])
        line = (f"- {p.key}: GSRC {fmt_mse(d['gsrc'])} vs DeepPro {fmt_mse(d['deeppro'])} m²"
                + (" (equal within the CIs)" if tie else "") + ". A command younger than T has SI = 1 (Eq. 22) and "
                "outranks every older one, so VA-QOM mostly acts as the latest-wins queue.")
        if all(k in d for k in SWAPS):
            queue_part = abs(d["gsrc"]["mse_mean"] - d["deeppro@gsrc"]["mse_mean"])
            policy_part = abs(d["gsrc"]["mse_mean"] - d["gsrc@deeppro"]["mse_mean"])
            big, small = ("the policies", "the queues") if policy_part > queue_part else ("the queues", "the policies")
            line += (f" Swapping policies measures it: GSRC's policies on the latest queue get "
                     f"{fmt_mse(d['deeppro@gsrc'])} m², DeepPro's on VA-QOM's queue {fmt_mse(d['gsrc@deeppro'])} m²"
                     + (", all within the CIs of each other: no part can be told apart at these runs." if tie and
                        _overlap(d["gsrc"], d["deeppro@gsrc"]) and _overlap(d["gsrc"], d["gsrc@deeppro"]) else
                        f", so the gap is mostly {big}, not {small}."))
        out.append(line)
        fb = d["feedback"]
        out.append(f"- {p.key}: the feedback baseline (single transmission, beyond the paper) gets {fmt_mse(fb)} m² "
                   f"against DeepPro's {fmt_mse(d['deeppro'])}"
                   + (f"; over the same proactive link feedback gets {fmt_mse(d[FEEDBACK_PROACTIVE])} m²."
                      if FEEDBACK_PROACTIVE in d else "."))
    out += [_state_reading(observation), ""]
    return out
