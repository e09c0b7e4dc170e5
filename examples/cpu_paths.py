"""Two reproduce runs of one plan on two CPU paths (numpy's and torch's SIMD paths: the same seed trains another
network on each, docs/deeppro.md "Seeds on two CPU paths"), side by side at every DQN entry: each run's mean ± the
report's 95 % CI (training variance included), whether the other run's mean lies inside it, and each run's seed
spread (worst seed over best) against the floor worst <= max(2 x best, best + 1 m²).

    .venv/bin/python examples/cpu_paths.py docs/reproduce-full/results.json docs/reproduce-full-avx2/results.json

The last lines count the entries where each CI covers the other run's mean and where the spread is within the floor.

A 95 % CI of one run's mean covers an independent rerun's mean less often than 95 % of the time (two five-seed
means differ by sqrt(2) times one's standard error: P(|T_4| <= t_{0.975,4} / sqrt(2)) = 0.88 for five seeds), so
beside it the table tests the two runs against each other: their means' difference within the 95 % interval of a
difference of means (Welch: t at the Welch-Satterthwaite degrees of freedom times sqrt(s_A^2 / n_A + s_B^2 / n_B),
over the seeds' MSEs; both runs score on the same evaluation draws, so only training variance separates them).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from gsrc_mav.experiments.aggregate import SPREAD_FLOOR_M2, within_floor
from gsrc_mav.model.metrics import t975


def agree(sa: list[float], sb: list[float]) -> bool:
    """Whether two runs' seed MSEs have means within the 95 % interval of their difference (Welch's test)."""
    a, b = np.asarray(sa, float), np.asarray(sb, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return bool(a.mean() == b.mean())
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return bool(abs(a.mean() - b.mean()) <= t975(df) * math.sqrt(va + vb))


def inside(mean: float, entry: dict) -> bool:
    """``mean`` within ``entry``'s mean ± its CI."""
    return abs(mean - entry["mse_mean"]) <= entry["mse_ci95"]


def cpu_path(data: dict) -> str:
    """The run's CPU path as its jobs recorded it ("AVX512_ICL/AVX512"; "?" where none did)."""
    paths = {f"{p['numpy']}/{p['torch']}" for j in data.get("jobs", []) if (p := j.get("cpu_path"))}
    return " and ".join(sorted(paths)) or "?"


def dqn_entries(data: dict) -> dict[tuple[str, str], dict]:
    """(point, entry) -> entry of every trained entry of a run (its per-seed MSEs present)."""
    return {(point, name): e for point, schemes in data["points"].items() for name, e in schemes.items()
            if e.get("per_seed") and e.get("seeds_trained")}


def table(a: dict, b: dict) -> str:
    ea, eb = dqn_entries(a), dqn_entries(b)
    pa, pb = cpu_path(a), cpu_path(b)
    lines = [f"A: {pa}; B: {pb}", "",
             "| point | entry | seeds | A mean ± CI (m²) | B mean ± CI (m²) | B's mean in A's CI | A's mean in B's CI "
             "| the two agree (Welch) | A worst/best | B worst/best |", "|---|---|---|---|---|---|---|---|---|---|"]
    counts = {"a_covers": 0, "b_covers": 0, "agree": 0, "a_floor": 0, "b_floor": 0}
    keys = [k for k in ea if k in eb]
    for key in keys:
        x, y = ea[key], eb[key]
        sx, sy = [s["mse_mean"] for s in x["per_seed"]], [s["mse_mean"] for s in y["per_seed"]]
        cover = inside(y["mse_mean"], x), inside(x["mse_mean"], y)
        floor = within_floor(sx), within_floor(sy)
        same = agree(sx, sy)
        counts["agree"] += same
        counts["a_covers"] += cover[0]
        counts["b_covers"] += cover[1]
        counts["a_floor"] += floor[0]
        counts["b_floor"] += floor[1]
        seeds = f"{len(sx)}" if len(sx) == len(sy) else f"{len(sx)} / {len(sy)}"
        lines.append(f"| {key[0]} | {key[1]} | {seeds} | {x['mse_mean']:.2f} ± {x['mse_ci95']:.2f} | "
                     f"{y['mse_mean']:.2f} ± {y['mse_ci95']:.2f} | {'yes' if cover[0] else 'no'} | "
                     f"{'yes' if cover[1] else 'no'} | {'yes' if same else 'no'} | "
                     f"{max(sx) / min(sx):.2f}{'' if floor[0] else ' (beyond)'} | "
                     f"{max(sy) / min(sy):.2f}{'' if floor[1] else ' (beyond)'} |")
    n = len(keys)
    lines += ["", f"Entries: {n}. B's mean inside A's CI: {counts['a_covers']} of {n}; A's inside B's: "
                  f"{counts['b_covers']} of {n}; the two agree (Welch): {counts['agree']} of {n}. Seeds within the "
                  f"floor (worst <= max(2 x best, best + {SPREAD_FLOOR_M2:g} m²)): A {counts['a_floor']} of {n}, "
                  f"B {counts['b_floor']} of {n}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="results.json of one run")
    ap.add_argument("b", type=Path, help="results.json of the same plan on another CPU path")
    args = ap.parse_args(argv)
    try:
        a, b = (json.loads(p.read_text()) for p in (args.a, args.b))
        print(table(a, b))
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"cpu_paths: cannot read the two runs ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
