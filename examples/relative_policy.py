"""Beyond the paper (issue 3, item 5): the relative-state DQN policies on trajectories they never saw.

The shipped ``deeppro-relative`` and ``gsrc-relative`` policies see S_i plus g_i - p_{i-1} and were trained on a
fresh random trajectory every episode (seeds drawn by the trainer). Here they fly the line (never a training
trajectory), random trajectories of fixed seeds, a figure-eight CSV and a QGroundControl .plan, against TUCF, the
closed-loop feedback baseline (over a single transmission and over the DQNs' proactive link), and, where one
exists, the paper-state policy trained on that very trajectory.

    .venv/bin/python examples/relative_policy.py [--runs 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from gsrc_mav.model.metrics import summarise
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.checkpoint import CHECKPOINT_DIR, CheckpointError, shipped_checkpoint
from gsrc_mav.sim.simulator import run_scheme

HERE = Path(__file__).parent
TRAJECTORIES = {
    "line": ["trajectory.kind=line"],
    "random seed 7": ["trajectory.kind=random", "trajectory.seed=7"],
    "random seed 11": ["trajectory.kind=random", "trajectory.seed=11"],
    "random seed 12": ["trajectory.kind=random", "trajectory.seed=12"],
    "figure8.csv": ["trajectory.kind=csv", f"trajectory.file={HERE / 'figure8.csv'}"],
    "square.plan": ["trajectory.kind=plan", f"trajectory.file={HERE / 'square.plan'}"],
}


def rows(runs: int, seed: int):
    for name, overrides in TRAJECTORIES.items():
        sc = load_scenario("paper", overrides)
        out = {}
        for scheme in ("tucf", "feedback"):
            out[scheme] = summarise(run_scheme(sc, scheme, runs, seed))
        # The closed loop over the DQNs' own proactive link (K_max repetitions): the like-for-like baseline.
        fp = dataclasses.replace(sc, schemes={**sc.schemes, "feedback": dataclasses.replace(sc.scheme("feedback"),
                                                                                           link="proactive")})
        out["feedback proactive"] = summarise(run_scheme(fp, "feedback", runs, seed))
        for scheme in ("deeppro", "gsrc"):
            rel = CHECKPOINT_DIR / f"{scheme}-relative.pt"
            if rel.is_file():
                out[f"{scheme} relative"] = summarise(run_scheme(sc, scheme, runs, seed,
                                                                 generator_kwargs={"checkpoint": str(rel)}))
            try:
                own = shipped_checkpoint(sc, sc.scheme(scheme))
            except CheckpointError:
                continue
            if own != rel:  # a paper-state policy trained on exactly this trajectory
                out[f"{scheme} paper-state"] = summarise(run_scheme(sc, scheme, runs, seed))
        yield name, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"MSE (m^2) mean ± 95 % CI over {args.runs} runs, seed {args.seed}; paper scenario otherwise")
    cols = ["tucf", "feedback", "feedback proactive", "deeppro relative", "gsrc relative", "deeppro paper-state",
            "gsrc paper-state"]
    print("| trajectory | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, out in rows(args.runs, args.seed):
        cells = [f"{out[c].mse_mean:.2f} ± {out[c].mse_ci95:.2f}" if c in out else "—" for c in cols]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
