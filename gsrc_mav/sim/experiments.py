"""Section V reproduced: Fig. Comparison (a-c) on both trajectories, Fig. MSE_K_T (a, b) and Fig. Ave_MSE, and the
calibration of the constants the paper does not give.

Every experiment is a list of *points* (a built-in scenario plus ``--set`` overrides). The work is a flat list of
*jobs* — one scheme at one point, with one training seed where the scheme has a DQN — and each job is a pure
function of its inputs (:func:`run_job`), so the local process pool and a Ray cluster (:mod:`.executors`) give the
same numbers. DeepPro and GSRC are trained at every point with every training seed (:func:`train_policy`, the one
place training happens) and then simulated greedily; the planned schemes and the feedback baseline are simulated
as they are (:func:`evaluate`, through ``run_scheme``, the one place simulation happens). A DQN point is reported
as the mean over its training seeds with a 95 % CI that includes the training variance, the evaluation CI beside
it (:func:`aggregate`). The sweeps apply the same K_max and T_rep to every scheme (``Scenario.with_all_proactive``),
as docs/design.md §3 says.

Fig. Comparison is drawn for the scenario ``paper`` (our defaults for what the paper omits) and for ``paper-fit``
(those constants calibrated to the paper's three reductions by :func:`calibrate`), side by side in report.md.

Outputs in DIR: PNG figures, CSV and JSON numbers, ``report.md`` (and for the calibration ``calibration.md``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.metrics import ci95

SCHEMES = ("tucf", "vaqom", "deeppro", "gsrc", "feedback")
PAPER_FOUR = ("tucf", "vaqom", "deeppro", "gsrc")
DQN_SCHEMES = ("deeppro", "gsrc")
# A trained policy also flown over the other DQN scheme's link and queue: "deeppro@gsrc" is DeepPro's link and
# queue with GSRC's policy. It tells the queue's share of the GSRC - DeepPro gap from the policy's.
SWAP_OF = {"gsrc": "deeppro@gsrc", "deeppro": "gsrc@deeppro"}
SWAPS = tuple(SWAP_OF.values())
FEEDBACK_PROACTIVE = "feedback@proactive"  # the closed-loop baseline over the DQNs' proactive link
PAPER_REDUCTIONS = {"vaqom": -40.61, "deeppro": -86.92, "gsrc": -91.51}  # Fig. Comparison (c), vs TUCF, in %
FIT = "paper-fit"
LINK_READINGS = ("single", "proactive")  # the comparison's link for TUCF and VA-QOM (the paper does not say)


@dataclass(frozen=True)
class Plan:
    """What one reproduce run does; ``quick`` shrinks every size so the whole run takes minutes."""

    runs: int = 1000
    episodes: int = 1000
    train_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    dqn_runs: int | None = None   # runs per training seed of a DQN point (default: runs)
    eval_seed: int = 0
    k_values: tuple[int, ...] = (1, 2, 3, 4, 5)
    t_rep_values: tuple[float, ...] = (1e-5, 5e-5, 1e-4, 2e-4, 3e-4, 4e-4, 5e-4)
    k_for_t_rep: int = 3
    t_rep_for_k: float = 5e-5
    fit: str | None = FIT   # the calibrated scenario whose Fig. Comparison is shown beside paper's; None: none
    quick: bool = False

    @classmethod
    def quick_plan(cls, **kw) -> Plan:
        base = dict(runs=50, episodes=60, k_values=(1, 3, 5), t_rep_values=(1e-5, 5e-5, 2.5e-4, 5e-4), quick=True)
        base.update({k: v for k, v in kw.items() if v is not None})
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Point:
    """One scenario of an experiment: a built-in scenario plus overrides; ``all_proactive`` for the sweeps."""

    key: str
    overrides: tuple[str, ...]
    all_proactive: bool = False
    base: str = "paper"

    def scenario(self, base_overrides: tuple[str, ...] = ()):
        from ..model.scenario import load_scenario

        sc = load_scenario(self.base, [*base_overrides, *self.overrides])
        return sc.with_all_proactive() if self.all_proactive else sc


@dataclass(frozen=True)
class Job:
    """One scheme at one point, with one training seed for a DQN scheme (None otherwise)."""

    point: Point
    scheme: str
    train_seed: int | None
    runs: int
    eval_seed: int
    episodes: int
    base_overrides: tuple[str, ...] = ()
    swap: bool = False   # also fly the trained policy over the other DQN scheme's link and queue


# ---- the work of one job (runs in a worker process, here or on a cluster) ----------------------------------

# Runs flown by the event engine for the error-over-time curves and run 0's track (the array engine keeps no track).
TRACK_RUNS = 200


def train_policy(sc, scheme: str, seed: int, episodes: int):
    """Alg. 2 for one scheme at one scenario: the one place the pipeline trains a DQN, over vectorised
    environments (:func:`gsrc_mav.rl.config.vectorised`: 32 episodes side by side, RMSprop's lambda 2e-4 for its
    4x batch; docs/deeppro.md)."""
    from ..rl.config import vectorised
    from ..rl.dqn import train

    return train(sc, scheme, vectorised(episodes), seed)


def evaluate(sc, scheme: str, runs: int, seed: int, generator_kwargs: dict | None = None) -> dict[str, Any]:
    """Monte Carlo of one scheme: the summary over ``runs`` runs (the array engine where it applies), the error
    ||p(t) - g(t)|| over time (mean and 95 % CI over the first ``TRACK_RUNS`` runs, which the event engine flies
    with their tracks: the same runs, since draws are addressed by run), and run 0's track with its along-track
    lag behind the target."""
    from ..model.metrics import interpolate_track, sample_times, squared_errors, summarise
    from ..model.trajectories import build_trajectory
    from .array import simulate_runs
    from .simulator import run_scheme

    summary = summarise(simulate_runs(sc, scheme, runs, seed, generator_kwargs=generator_kwargs))
    eps = run_scheme(sc, scheme, min(runs, TRACK_RUNS), seed, generator_kwargs=generator_kwargs)
    target = build_trajectory(sc)
    errors = np.array([np.sqrt(squared_errors(r.track_times, r.track_points, target, sc.timing.n_m)) for r in eps])
    t = sample_times(target.tti, target.n_tti, sc.timing.n_m)
    # Along-track lag of run 0: what tells the schemes apart on the line, where every track lies on the target.
    heading = target.waypoints[-1] - target.waypoints[0]
    heading = heading / max(float(np.linalg.norm(heading)), 1e-12)
    lag = (target.at(t) - interpolate_track(eps[0].track_times, eps[0].track_points, t)) @ heading
    out = summary.as_dict()
    out["error_runs"] = len(eps)
    out["error_times"] = t.tolist()
    out["error_mean"] = errors.mean(axis=0).tolist()
    out["error_ci95"] = [ci95(col) for col in errors.T]
    out["lag"] = lag.tolist()
    out["track"] = eps[0].track_points[:, :2].tolist()
    out["target"] = target.waypoints[:, :2].tolist()
    out["digest"] = sc.digest()
    return out


def _proactive(sc, scheme: str):
    return dataclasses.replace(sc, schemes={**sc.schemes, scheme: dataclasses.replace(sc.scheme(scheme),
                                                                                    link="proactive")})


def run_job(job: Job) -> dict[str, Any]:
    """A pure function of ``job``: the evaluations it makes and, for a DQN, its checkpoint files' bytes (the caller
    writes them, so a job on a cluster node needs no shared disk)."""
    import torch

    torch.set_num_threads(1)
    from ..rl.dqn import json_path, save_checkpoint

    sc = job.point.scenario(job.base_overrides)
    t0 = time.perf_counter()
    out: dict[str, Any] = {"point": job.point.key, "scheme": job.scheme, "train_seed": job.train_seed,
                           "evaluations": {}, "files": {}}
    if job.scheme == FEEDBACK_PROACTIVE:
        out["evaluations"][job.scheme] = evaluate(_proactive(sc, "feedback"), "feedback", job.runs, job.eval_seed)
    elif job.scheme in DQN_SCHEMES:
        result = train_policy(sc, job.scheme, job.train_seed, job.episodes)
        out["train_seconds"] = result.seconds
        name = f"{job.point.key}-{job.scheme}-s{job.train_seed}.pt"
        command = (f"gsrc-mav train --vectorised --scheme {job.scheme} --episodes {job.episodes} "
                   f"--seed {job.train_seed} "
                   + (f"--scenario {job.point.base} " if job.point.base != "paper" else "")
                   + " ".join(f"--set {o}" for o in (*job.base_overrides, *job.point.overrides)) + f" --out {name}")
        with tempfile.TemporaryDirectory() as d:
            ckpt = Path(d) / name
            save_checkpoint(ckpt, result, sc, job.scheme, job.train_seed, command)
            t1 = time.perf_counter()
            out["evaluations"][job.scheme] = evaluate(sc, job.scheme, job.runs, job.eval_seed,
                                                      {"checkpoint": str(ckpt)})
            if job.swap:
                other = SWAP_OF[job.scheme].split("@")[0]
                out["evaluations"][SWAP_OF[job.scheme]] = evaluate(
                    sc, other, job.runs, job.eval_seed, {"checkpoint": str(ckpt), "allow_scenario_mismatch": True})
            out["eval_seconds"] = time.perf_counter() - t1
            out["files"] = {p.name: p.read_bytes() for p in (ckpt, json_path(ckpt))}
    else:
        out["evaluations"][job.scheme] = evaluate(sc, job.scheme, job.runs, job.eval_seed)
        out["eval_seconds"] = time.perf_counter() - t0
    out["seconds"] = time.perf_counter() - t0
    return out


# ---- running jobs and pooling training seeds --------------------------------------------------------------

def run_jobs(jobs: Sequence[Job], executor, out_dir: Path,
             progress: Callable[[int, int, str], None] | None = None) -> tuple[list[dict[str, Any]], float]:
    """Every job on the executor (DQN trainings first: they take longest); results in job order, checkpoints
    written under ``out_dir/checkpoints``."""
    order = sorted(range(len(jobs)), key=lambda i: jobs[i].train_seed is None)
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    for n, (i, result) in enumerate(executor.run(run_job, [jobs[k] for k in order]), 1):
        job = jobs[order[i]]
        for name, blob in result.pop("files").items():
            path = out_dir / "checkpoints" / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(blob)
            if name.endswith(".pt"):
                result["checkpoint"] = str(path.relative_to(out_dir))
        results[order[i]] = result
        if progress is not None:
            progress(n, len(jobs), f"{job.point.key} {job.scheme}" + (f" s{job.train_seed}" if job.train_seed else ""))
    return results, time.perf_counter() - t0  # type: ignore[return-value]


def aggregate(per_seed: list[dict[str, Any]], seeds: list[int | None]) -> dict[str, Any]:
    """One scheme at one point over its training seeds.

    Every seed is evaluated on the same channel draws (paired with TUCF's), so the evaluation noise is shared by
    the seeds, not averaged away: the evaluation CI is the seeds' mean evaluation CI, the training CI is Student's
    t over the seeds' MSEs, and ``mse_ci95`` = sqrt(training^2 + evaluation^2) includes both. A scheme without
    training has only the evaluation CI.
    """
    first = per_seed[0]
    if seeds == [None]:
        out = dict(first)
        out.update(mse_ci95_eval=first["mse_ci95"], mse_ci95_training=0.0, seeds_trained=[])
        return out
    means = np.array([r["mse_mean"] for r in per_seed])
    ci_eval = float(np.mean([r["mse_ci95"] for r in per_seed]))
    ci_train = ci95(means)
    curves = np.array([r["error_mean"] for r in per_seed])
    curve_ci_eval = np.mean([r["error_ci95"] for r in per_seed], axis=0)
    curve_ci_train = np.array([ci95(col) for col in curves.T])
    out = {k: v for k, v in first.items() if k in ("error_times", "lag", "track", "target", "digest", "runs")}
    out.update(
        mse_mean=float(means.mean()), mse_ci95=math.hypot(ci_train, ci_eval), mse_ci95_training=ci_train,
        mse_ci95_eval=ci_eval, seeds_trained=list(seeds),
        avg_transmissions=float(np.mean([r["avg_transmissions"] for r in per_seed])),
        loss_rate=float(np.mean([r["loss_rate"] for r in per_seed])),
        aoi_mean=float(np.mean([r["aoi_mean"] for r in per_seed])),
        aoi_p95=float(np.mean([r["aoi_p95"] for r in per_seed])),
        error_mean=curves.mean(axis=0).tolist(), error_ci95=np.hypot(curve_ci_train, curve_ci_eval).tolist(),
        per_seed=[{"seed": s, "mse_mean": r["mse_mean"], "mse_ci95": r["mse_ci95"]} for s, r in zip(seeds, per_seed)],
    )
    return out


def run_points(jobs: Sequence[Job], out_dir: Path, executor=None,
               progress: Callable[[int, int, str], None] | None = None
               ) -> tuple[dict[str, dict[str, dict[str, Any]]], float, str]:
    """``run_jobs`` on ``executor`` (default: a local process pool) into ``out_dir`` (created), then ``collect``:
    the pooled numbers by point, the wall seconds, and the executor's description for the record."""
    from .executors import LocalExecutor

    executor = executor or LocalExecutor()
    out_dir.mkdir(parents=True, exist_ok=True)
    results, wall = run_jobs(jobs, executor, out_dir, progress)
    return collect(jobs, results), wall, executor.describe()


def collect(jobs: Sequence[Job], results: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """point -> scheme -> pooled numbers, seeds in ascending order whatever order the jobs finished in."""
    grouped: dict[tuple[str, str], list[tuple[int | None, dict, dict]]] = {}
    for job, res in zip(jobs, results):
        for name, ev in res["evaluations"].items():
            grouped.setdefault((job.point.key, name), []).append((job.train_seed, ev, res))
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (pk, name), items in grouped.items():
        items.sort(key=lambda x: -1 if x[0] is None else x[0])
        agg = aggregate([ev for _, ev, _ in items], [s for s, _, _ in items])
        agg["seconds"] = float(sum(r["seconds"] for _, _, r in items))
        train = [r["train_seconds"] for _, _, r in items if "train_seconds" in r]
        if train:
            agg["train_seconds"] = float(sum(train))
            agg["checkpoints"] = [r["checkpoint"] for _, _, r in items if "checkpoint" in r]
        out.setdefault(pk, {})[name] = agg
    return out


# ---- the experiments of Section V ------------------------------------------------------------------------

def _g(x: float) -> str:
    return f"{x:g}"


def experiment_points(plan: Plan) -> dict[str, list[Point]]:
    comparison = [Point("line", ("trajectory.kind=line",)), Point("random", ("trajectory.kind=random",))]
    if plan.fit:
        comparison += [Point(f"fit-{kind}", (f"trajectory.kind={kind}",), base=plan.fit) for kind in ("line", "random")]
    # VA-QOM's unsettled budget reading (docs/design.md §3): both are reported wherever VA-QOM is shown.
    nobudget = [Point("line-nobudget", ("trajectory.kind=line", "queue.budget=false")),
                Point("random-nobudget", ("trajectory.kind=random", "queue.budget=false"))]
    k_sweep = [Point(f"k{k}-t{_g(plan.t_rep_for_k)}", (f"link.k_max={k}", f"link.t_rep={plan.t_rep_for_k!r}"), True)
               for k in plan.k_values]
    t_sweep = [Point(f"k{plan.k_for_t_rep}-t{_g(t)}", (f"link.k_max={plan.k_for_t_rep}", f"link.t_rep={t!r}"), True)
               for t in plan.t_rep_values]
    return {"comparison": comparison, "nobudget": nobudget, "k_sweep": k_sweep, "t_sweep": t_sweep}


def _scheme_jobs(point: Point, schemes: Sequence[str], plan, base_overrides: tuple[str, ...],
                 swap: bool = False) -> list[Job]:
    jobs = []
    for s in schemes:
        dqn = s in DQN_SCHEMES
        # Run r of every scheme draws from the same stream, so a DQN's fewer runs are the first of TUCF's.
        runs = (plan.dqn_runs or plan.runs) if dqn else plan.runs
        jobs += [Job(point, s, seed, runs, plan.eval_seed, plan.episodes, base_overrides, swap and dqn)
                 for seed in (plan.train_seeds if dqn else (None,))]
    return jobs


def reproduce_jobs(plan: Plan, base_overrides: tuple[str, ...] = ()) -> list[Job]:
    exps = experiment_points(plan)
    jobs = []
    for p in exps["comparison"]:
        jobs += _scheme_jobs(p, (*SCHEMES, FEEDBACK_PROACTIVE), plan, base_overrides, swap=True)
    for p in exps["nobudget"]:
        jobs += _scheme_jobs(p, ("vaqom", "gsrc"), plan, base_overrides)
    seen = set()
    for p in [*exps["k_sweep"], *exps["t_sweep"]]:
        if p.key not in seen:   # K_max = k_for_t_rep at T_rep = t_rep_for_k is in both sweeps
            seen.add(p.key)
            jobs += _scheme_jobs(p, SCHEMES, plan, base_overrides)
    return jobs


def reduction(r: dict, base: dict) -> tuple[float, float]:
    """100 (m / m_TUCF - 1) and its 95 % half-width by the delta method (independent means: conservative for the
    paired draws we use)."""
    m, b = r["mse_mean"], base["mse_mean"]
    se_m, se_b = r["mse_ci95"] / 1.96, base["mse_ci95"] / 1.96
    ratio = m / b
    se = ratio * math.sqrt((se_m / m) ** 2 + (se_b / b) ** 2) if m > 0 and b > 0 else 0.0
    return 100 * (ratio - 1), 100 * 1.96 * se


# ---- trend claims, tested on the CIs ------------------------------------------------------------------------

def trend_verdict(means: Sequence[float], cis: Sequence[float], direction: int) -> tuple[bool, str]:
    """Does a sequence move in ``direction`` (-1 falls, +1 rises)? Held: the change from the first point to the
    last is larger than their CIs and no step goes the other way by more than its two CIs. A step reversed within
    its CIs is named but does not break the claim."""
    pairs = list(zip(range(len(means) - 1), range(1, len(means))))
    against = [(a, b) for a, b in pairs if (means[b] - means[a]) * direction < -(cis[a] + cis[b])]
    within = [(a, b) for a, b in pairs if (means[b] - means[a]) * direction < 0 and (a, b) not in against]
    overall = (means[-1] - means[0]) * direction > cis[0] + cis[-1]
    if against:
        return False, "not held: step " + ", ".join(f"{a + 1}->{b + 1}" for a, b in against) + " goes the other way " \
                      "beyond the CIs"
    if not overall:
        return False, "not held: first and last points overlap within their CIs"
    return True, "held" + (f" (step {', '.join(f'{a + 1}->{b + 1}' for a, b in within)} reversed within its CIs)"
                           if within else "")


def lowest_verdict(point: dict[str, dict], best: str = "gsrc", others: Sequence[str] = PAPER_FOUR) -> str:
    """'lowest' (below every other beyond the CIs), 'lowest within CIs', or 'not lowest' (some scheme below it
    beyond the CIs, or a lower mean)."""
    g = point[best]
    rest = [point[s] for s in others if s != best]
    if any(r["mse_mean"] + r["mse_ci95"] < g["mse_mean"] - g["mse_ci95"] for r in rest):
        return "not lowest"
    if all(g["mse_mean"] + g["mse_ci95"] < r["mse_mean"] - r["mse_ci95"] for r in rest):
        return "lowest"
    if all(g["mse_mean"] <= r["mse_mean"] for r in rest):
        return "lowest within CIs"
    return "tied within CIs"


def trend_checks(res, plan: Plan, exps) -> list[str]:
    out = ["Each claim is tested on the 95 % CIs that include training variance (docs/reproduction.md): a trend is "
           "held when the first and last points differ beyond their CIs and no step reverses beyond its CIs.", ""]
    for s in SCHEMES:
        ks = [res[p.key][s] for p in exps["k_sweep"]]
        ts = [res[p.key][s] for p in exps["t_sweep"]]
        k_ok, k_txt = trend_verdict([r["mse_mean"] for r in ks], [r["mse_ci95"] for r in ks], -1)
        t_ok, t_txt = trend_verdict([r["mse_mean"] for r in ts], [r["mse_ci95"] for r in ts], +1)
        out.append(f"- {LABELS[s]}: MSE falls with K_max — {k_txt} ({', '.join(_fmt(r) for r in ks)}); rises with "
                   f"T_rep — {t_txt} ({', '.join(_fmt(r) for r in ts)}).")
    sweep = list({p.key: p for p in [*exps["k_sweep"], *exps["t_sweep"]]}.values())
    verdicts = {p.key: lowest_verdict(res[p.key]) for p in sweep}
    held = all(v in ("lowest", "lowest within CIs") for v in verdicts.values())
    out.append(f"- GSRC lowest of the paper's four at every sweep point — {'held' if held else 'not held'}: "
               + ", ".join(f"{k}: {v}" for k, v in verdicts.items()) + ".")
    return out


def seed_failures(res, exps) -> list[str]:
    """The training seeds whose policy did worse than TUCF at its point, which is what a wide training CI means.

    A seed's MSE above TUCF's (the paper's baseline, same draws) is a policy that did not learn within the
    budget; the median over seeds, beside the mean, shows how much the mean rests on such seeds."""
    rows = []
    for p in _all_points(exps):
        tucf = _tucf_of(res, p.key)["mse_mean"]
        for s in DQN_SCHEMES:
            r = res[p.key].get(s)
            if not r or not r.get("per_seed"):
                continue
            bad = [f"{x['seed']} ({x['mse_mean']:.0f})" for x in r["per_seed"] if x["mse_mean"] > tucf]
            if bad:
                median = float(np.median([x["mse_mean"] for x in r["per_seed"]]))
                rows.append(f"| {p.key} | {LABELS[s]} | {r['mse_mean']:.2f} | {median:.2f} | {', '.join(bad)} "
                            f"of {len(r['per_seed'])} (TUCF {tucf:.2f}) |")
    if not rows:
        return ["Every seed of every DQN point did better than TUCF.", ""]
    return ["A seed whose greedy policy scores above TUCF at the same point (same draws) did not learn within the "
            "training budget; the median over seeds is beside the mean.", "",
            "| point | scheme | mean | median | seeds above TUCF (their MSE, m²) |", "|---|---|---|---|---|",
            *rows, ""]


# ---- numbers -----------------------------------------------------------------------------------------------

CURVES = ("error_times", "error_mean", "error_ci95", "lag", "track", "target")


def _all_points(exps) -> list[Point]:
    return list({p.key: p for ps in exps.values() for p in ps}.values())


def _tucf_of(res, key: str) -> dict:
    return res[key].get("tucf") or res[key.replace("-nobudget", "")]["tucf"]


def write_numbers(res, plan: Plan, out_dir: Path, wall_seconds: float, executor: str) -> dict[str, Any]:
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
                for t, e, c in zip(r["error_times"], r["error_mean"], r["error_ci95"]):
                    w.writerow([p.key, s, f"{t:.6g}", f"{e:.6g}", f"{c:.6g}"])
    slim = {pk: {s: {k: v for k, v in r.items() if k not in CURVES} for s, r in d.items()} for pk, d in res.items()}
    data = {"plan": plan.to_dict(), "executor": executor, "wall_seconds": wall_seconds, "rows": rows, "points": slim}
    (out_dir / "results.json").write_text(json.dumps(data, indent=1) + "\n")
    return data


# ---- figures (matplotlib, Agg) -------------------------------------------------------------------------------

LABELS = {"tucf": "TUCF", "vaqom": "VA-QOM", "deeppro": "DeepPro", "gsrc": "GSRC", "feedback": "feedback (ours)"}
EXTRA_LABELS = {"deeppro@gsrc": "DeepPro's link and queue, GSRC's policy",
                "gsrc@deeppro": "GSRC's link and queue, DeepPro's policy",
                FEEDBACK_PROACTIVE: "feedback (ours), proactive link"}
STYLES = {"tucf": "C3", "vaqom": "C1", "deeppro": "C2", "gsrc": "C0", "feedback": "C7"}
LINES = {"tucf": "-", "vaqom": "--", "deeppro": "-", "gsrc": "--", "feedback": ":"}


def _khz(b: float) -> str:
    return f"{b / 1e6:g} MHz" if b >= 1e6 else f"{b / 1e3:g} kHz"


def describe(point: Point, base_overrides: tuple[str, ...] = ()) -> str:
    """The assumptions that matter for a figure: scenario, B, trajectory, and the link of TUCF / VA-QOM."""
    sc = point.scenario(base_overrides)
    links = {sc.scheme(s).link for s in ("tucf", "vaqom")}
    link = "single transmission" if links == {"single"} else (
        f"proactive K_max = {sc.link.k_max}" if links == {"proactive"} else "mixed links")
    return (f"scenario {point.base}, B = {_khz(sc.channel.bandwidth_hz)}, {sc.trajectory.kind} trajectory, "
            f"TUCF/VA-QOM {link}" + ("" if point.all_proactive else f", DeepPro/GSRC K_max = {sc.link.k_max}")
            + f", T_rep = {sc.link.t_rep:g} s")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _seeds_note(plan: Plan) -> str:
    return (f"DQNs: mean of {len(plan.train_seeds)} training seeds, {plan.episodes} episodes and "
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
    ax[1].set(title=f"(b) mean error over {d['tucf']['runs']} runs, 95 % CI bands", xlabel="t (ms)",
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


# ---- report.md ----------------------------------------------------------------------------------------------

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
    "DQN state S_i = (x, y, z, t) normalised: (p - p_0) / (v_max N_TTI T) and t / (N_TTI T); reward Eq. 11 scaled by "
    "1 / (v_max T) for learning (the greedy policy does not change).",
    "{dqn}",    # written from the configuration train_policy uses (_dqn_sizes)
    "Training: DeepPro and GSRC are retrained at every point (comparison and sweeps) with every training seed of the "
    "plan; all seeds are evaluated on the same channel draws as the fixed schemes (eval seed of the plan).",
    "CIs: evaluation CI = Student's t over runs (mean over seeds for a DQN); training CI = Student's t over the seeds' "
    "MSEs; the CI shown is sqrt(training^2 + evaluation^2). Reduction CIs: delta method on the two means treated as "
    "independent (the runs share channel draws, so this is conservative).",
    "feedback (beyond the paper): m_i = (g_i - p_{i-1}) / T clipped to the velocity range, a closed-loop baseline.",
]


def _dqn_sizes() -> str:
    """The DQN line of the assumptions, from the configuration train_policy uses."""
    from ..rl.config import vectorised

    c = vectorised(10**6)
    return (f"DQN sizes the paper omits (ours): Q-network 4 -> {' -> '.join(map(str, c.hidden))} -> one output per "
            f"action (ReLU), replay memory {c.memory_size:,}, learning starts after {c.learning_starts:,} "
            f"transitions, N_theta = {c.target_every} episodes, epsilon linear from {c.epsilon_start:g} to "
            f"{c.epsilon_end:g} over the first {c.exploration_fraction:.0%} of the transitions, squared TD loss "
            f"(Eq. 12), gamma {c.gamma:g} (paper). Trained over vectorised environments (episodes below "
            f"{c.num_envs}: that many): {c.num_envs} episodes side by side, {c.gradient_steps} gradient steps of "
            f"{c.batch_size} transitions per TTI of all {c.num_envs} (one per "
            f"{c.num_envs * c.train_frequency / c.gradient_steps:g} transitions, Alg. 2: one per transition), "
            f"RMSprop lr {c.learning_rate:g} (paper: 1e-4, for a batch of 64; docs/deeppro.md).")


def _fmt(r: dict) -> str:
    return f"{r['mse_mean']:.2f} ± {r['mse_ci95']:.2f}"


def _fmt2(r: dict) -> str:
    return (f"{r['mse_mean']:.2f} ± {r['mse_ci95']:.2f} (eval ± {r['mse_ci95_eval']:.2f})" if r["seeds_trained"]
            else _fmt(r))


def _cost_lines(res, plan: Plan) -> list[str]:
    per_seed_train = [(r["train_seconds"], len(r["seeds_trained"])) for d in res.values() for r in d.values()
                      if "train_seconds" in r]
    if not per_seed_train:
        return []
    per_ep = sum(t for t, _ in per_seed_train) / (sum(n for _, n in per_seed_train) * plan.episodes)
    fixed = [r["seconds"] / r["runs"] for d in res.values() for s, r in d.items() if not r["seeds_trained"]]
    per_run = float(np.mean(fixed)) if fixed else 0.0
    full = Plan()
    jobs = reproduce_jobs(full)
    cpu = sum(full.episodes * per_ep * (j.train_seed is not None) + full.runs * per_run * (1 + j.swap) for j in jobs)
    return [f"Measured cost: {per_ep * 1e3:.1f} ms per training episode, {per_run * 1e3:.2f} ms per evaluated run. "
            f"The full run (`gsrc-mav reproduce` without --quick: {len(jobs)} jobs, {full.episodes} episodes x "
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
              f"Plan: {plan.runs} runs per point; DeepPro and GSRC trained at every point with seeds "
              f"{', '.join(map(str, plan.train_seeds))}, {plan.episodes} episodes each; executor: {data['executor']}"
              f"{quick_note}.", f"Wall time: {data['wall_seconds']:.0f} s.", ""]
    lines += _cost_lines(res, plan)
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
    lines += why_we_differ(res, exps)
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
        lines.append(f"| {k} | " + " | ".join(f"{res[p.key][s]['avg_transmissions']:.2f}, {_fmt(res[p.key][s])}"
                                             for s in SCHEMES) + " |")
    lines += ["", "## Trends the paper states, tested on our CIs", ""]
    lines += trend_checks(res, plan, exps)
    lines += ["", "## Training seeds that did not learn", ""]
    lines += seed_failures(res, exps)
    lines += ["", "## Every assumption we filled in", ""] + [f"- {_dqn_sizes() if a == '{dqn}' else a}"
                                                               for a in ASSUMPTIONS]
    lines += ["", "## Files", ""] + [f"- `{p.name}`" for p in figures] + \
             ["- `results.csv`, `results.json`: every point and scheme (digest, seeds, MSE, both CIs, seconds)",
              "- `error_over_time.csv`: Fig. Comparison (b) with its CI", "- `checkpoints/`: every DQN trained by this "
              "run, one per point, scheme and seed (weights + JSON)"]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _overlap(a: dict, b: dict) -> bool:
    return abs(a["mse_mean"] - b["mse_mean"]) <= a["mse_ci95"] + b["mse_ci95"]


def why_we_differ(res, exps) -> list[str]:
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
            line += (f" Under the other budget reading (`queue.budget: false`) VA-QOM gets {_fmt(nb['vaqom'])} m² "
                     f"here, {reduction(nb['vaqom'], d['tucf'])[0]:+.1f} % vs TUCF.")
        out.append(line)
        tie = _overlap(d["gsrc"], d["deeppro"])
        line = (f"- {p.key}: GSRC {_fmt(d['gsrc'])} vs DeepPro {_fmt(d['deeppro'])} m²"
                + (" (equal within the CIs)" if tie else "") + ". A command younger than T has SI = 1 (Eq. 22) and "
                "outranks every older one, so VA-QOM mostly acts as the latest-wins queue.")
        if all(k in d for k in SWAPS):
            queue_part = abs(d["gsrc"]["mse_mean"] - d["deeppro@gsrc"]["mse_mean"])
            policy_part = abs(d["gsrc"]["mse_mean"] - d["gsrc@deeppro"]["mse_mean"])
            big, small = ("the policies", "the queues") if policy_part > queue_part else ("the queues", "the policies")
            line += (f" Swapping policies measures it: GSRC's policies on the latest queue get "
                     f"{_fmt(d['deeppro@gsrc'])} m², DeepPro's on VA-QOM's queue {_fmt(d['gsrc@deeppro'])} m²"
                     + (", all within the CIs of each other: no part can be told apart at these runs." if tie and
                        _overlap(d["gsrc"], d["deeppro@gsrc"]) and _overlap(d["gsrc"], d["gsrc@deeppro"]) else
                        f", so the gap is mostly {big}, not {small}."))
        out.append(line)
        fb = d["feedback"]
        out.append(f"- {p.key}: the feedback baseline (single transmission, beyond the paper) gets {_fmt(fb)} m² "
                   f"against DeepPro's {_fmt(d['deeppro'])}"
                   + (f"; over the same proactive link feedback gets {_fmt(d[FEEDBACK_PROACTIVE])} m²."
                      if FEEDBACK_PROACTIVE in d else "."))
    out += ["- The DQN's state is the paper's (x, y, z, t): it never sees the target, so it must learn the trajectory "
            "as a function of time. The paper gives its MSEs only as plots (its text states the reductions), and its "
            "channel constants, trajectories and DQN sizes are not given, so `paper-fit` fits only what it omits.", ""]
    return out


def reproduce(plan: Plan, out_dir: Path, command: str, executor=None, base_overrides: tuple[str, ...] = (),
              progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    jobs = reproduce_jobs(plan, base_overrides)
    res, wall, executor_desc = run_points(jobs, out_dir, executor, progress)
    data = write_numbers(res, plan, out_dir, wall, executor_desc)
    figures = draw_figures(res, plan, out_dir, base_overrides)
    report = write_report(data, res, plan, out_dir, figures, command, base_overrides)
    return {"out": str(out_dir), "report": str(report), "figures": [str(p) for p in figures],
            "wall_seconds": wall, "jobs": len(jobs), "cpus": os.cpu_count()}


# ---- calibration of what the paper does not state ----------------------------------------------------------

@dataclass(frozen=True)
class CalibrationPlan:
    """The grid: bandwidth B (Eq. 4) x the comparison's link for TUCF / VA-QOM. Nothing the paper states moves."""

    bandwidths_hz: tuple[float, ...] = (100e3, 150e3, 200e3, 300e3, 500e3, 1e6)
    readings: tuple[str, ...] = LINK_READINGS
    trajectory: str = "line"
    runs: int = 1000
    episodes: int = 1000
    train_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    dqn_runs: int | None = None   # runs per training seed of a DQN point (default: runs)
    eval_seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _bkey(b: float) -> str:
    return f"B{b / 1e3:g}k"


def reading_overrides(reading: str) -> tuple[str, ...]:
    return (f"schemes.tucf.link={reading}", f"schemes.vaqom.link={reading}")


def calibration_jobs(cp: CalibrationPlan, base_overrides: tuple[str, ...] = ()) -> list[Job]:
    """TUCF and VA-QOM at every (B, reading); DeepPro and GSRC at every B (their link is proactive under both
    readings, and a policy does not depend on the other schemes' links: one training serves both rows). Without
    training seeds only TUCF and VA-QOM run (the part that needs no training)."""
    jobs = []
    for b in cp.bandwidths_hz:
        common = (f"channel.bandwidth_hz={b!r}", f"trajectory.kind={cp.trajectory}")
        for r in cp.readings:
            jobs += _scheme_jobs(Point(f"{_bkey(b)}-{r}", (*common, *reading_overrides(r))), ("tucf", "vaqom"), cp,
                                 base_overrides)
        if cp.train_seeds:
            jobs += _scheme_jobs(Point(_bkey(b), common), DQN_SCHEMES, cp, base_overrides)
    return jobs


def distance(reductions: dict[str, float]) -> float:
    """The stated distance to the paper: the largest of the three |ours - paper| in percentage points (of those
    measured)."""
    return max(abs(reductions[s] - PAPER_REDUCTIONS[s]) for s in PAPER_REDUCTIONS if s in reductions)


def calibration_table(res, cp: CalibrationPlan) -> list[dict[str, Any]]:
    rows = []
    for b in cp.bandwidths_hz:
        for r in cp.readings:
            fixed = res[f"{_bkey(b)}-{r}"]
            schemes = {**fixed, **res.get(_bkey(b), {})}
            row: dict[str, Any] = {"bandwidth_hz": b, "reading": r}
            reds = {}
            for s in PAPER_REDUCTIONS:
                red, ci = reduction(schemes[s], fixed["tucf"]) if s in schemes else (math.nan, math.nan)
                row[f"{s}_pct"], row[f"{s}_ci95_pct"] = red, ci
                if s in schemes:
                    reds[s] = red
            for s in PAPER_FOUR:
                r_s = schemes.get(s, {"mse_mean": math.nan, "mse_ci95": math.nan})
                row[f"{s}_mse"], row[f"{s}_mse_ci95"] = r_s["mse_mean"], r_s["mse_ci95"]
            row["distance_pp"] = distance(reds)
            row["rms_pp"] = math.sqrt(np.mean([(reds[s] - PAPER_REDUCTIONS[s]) ** 2 for s in reds]))
            rows.append(row)
    return rows


def fit_overrides(row: dict[str, Any]) -> tuple[str, ...]:
    return (f"channel.bandwidth_hz={row['bandwidth_hz']!r}", *reading_overrides(row["reading"]))


def write_fit_scenario(row: dict[str, Any], path: Path, command: str) -> Path:
    """paper.yaml with only the calibrated fields changed, and a header saying how and how close."""
    import yaml

    from ..model.scenario import BUILTIN_DIR, apply_override, load_scenario

    data = yaml.safe_load((BUILTIN_DIR / "paper.yaml").read_text())
    for o in fit_overrides(row):
        apply_override(data, o)
    data["name"] = FIT
    head = (f"# The paper scenario with the constants the paper does not state calibrated to its three reductions vs\n"
            f"# TUCF (VA-QOM -40.61 %, DeepPro -86.92 %, GSRC -91.51 %). Written by\n#   {command}\n"
            f"# Chosen: B = {row['bandwidth_hz'] / 1e3:g} kHz, TUCF/VA-QOM link {row['reading']}; ours at that point "
            f"VA-QOM {row['vaqom_pct']:+.2f} %,\n# DeepPro {row['deeppro_pct']:+.2f} %, GSRC {row['gsrc_pct']:+.2f} %: "
            f"distance (largest |ours - paper|) {row['distance_pp']:.1f} pp.\n"
            f"# Every other value is paper.yaml's (see it for what is the paper's and what is ours).\n")
    path.write_text(head + yaml.safe_dump(data, sort_keys=False))
    load_scenario(str(path))  # what we write must load
    return path


def draw_calibration(rows, cp: CalibrationPlan, path: Path) -> Path:
    plt = _plt()
    shown = [s for s in PAPER_REDUCTIONS if any(math.isfinite(x[f"{s}_pct"]) for x in rows)]
    fig, ax = plt.subplots(1, len(shown), figsize=(max(9, 5 * len(shown) + 1), 4.8), squeeze=False)
    ax = ax[0]
    for i, s in enumerate(shown):
        for r, ls in zip(cp.readings, ("-", "--")):
            sel = [x for x in rows if x["reading"] == r]
            ax[i].errorbar([x["bandwidth_hz"] / 1e3 for x in sel], [x[f"{s}_pct"] for x in sel],
                           yerr=[x[f"{s}_ci95_pct"] for x in sel], marker="o", ls=ls, capsize=3,
                           color=STYLES[s], label=f"ours, TUCF/VA-QOM {r}")
        ax[i].axhline(PAPER_REDUCTIONS[s], color="k", lw=1, ls=":", label=f"paper {PAPER_REDUCTIONS[s]:+.2f} %")
        ax[i].set(title=f"{LABELS[s]} vs TUCF", xlabel="bandwidth B (kHz)", ylabel="MSE change vs TUCF (%)",
                  xscale="log")
        ax[i].set_xticks([b / 1e3 for b in cp.bandwidths_hz], [f"{b / 1e3:g}" for b in cp.bandwidths_hz])
        ax[i].minorticks_off()
        top = max([x[f"{s}_pct"] for x in rows if math.isfinite(x[f"{s}_pct"])], default=0.0)
        ax[i].set_ylim(-100, max(0.0, top) + 10)   # a reduction cannot pass -100 %; CIs may reach beyond the frame
        ax[i].legend(fontsize=8)
    dqn = (f"DQNs: mean of {len(cp.train_seeds)} seeds x {cp.episodes} episodes, {cp.dqn_runs or cp.runs} runs each; "
           if cp.train_seeds else "no training; ")
    fig.suptitle(f"Calibration — scenario paper, {cp.trajectory} trajectory; proactive link K_max = 3, T_rep = 5e-05 s"
                 f"\n{dqn}TUCF/VA-QOM {cp.runs} runs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def calibrate(cp: CalibrationPlan, out_dir: Path, command: str, executor=None, base_overrides: tuple[str, ...] = (),
              progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Run the grid, write calibration.{md,json,csv}, its figure and ``paper-fit.yaml`` (the closest point)."""
    jobs = calibration_jobs(cp, base_overrides)
    res, wall, executor_desc = run_points(jobs, out_dir, executor, progress)
    rows = calibration_table(res, cp)
    best = min(rows, key=lambda r: (r["distance_pp"], r["rms_pp"]))
    # paper-fit needs all three reductions: without training there is the VA-QOM column and no fit.
    fit = write_fit_scenario(best, out_dir / f"{FIT}.yaml", command) if cp.train_seeds else None
    with open(out_dir / "calibration.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    slim = {pk: {s: {k: v for k, v in r.items() if k not in CURVES} for s, r in d.items()} for pk, d in res.items()}
    (out_dir / "calibration.json").write_text(json.dumps(
        {"plan": cp.to_dict(), "executor": executor_desc, "wall_seconds": wall, "rows": rows,
         "chosen": best, "points": slim}, indent=1) + "\n")
    fig = draw_calibration(rows, cp, out_dir / "fig_calibration.png")
    pct = lambda v, ci: "—" if math.isnan(v) else f"{v:+.2f} ± {ci:.2f} %"
    mse_ = lambda v, ci: "—" if math.isnan(v) else f"{v:.2f} ± {ci:.2f}"
    dqn = (f"DeepPro and GSRC: retrained at every B with seeds {', '.join(map(str, cp.train_seeds))}, {cp.episodes} "
           f"episodes each, {cp.dqn_runs or cp.runs} runs per seed (the first runs of TUCF's draws)."
           if cp.train_seeds else "DeepPro and GSRC: not run (no training seeds): the VA-QOM column only.")
    lines = ["# Calibration of the constants the paper does not state", "", f"Command: `{command}`", "",
             f"Grid: B ∈ {{{', '.join(f'{b / 1e3:g}' for b in cp.bandwidths_hz)}}} kHz x the comparison's link for "
             f"TUCF and VA-QOM ({' / '.join(cp.readings)}), {cp.trajectory} trajectory, every other value the "
             f"`paper` scenario's. TUCF and VA-QOM: {cp.runs} runs per point. {dqn} "
             f"Executor: {executor_desc}. Wall time: {wall:.0f} s.", "",
             "Distance = the largest of the three |ours - paper| in percentage points (RMS beside it). Nothing the "
             "paper states is moved.", "",
             "| B (kHz) | TUCF/VA-QOM link | VA-QOM vs TUCF | DeepPro vs TUCF | GSRC vs TUCF | distance (pp) "
             "| RMS (pp) |",
             "|---|---|---|---|---|---|---|",
             f"| paper | — | {PAPER_REDUCTIONS['vaqom']:+.2f} % | {PAPER_REDUCTIONS['deeppro']:+.2f} % | "
             f"{PAPER_REDUCTIONS['gsrc']:+.2f} % | 0 | 0 |"]
    for r in rows:
        mark = " **(paper-fit)**" if r is best and fit else ""
        lines.append(f"| {r['bandwidth_hz'] / 1e3:g}{mark} | {r['reading']} | "
                     + " | ".join(pct(r[f"{s}_pct"], r[f"{s}_ci95_pct"]) for s in PAPER_REDUCTIONS)
                     + f" | {r['distance_pp']:.1f} | {r['rms_pp']:.1f} |")
    if fit:
        lines += ["", f"Chosen for `{FIT}`: B = {best['bandwidth_hz'] / 1e3:g} kHz, TUCF/VA-QOM {best['reading']}; "
                      f"distance {best['distance_pp']:.1f} pp "
                      + ("(within the aim of 5 pp)." if best["distance_pp"] <= 5 else "(the aim of 5 pp is not met).")]
    lines += ["", "## MSEs (m², ± 95 % CI incl. training variance for the DQNs)", "",
              "| B (kHz) | link | TUCF | VA-QOM | DeepPro | GSRC |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['bandwidth_hz'] / 1e3:g} | {r['reading']} | " + " | ".join(
            mse_(r[f"{s}_mse"], r[f"{s}_mse_ci95"]) for s in PAPER_FOUR) + " |")
    lines += ["", "## Files", "", f"- `{fig.name}`", "- `calibration.csv`, `calibration.json`"]
    if fit:
        lines += [f"- `{fit.name}`: the chosen point as a scenario (copy it to gsrc_mav/scenarios/ to make it the "
                  "built-in)", "- `checkpoints/`: every DQN trained (weights + JSON)"]
    report = out_dir / "calibration.md"
    report.write_text("\n".join(lines) + "\n")
    return {"out": str(out_dir), "report": str(report), "chosen": best, "wall_seconds": wall, "jobs": len(jobs),
            "scenario": str(fit) if fit else None, "figures": [str(fig)]}
