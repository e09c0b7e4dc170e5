"""One scheme at one point pooled over its training seeds, the reduction against TUCF, and the verdicts the report
gives on the CIs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..model.metrics import ci95
from .plan import PAPER_FOUR, Job

CURVES = ("error_times", "error_mean", "error_ci95", "lag", "track", "target")


def aggregate(per_seed: list[dict[str, Any]], seeds: list[int | None]) -> dict[str, Any]:
    """One scheme at one point over its training seeds.

    Every seed is evaluated on the same channel draws (paired with TUCF's), so the evaluation noise is shared by
    the seeds, not averaged away: the evaluation CI is the seeds' mean evaluation CI, the training CI is Student's
    t over the seeds' MSEs, and ``mse_ci95`` = sqrt(training^2 + evaluation^2) includes both. A scheme without
    training has only the evaluation CI.
    """
    first = per_seed[0]
    if seeds == [None]:
        out = {k: v for k, v in first.items() if k != "error_values"}
        out.update(mse_ci95_eval=first["mse_ci95"], mse_ci95_training=0.0, seeds_trained=[])
        return out
    means = np.array([r["mse_mean"] for r in per_seed])
    ci_eval = float(np.mean([r["mse_ci95"] for r in per_seed]))
    ci_train = ci95(means)
    out = {k: v for k, v in first.items() if k in ("error_times", "lag", "track", "target", "digest", "runs")}
    out.update(
        mse_mean=float(means.mean()), mse_ci95=math.hypot(ci_train, ci_eval), mse_ci95_training=ci_train,
        mse_ci95_eval=ci_eval, seeds_trained=list(seeds),
        avg_transmissions=float(np.mean([r["avg_transmissions"] for r in per_seed])),
        loss_rate=float(np.mean([r["loss_rate"] for r in per_seed])),
        aoi_mean=float(np.mean([r["aoi_mean"] for r in per_seed])),
        aoi_p95=float(np.mean([r["aoi_p95"] for r in per_seed])),
        per_seed=[{"seed": s, **{k: r[k] for k in SEED_KEYS if k in r}} for s, r in zip(seeds, per_seed)],
    )
    if "error_values" in first:
        # The seeds shared the curve's runs out (each draw flown by one seed's policy): the curve is the mean over
        # all of them and its CI Student's t over those runs, which holds the seeds' variance as it holds the draws'.
        errors = np.concatenate([r["error_values"] for r in per_seed if "error_values" in r])
        out.update(error_runs=len(errors), error_mean=errors.mean(axis=0).tolist(),
                   error_ci95=[ci95(col) for col in errors.T])
    out["seed_spread"] = seed_spread(out)[2]
    return out


# What results.json keeps of each training seed's evaluation (its curves and track are pooled, not kept).
SEED_KEYS = ("mse_mean", "mse_ci95", "avg_transmissions", "loss_rate", "aoi_mean", "aoi_p95", "runs")


# The seed spread's aim (issue 28; docs/deeppro.md, "Seeds on two CPU paths"): the worst seed within max(2 x best,
# best + SPREAD_FLOOR_M2), the absolute floor for points whose MSE is below about 1 m^2.
SPREAD_FLOOR_M2 = 1.0


def within_floor(mses) -> bool:
    """Whether the seeds' MSEs ``mses`` lie within the spread's aim: worst <= max(2 x best, best + 1 m^2)."""
    return max(mses) <= max(2 * min(mses), min(mses) + SPREAD_FLOOR_M2)


def seed_spread(r: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], float]:
    """(worst seed, best seed, worst / best MSE) of a DQN point: how far one training seed's policy lies from
    another's on the same draws (1 when they fly alike)."""
    seeds = r["per_seed"]
    worst = max(seeds, key=lambda x: x["mse_mean"])
    best = min(seeds, key=lambda x: x["mse_mean"])
    return worst, best, (worst["mse_mean"] / best["mse_mean"] if best["mse_mean"] > 0 else math.inf)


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
        agg["eval_seconds"] = float(sum(r["evaluation_seconds"][name] for _, _, r in items))
        for entry, (_, _, r) in zip(agg.get("per_seed", []), items):
            entry["eval_seconds"] = r["evaluation_seconds"][name]
            if r["scheme"] == name:   # the trained scheme's entry, not the swap's (the same training)
                entry["train_seconds"] = r["train_seconds"]
        train = [r["train_seconds"] for _, _, r in items if "train_seconds" in r]
        if train:
            agg["train_seconds"] = float(sum(train))
            agg["checkpoints"] = [r["checkpoint"] for _, _, r in items if "checkpoint" in r]
        out.setdefault(pk, {})[name] = agg
    return out


def reduction(r: dict, base: dict) -> tuple[float, float]:
    """100 (m / m_TUCF - 1) and its 95 % half-width by the delta method (independent means: conservative for the
    paired draws we use)."""
    m, b = r["mse_mean"], base["mse_mean"]
    se_m, se_b = r["mse_ci95"] / 1.96, base["mse_ci95"] / 1.96
    ratio = m / b
    se = ratio * math.sqrt((se_m / m) ** 2 + (se_b / b) ** 2) if m > 0 and b > 0 else 0.0
    return 100 * (ratio - 1), 100 * 1.96 * se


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


def below(a: dict, b: dict) -> bool:
    """Whether ``a``'s MSE lies below ``b``'s beyond their 95 % CIs (``mse_ci95``): the report's test of an
    ordering (within the CIs otherwise)."""
    return a["mse_mean"] + a["mse_ci95"] < b["mse_mean"] - b["mse_ci95"]


def lowest_verdict(point: dict[str, dict], best: str = "gsrc", others: Sequence[str] = PAPER_FOUR) -> str:
    """'lowest' (below every other beyond the CIs), 'lowest within CIs', or 'not lowest' (some scheme below it
    beyond the CIs, or a lower mean)."""
    g = point[best]
    rest = [point[s] for s in others if s != best]
    if any(below(r, g) for r in rest):
        return "not lowest"
    if all(below(g, r) for r in rest):
        return "lowest"
    if all(g["mse_mean"] <= r["mse_mean"] for r in rest):
        return "lowest within CIs"
    return "tied within CIs"


def _tucf_of(res, key: str) -> dict:
    return res[key].get("tucf") or res[key.replace("-nobudget", "")]["tucf"]
