"""GSRC against DeepPro and the closed-loop ``feedback`` baseline at every Section V point of a reproduce run, as a
markdown table (docs/deeppro.md, "GSRC against what the BS knows").

Every point where TUCF, both DQNs and feedback over the DQNs' proactive link are in the run: the comparison points
(their ``feedback@proactive``; their ``feedback`` is single transmission) and the K_max / T_rep sweeps (every scheme
proactive there, so their ``feedback``), in the plan's order. Values are the report's: mean ± 95 % CI including
training variance (``mse_ci95``). GSRC is "lower" or "higher" than another scheme where the two differ by more than
the sum of their CIs (the report's test), else "within".

Beside it, where the run flew each DQN policy over the other scheme's link and queue (the comparison points'
swaps), the queue's own share with the policy held fixed: per training seed, the policy's MSE over GSRC's link and
queue (VA-QOM) less its MSE over DeepPro's (the latest queue), on the same draws, as the mean ± 95 % CI (Student's t)
of the seeds' differences. Paired, it is free of the training variance that the table's CIs carry.

    .venv/bin/python examples/ordering_table.py --results docs/reproduce-full/results.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from gsrc_mav.experiments import Plan, experiment_points
from gsrc_mav.experiments.aggregate import below
from gsrc_mav.experiments.plan import FEEDBACK_PROACTIVE
from gsrc_mav.experiments.report import fmt_mse
from gsrc_mav.model.metrics import ci95

HEADER = ("| point | TUCF | feedback (proactive) | DeepPro | GSRC | GSRC vs DeepPro | GSRC vs feedback |\n"
          "|---|---|---|---|---|---|---|")


def compare(a: dict, b: dict) -> str:
    """'lower', 'higher' (a's mean below or above b's by more than both CIs: aggregate.below) or 'within'."""
    return "lower" if below(a, b) else "higher" if below(b, a) else "within"


def feedback_name(point, schemes: dict) -> str | None:
    """The entry of feedback over the DQNs' proactive link at ``point``, None where the run has none."""
    if FEEDBACK_PROACTIVE in schemes:
        return FEEDBACK_PROACTIVE
    return "feedback" if point.all_proactive and "feedback" in schemes else None


def plan_of(data: dict) -> Plan:
    fields = {f.name for f in dataclasses.fields(Plan)}
    given = data["plan"]
    return Plan(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if k in fields})


def rows(data: dict) -> list[tuple[str, dict, dict, dict, dict]]:
    """(point, TUCF, feedback, DeepPro, GSRC) at every point of the run's plan that has all four."""
    points = data["points"]
    seen, out = set(), []
    for p in (p for ps in experiment_points(plan_of(data)).values() for p in ps):
        schemes = points.get(p.key, {})
        fb = feedback_name(p, schemes)
        if p.key in seen or fb is None or not all(s in schemes for s in ("tucf", "deeppro", "gsrc")):
            continue
        seen.add(p.key)
        out.append((p.key, schemes["tucf"], schemes[fb], schemes["deeppro"], schemes["gsrc"]))
    return out


def table(data: dict) -> str:
    lines = [HEADER]
    for key, tucf, fb, deeppro, gsrc in rows(data):
        lines.append(f"| {key} | {fmt_mse(tucf)} | {fmt_mse(fb)} | {fmt_mse(deeppro)} | {fmt_mse(gsrc)} | "
                     f"{compare(gsrc, deeppro)} | {compare(gsrc, fb)} |")
    return "\n".join(lines)


QUEUE_HEADER = ("| point | GSRC's policy: VA-QOM less latest (m²) | DeepPro's policy: VA-QOM less latest (m²) |\n"
                "|---|---|---|")


def queue_share(policy_on_vaqom: dict, policy_on_latest: dict) -> tuple[float, float]:
    """Mean and 95 % CI (Student's t) over the training seeds of one policy's MSE over VA-QOM less its MSE over the
    latest queue, seed by seed."""
    latest = {e["seed"]: e["mse_mean"] for e in policy_on_latest["per_seed"]}
    if sorted(latest) != sorted(e["seed"] for e in policy_on_vaqom["per_seed"]):
        raise ValueError("the two entries have different training seeds")
    d = np.array([e["mse_mean"] - latest[e["seed"]] for e in policy_on_vaqom["per_seed"]])
    return float(d.mean()), ci95(d)


def queue_table(data: dict) -> str:
    """The queue's share at every point with both swaps (GSRC's policy over DeepPro's link and queue is
    ``deeppro@gsrc``, DeepPro's over GSRC's ``gsrc@deeppro``)."""
    lines = [QUEUE_HEADER]
    for p in (p for ps in experiment_points(plan_of(data)).values() for p in ps):
        e = data["points"].get(p.key, {})
        if not all(k in e for k in ("gsrc", "deeppro", "deeppro@gsrc", "gsrc@deeppro")):
            continue
        cells = [queue_share(e["gsrc"], e["deeppro@gsrc"]), queue_share(e["gsrc@deeppro"], e["deeppro"])]
        lines.append(f"| {p.key} | " + " | ".join(f"{m:+.2f} ± {c:.2f}" for m, c in cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, required=True, help="a reproduce run's results.json")
    args = ap.parse_args(argv)
    try:
        data = json.loads(args.results.read_text())
        text = table(data)
        queue = queue_table(data)
        if queue.count("\n") > 1:
            text += "\n\n" + queue
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        print(f"ordering_table: {args.results}: not a reproduce results.json ({type(e).__name__}: {e})",
              file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
