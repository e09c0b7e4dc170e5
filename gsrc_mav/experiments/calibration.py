"""The calibration of what the paper does not state: bandwidth B x the comparison's link for TUCF / VA-QOM, written
as calibration.{md,json,csv}, its figure and ``paper-fit.yaml``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..rl.config import DEFAULT_PRESET
from .aggregate import CURVES, reduction
from .figures import STYLES, _plt
from .jobs import run_points
from .plan import (
    DQN_SCHEMES,
    FIT,
    LABELS,
    LINK_READINGS,
    PAPER_FOUR,
    PAPER_REDUCTIONS,
    Job,
    Point,
    _scheme_jobs,
    check_preset,
    trained_episodes,
)
from .report import cost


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
    preset: str = DEFAULT_PRESET   # the DQN configuration every training uses (gsrc_mav.rl.config.preset)

    def __post_init__(self):
        check_preset(self.preset)

    def seeds_at(self, key: str) -> tuple[int, ...]:
        """Every B trains the same seeds (Section V's hard points are none of the calibration's)."""
        return self.train_seeds

    def members_at(self, key: str) -> int:
        return 1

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


def _cost_note(timings: list[dict[str, Any]]) -> str:
    c = cost(timings)
    train = f"{c['per_training']:.1f} core-s per training, " if c["trainings"] else ""
    return f" ({train}{c['per_run'] * 1e3:.2f} ms per evaluated run, measured by the jobs)"


def calibrate(cp: CalibrationPlan, out_dir: Path, command: str, executor=None, base_overrides: tuple[str, ...] = (),
              progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Run the grid, write calibration.{md,json,csv}, its figure and ``paper-fit.yaml`` (the closest point)."""
    jobs = calibration_jobs(cp, base_overrides)
    res, wall, executor_desc, timings = run_points(jobs, out_dir, executor, progress)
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
         "chosen": best, "points": slim, "jobs": timings}, indent=1) + "\n")
    fig = draw_calibration(rows, cp, out_dir / "fig_calibration.png")
    pct = lambda v, ci: "—" if math.isnan(v) else f"{v:+.2f} ± {ci:.2f} %"
    mse_ = lambda v, ci: "—" if math.isnan(v) else f"{v:.2f} ± {ci:.2f}"
    dqn = (f"DeepPro and GSRC: retrained at every B with seeds {', '.join(map(str, cp.train_seeds))}, "
           f"{trained_episodes(cp.preset, cp.episodes)} episodes each (DQN preset `{cp.preset}`), "
           f"{cp.dqn_runs or cp.runs} runs per seed (the first runs of "
           f"TUCF's draws)."
           if cp.train_seeds else "DeepPro and GSRC: not run (no training seeds): the VA-QOM column only.")
    lines = ["# Calibration of the constants the paper does not state", "", f"Command: `{command}`", "",
             f"Grid: B ∈ {{{', '.join(f'{b / 1e3:g}' for b in cp.bandwidths_hz)}}} kHz x the comparison's link for "
             f"TUCF and VA-QOM ({' / '.join(cp.readings)}), {cp.trajectory} trajectory, every other value the "
             f"`paper` scenario's. TUCF and VA-QOM: {cp.runs} runs per point. {dqn} "
             f"Executor: {executor_desc}. Wall time: {wall:.0f} s{_cost_note(timings)}.", "",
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
