"""A tiny `reproduce` (seconds): every file of Section V's output is written, the JSON has its keys, and every
number is finite."""

import csv
import json
import math

from gsrc_mav.sim.experiments import SCHEMES, Plan, reproduce


def test_tiny_reproduce_writes_figures_numbers_and_report(tmp_path):
    # 3 runs per point, 2 training episodes per retrained DQN (no gradient step: learning starts at 1 000
    # transitions), two K_max and two T_rep points: the pipeline, not the numbers.
    plan = Plan(runs=3, episodes=2, k_values=(1, 3), t_rep_values=(5e-5, 5e-4), workers=2, quick=True)
    out = reproduce(plan, tmp_path, "test")
    names = {p.name for p in tmp_path.iterdir()}
    assert {"report.md", "results.csv", "results.json", "error_over_time.csv", "fig_comparison_line.png",
            "fig_comparison_random.png", "fig_mse_k_t.png", "fig_ave_mse.png", "checkpoints"} <= names
    assert all((tmp_path / f).stat().st_size > 10_000 for f in names if f.endswith(".png"))
    data = json.loads((tmp_path / "results.json").read_text())
    assert {"plan", "wall_seconds", "rows", "points"} <= set(data)
    keys = {"line", "random", "line-nobudget", "random-nobudget", "k1-t5e-05", "k3-t5e-05", "k3-t0.0005"}
    assert set(data["points"]) == keys
    for point in ("k1-t5e-05", "k3-t5e-05", "k3-t0.0005"):
        assert set(data["points"][point]) == set(SCHEMES)        # feedback included everywhere
    for point in ("line", "random"):  # plus the policy swaps and feedback over the proactive link
        assert set(data["points"][point]) == {*SCHEMES, "deeppro@gsrc", "gsrc@deeppro", "feedback@proactive"}
        assert data["points"][point]["feedback@proactive"]["avg_transmissions"] > 2.0
        assert data["points"][point]["deeppro@gsrc"]["checkpoint"] == f"shipped: gsrc-{point}.pt"
    for row in data["rows"]:
        for k in ("mse_mean", "mse_ci95", "reduction_vs_tucf_pct", "avg_transmissions", "loss_rate"):
            assert math.isfinite(row[k]), (row["point"], row["scheme"], k)
    # The comparison uses the shipped checkpoints (they match the paper scenario); the sweeps retrain.
    assert data["points"]["line"]["deeppro"]["checkpoint"] == "shipped: deeppro-line.pt"
    assert data["points"]["random"]["gsrc"]["checkpoint"] == "shipped: gsrc-random.pt"
    assert data["points"]["k1-t5e-05"]["gsrc"]["checkpoint"] == "checkpoints/k1-t5e-05-gsrc.pt"
    # K_max = 1 sends once; K_max = 3 at T_rep = 5e-4 s sends more than once per command.
    assert data["points"]["k1-t5e-05"]["tucf"]["avg_transmissions"] == 1.0
    assert data["points"]["k3-t0.0005"]["tucf"]["avg_transmissions"] > 1.0
    with open(tmp_path / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == len(data["rows"])
    report = (tmp_path / "report.md").read_text()
    for text in ("-86.92 %", "-40.61 %", "-91.51 %", "Every assumption", "feedback", "budget: false",
                 "Swapping policies measures it", "Over the same proactive link"):
        assert text in report, text
    assert out["report"].endswith("report.md") and len(out["figures"]) == 4
