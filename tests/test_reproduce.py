"""A tiny `reproduce` and a tiny calibration (seconds): every file is written, results.json holds per point the
scheme, digest, seeds, MSE and both CIs, the seed pooling is the arithmetic it claims, the Ray executor gives the
local executor's numbers, and the calibrated scenario moves nothing the paper states. The statistics helpers are
checked against hand computations."""

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.experiments import (
    PAPER_REDUCTIONS,
    SCHEMES,
    CalibrationPlan,
    Plan,
    aggregate,
    calibrate,
    distance,
    experiment_points,
    lowest_verdict,
    reduction,
    reproduce,
    reproduce_jobs,
    seed_failures,
    seed_spread,
    trend_verdict,
)
from gsrc_mav.experiments.executors import ExecutorError, LocalExecutor, make_executor
from gsrc_mav.experiments.jobs import same_trainings, training_groups
from gsrc_mav.experiments.report import _dqn_sizes, _dqn_state, _state_reading, cost
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.rl.config import DEFAULT_PRESET

# 3 runs per point, 2 training episodes (no gradient step: learning starts at 1 000 transitions), two training
# seeds, K_max in {1, 3} at T_rep = 5e-5 s: the pipeline, not the numbers.
TINY = Plan(runs=3, episodes=2, train_seeds=(1, 2), k_values=(1, 3), t_rep_values=(5e-5,), quick=True,
            hard_points=())
T975_1 = 12.706   # Student's t, 97.5 %, one degree of freedom


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    summary = reproduce(TINY, out, "test", LocalExecutor(2))
    return out, summary, json.loads((out / "results.json").read_text())


def test_tiny_reproduce_writes_figures_numbers_and_report(tiny):
    out, summary, data = tiny
    names = {p.name for p in out.iterdir()}
    figs = {"fig_comparison_line.png", "fig_comparison_random.png", "fig_comparison_fit-line.png",
            "fig_comparison_fit-random.png", "fig_mse_k_t.png", "fig_ave_mse.png"}
    assert figs | {"report.md", "results.csv", "results.json", "error_over_time.csv", "checkpoints"} <= names
    assert all((out / f).stat().st_size > 10_000 for f in figs)
    assert {"plan", "executor", "wall_seconds", "rows", "points", "jobs"} <= set(data) and data["wall_seconds"] > 0
    assert data["plan"]["preset"] == DEFAULT_PRESET == "robust-long-relative-last"
    report = (out / "report.md").read_text()
    assert "(DQN preset `robust-long-relative-last`)" in report and "(the branched head" in report
    # the default DQNs see the relative state, and the report says so where it names their state
    assert "the next waypoint relative to the UAV" in report and "it never sees the target" not in report
    assert set(data["points"]) == {"line", "random", "fit-line", "fit-random", "line-nobudget", "random-nobudget",
                                   "k1-t5e-05", "k3-t5e-05"}
    for point in ("line", "fit-random"):   # plus the policy swaps and feedback over the proactive link
        assert set(data["points"][point]) == {*SCHEMES, "deeppro@gsrc", "gsrc@deeppro", "feedback@proactive"}
        assert data["points"][point]["feedback@proactive"]["avg_transmissions"] > 2.0
    assert set(data["points"]["k1-t5e-05"]) == set(SCHEMES)
    for row in data["rows"]:
        for k in ("mse_mean", "mse_ci95", "mse_ci95_eval", "reduction_vs_tucf_pct", "avg_transmissions", "seconds"):
            assert math.isfinite(row[k]), (row["point"], row["scheme"], k)
    with open(out / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == len(data["rows"])
    # One checkpoint per point, DQN scheme and training seed: 5 points train DeepPro and GSRC (not the
    # budget: false ones, which train GSRC only; not k3-t5e-05, whose DQNs are the line's).
    assert len(list((out / "checkpoints").glob("*.pt"))) == 2 * (5 * 2 + 2 * 1)
    # K_max = 1 sends once; the sweeps give TUCF the proactive link as well.
    assert data["points"]["k1-t5e-05"]["tucf"]["avg_transmissions"] == 1.0
    assert data["points"]["k3-t5e-05"]["tucf"]["avg_transmissions"] > 1.0
    report = (out / "report.md").read_text()
    for text in ("-86.92 %", "-40.61 %", "-91.51 %", "`paper-fit`", "Every assumption", "budget: false",
                 "Swapping policies measures it", "tested on our CIs", "held", "eval ±", "Seed spread",
                 "s per training", "ms per evaluated run", "24 trainings (k3-t5e-05's DQNs are line's"):
        assert text in report, text
    # The DQN line says what train_policy trained with (the default preset), not a fixed text.
    assert "32 episodes side by side, 8 gradient steps of 128 transitions" in report
    assert "RMSprop lr 0.001" in report and "Huber TD loss (delta 1)" in report
    assert "Q-network 10 (the relative state S_i, g_i - p_{i-1}, m_{i-1} T: beyond the paper) -> 64 -> 64" in report
    ckpt_meta = json.loads(next((out / "checkpoints").glob("line-deeppro-s1.json")).read_text())
    assert ckpt_meta["hyperparameters"]["learning_rate"] == 1e-3
    assert "--preset robust-long-relative-last " in ckpt_meta["command"]
    assert ckpt_meta["hyperparameters"]["observation"] == "relative-last"
    assert summary["report"].endswith("report.md") and len(summary["figures"]) == 6


def test_results_record_scheme_digest_seeds_and_both_cis_per_point(tiny):
    _, _, data = tiny
    line = data["points"]["line"]
    assert line["tucf"]["digest"] == load_scenario("paper", ["trajectory.kind=line"]).digest()
    assert data["points"]["fit-line"]["tucf"]["digest"] == load_scenario("paper-fit", ["trajectory.kind=line"]).digest()
    assert line["tucf"]["seeds_trained"] == [] and line["tucf"]["mse_ci95_eval"] == line["tucf"]["mse_ci95"]
    for scheme in ("deeppro", "gsrc", "deeppro@gsrc"):
        r = line[scheme]
        assert r["seeds_trained"] == [1, 2] and [s["seed"] for s in r["per_seed"]] == [1, 2]
        a, b = (s["mse_mean"] for s in r["per_seed"])
        assert math.isclose(r["mse_mean"], (a + b) / 2)
        assert math.isclose(r["mse_ci95_training"], T975_1 * abs(a - b) / 2, rel_tol=1e-9)
        assert math.isclose(r["mse_ci95_eval"], np.mean([s["mse_ci95"] for s in r["per_seed"]]))
        assert math.isclose(r["mse_ci95"], math.hypot(r["mse_ci95_training"], r["mse_ci95_eval"]))
        assert r["seconds"] > 0 and len(r["checkpoints"]) == 2   # a swap names the policies it flew
        for s in r["per_seed"]:   # each seed's own evaluation, as the job measured it
            assert {"mse_mean", "mse_ci95", "avg_transmissions", "loss_rate", "aoi_mean", "runs",
                    "eval_seconds"} <= set(s) and s["runs"] == TINY.runs and s["eval_seconds"] > 0
        worst = max(s["mse_mean"] for s in r["per_seed"])
        best = min(s["mse_mean"] for s in r["per_seed"])
        assert math.isclose(r["seed_spread"], worst / best)
    assert all(s["train_seconds"] > 0 for s in line["gsrc"]["per_seed"])
    assert all("train_seconds" not in s for s in line["deeppro@gsrc"]["per_seed"])   # the same training as gsrc's
    # Every job timed itself: TUCF, VA-QOM, feedback, feedback@proactive, and 2 schemes x 2 seeds trained.
    jobs = [j for j in data["jobs"] if j["point"] == "line"]
    assert len(jobs) == 3 + 1 + 2 * 2 and all(j["eval_seconds"] > 0 for j in jobs)
    assert all(j["train_seconds"] > 0 and j["runs_evaluated"] == 2 * TINY.runs for j in jobs if j["train_seed"])


@pytest.mark.timeout(900)   # a Ray instance starts in seconds, but in minutes on a loaded 2-core machine
def test_ray_executor_gives_the_local_executors_numbers(tiny, tmp_path):
    pytest.importorskip("ray")
    _, _, local = tiny
    # The same jobs minus the paper-fit comparison and the K_max = 1 point: each job is a pure function of its
    # inputs, so every point Ray runs must equal the local run's, number for number.
    plan = dataclasses.replace(TINY, fit=None, k_values=(3,))
    reproduce(plan, tmp_path, "test", make_executor("ray", workers=2))
    remote = json.loads((tmp_path / "results.json").read_text())
    assert remote["executor"] == "local Ray instance, 2 CPUs"

    def numbers(obj):  # everything but the times measured
        if isinstance(obj, dict):
            return {k: numbers(v) for k, v in obj.items() if "seconds" not in k}
        if isinstance(obj, list):
            return [numbers(v) for v in obj]
        return obj

    assert set(remote["points"]) == {"line", "random", "line-nobudget", "random-nobudget", "k3-t5e-05"}
    assert numbers(remote["points"]) == numbers({k: local["points"][k] for k in remote["points"]})
    assert numbers(remote["rows"]) == numbers([r for r in local["rows"] if r["point"] in remote["points"]])


def test_aggregate_pools_seeds_by_hand():
    curve = {"error_times": [0.0, 1.0], "lag": [0, 0], "track": [], "target": [], "digest": "d", "runs": 4,
             "avg_transmissions": 2.0, "loss_rate": 0.1, "aoi_mean": 1e-3, "aoi_p95": 2e-3}
    # Each seed flew its share of the curve's runs: seed 1 two runs, seeds 2 and 3 one each.
    shares = ([[1.0, 0.0], [3.0, 0.0]], [[4.0, 1.0]], [[4.0, 3.0]])
    per_seed = [{**curve, "mse_mean": m, "mse_ci95": 0.3, "error_values": np.array(v)}
                for m, v in zip((1.0, 2.0, 3.0), shares)]
    r = aggregate(per_seed, [1, 2, 3])
    # sd of (1, 2, 3) is 1; t_{0.975, 2} = 4.303.
    assert r["mse_mean"] == 2.0 and math.isclose(r["mse_ci95_training"], 4.303 / math.sqrt(3))
    assert math.isclose(r["mse_ci95_eval"], 0.3)
    assert math.isclose(r["mse_ci95"], math.sqrt((4.303 / math.sqrt(3)) ** 2 + 0.09))
    # The curve over the four runs: at t = 0 the errors 1, 3, 4, 4 (mean 3, sd sqrt(2)), at t = 1 0, 0, 1, 3
    # (mean 1, sd sqrt(2)); t_{0.975, 3} = 3.182.
    assert r["error_runs"] == 4 and r["error_mean"] == [3.0, 1.0]
    assert np.allclose(r["error_ci95"], 3.182 * math.sqrt(2) / 2) and "error_values" not in r
    fixed = aggregate([{**per_seed[0]}], [None])
    assert fixed["mse_ci95"] == fixed["mse_ci95_eval"] == 0.3 and fixed["seeds_trained"] == []
    assert "error_values" not in fixed


def test_a_dqns_seeds_share_out_the_curve_runs_of_a_fixed_scheme():
    plan = dataclasses.replace(TINY, runs=200, train_seeds=(1, 2, 3))
    jobs = [j for j in reproduce_jobs(plan) if j.point.key == "line"]
    # 200 runs over 3 seeds: 67, 67, 66, together the fixed schemes' runs 0..199; no curves for the swaps' or
    # feedback@proactive's jobs (not drawn), nor at any point Fig. Comparison does not show.
    assert [j.curve_runs for j in jobs if j.scheme == "gsrc"] == [(0, 67), (67, 134), (134, 200)]
    assert {j.curve_runs for j in jobs if j.scheme in ("tucf", "vaqom", "feedback")} == {(0, 200)}
    assert [j.curve_runs for j in jobs if j.scheme == "feedback@proactive"] == [None]
    few = [j.curve_runs for j in reproduce_jobs(dataclasses.replace(plan, runs=2)) if j.point.key == "line"
           and j.scheme == "deeppro"]
    assert few == [(0, 1), (1, 2), None]   # more seeds than runs: the third flies none
    assert all(j.curve_runs is None for j in reproduce_jobs(plan) if not j.point.key.startswith(("line", "random",
                                                                                                    "fit-"))
               or j.point.key.endswith("-nobudget"))


def test_reduction_and_distance_by_hand():
    red, ci = reduction({"mse_mean": 25.0, "mse_ci95": 1.96}, {"mse_mean": 100.0, "mse_ci95": 1.96 * 4})
    # ratio 0.25, relative SEs 1/25 and 4/100: se = 0.25 * sqrt(0.04^2 + 0.04^2).
    assert red == -75.0 and math.isclose(ci, 100 * 1.96 * 0.25 * 0.04 * math.sqrt(2))
    assert math.isclose(distance({"vaqom": -40.61, "deeppro": -80.0, "gsrc": -95.51}), 6.92)
    assert distance(dict(PAPER_REDUCTIONS)) == 0.0


def test_trend_verdicts_on_cis():
    assert trend_verdict([10, 8, 6], [0.5, 0.5, 0.5], -1) == (True, "held")
    ok, txt = trend_verdict([10, 10.5, 6], [1, 1, 1], -1)     # a rise within the CIs does not break a fall
    assert ok and "1->2 reversed within its CIs" in txt
    ok, txt = trend_verdict([10, 14, 6], [1, 1, 1], -1)       # a rise beyond them does
    assert not ok and "1->2" in txt
    assert not trend_verdict([10, 9.5], [1, 1], -1)[0]        # first and last overlap
    assert trend_verdict([1, 2, 4], [0.1, 0.1, 0.1], +1)[0]


def test_seeds_above_tucf_are_named_with_the_median_beside_the_mean_and_the_spread_per_point():
    plan = Plan.quick_plan()
    exps = experiment_points(plan)
    keys = {p.key for ps in exps.values() for p in ps}
    seeds = lambda *m: {"mse_mean": float(np.mean(m)), "per_seed": [{"seed": i + 1, "mse_mean": x}
                                                                   for i, x in enumerate(m)]}
    res = {k: {"tucf": {"mse_mean": 100.0}, "deeppro": seeds(10, 20, 30), "gsrc": seeds(12, 20, 30)} for k in keys}
    lines = seed_failures(res, exps)
    assert lines[0] == "Seeds scoring above TUCF at their point: none."
    # Worst over best by hand: DeepPro 30 / 10 = 3, GSRC 30 / 12 = 2.5, at every point: both beyond the floor
    # (30 > max(2 x 10, 10 + 1) and > max(24, 13)).
    key = exps["comparison"][0].key
    beyond = " (beyond the floor)"
    assert (f"| {key} | 30.00 (seed 3) / 10.00 (seed 1) = 3.00{beyond} | 30.00 (seed 3) / 12.00 (seed 1) = "
            f"2.50{beyond} |") in lines
    assert len([r for r in lines if r.startswith("| ") and "= 3.00" in r]) == len(keys)
    n = 2 * len(keys)
    assert lines[-2].startswith(f"The aim (docs/deeppro.md): every seed within max(2 x best, best + 1 m²); met at 0 of "
                                f"{n} DQN entries; beyond it: ")
    # Below 1 m² the absolute floor holds: 0.2, 1.1, 0.5 is 5.5x but 1.1 <= 0.2 + 1.
    res[key]["deeppro"] = seeds(0.2, 1.1, 0.5)
    lines = seed_failures(res, exps)
    assert f"| {key} | 1.10 (seed 2) / 0.20 (seed 1) = 5.50 | 30.00" in "\n".join(lines)
    assert f"met at 1 of {n} DQN entries" in lines[-2]
    res[key]["deeppro"] = seeds(10, 20, 30)
    res[key]["gsrc"] = seeds(10, 500, 30)          # seed 2 flies worse than TUCF: mean 180, median 30
    lines = seed_failures(res, exps)
    rows = [r for r in lines if r.startswith(f"| {key} | GSRC")]
    assert rows == [f"| {key} | GSRC | 180.00 | 30.00 | 2 (500) of 3 (TUCF 100.00) |"]
    assert "none" not in lines[0]
    assert (f"| {key} | 30.00 (seed 3) / 10.00 (seed 1) = 3.00{beyond} | 500.00 (seed 2) / 10.00 (seed 1) = "
            f"50.00{beyond} |") in lines
    # A point trained for GSRC only (budget: false) shows a dash for DeepPro.
    nb = exps["nobudget"][0].key
    del res[nb]["deeppro"]
    assert f"| {nb} | — | 30.00 (seed 3) / 12.00 (seed 1) = 2.50{beyond} |" in seed_failures(res, exps)


def test_seed_spread_and_costs_by_hand():
    r = {"per_seed": [{"seed": 1, "mse_mean": 4.0}, {"seed": 2, "mse_mean": 1.0}, {"seed": 3, "mse_mean": 2.0}]}
    worst, best, ratio = seed_spread(r)
    assert (worst["seed"], best["seed"], ratio) == (1, 2, 4.0)
    job = lambda seed, train, ev, runs, n=1: {"train_seed": seed, "episodes": 10 if seed else 0, "train_seconds": train,
                                              "eval_seconds": ev, "runs_evaluated": runs, "evaluations": n}
    c = cost([job(1, 20.0, 3.0, 200, 2), job(2, 40.0, 1.0, 100), job(None, 0.0, 0.5, 100)])
    # Trainings (20 + 40) / 2 = 30 s, per episode 60 / 20 = 3 s; runs (3 + 1 + 0.5) / 400, DQN 4 / 300, fixed 0.5 / 100.
    assert c["trainings"] == 2 and c["per_training"] == 30.0 and c["per_episode"] == 3.0
    assert math.isclose(c["per_run"], 4.5 / 400) and math.isclose(c["per_run_dqn"], 4 / 300)
    assert math.isclose(c["per_run_fixed"], 0.005) and c["evaluated_runs"] == 400


def test_lowest_verdicts_on_cis():
    pt = lambda g, d: {"tucf": {"mse_mean": 100, "mse_ci95": 1}, "vaqom": {"mse_mean": 90, "mse_ci95": 1},
                       "deeppro": {"mse_mean": d, "mse_ci95": 1}, "gsrc": {"mse_mean": g, "mse_ci95": 1}}
    assert lowest_verdict(pt(10, 20)) == "lowest"
    assert lowest_verdict(pt(10, 11)) == "lowest within CIs"
    assert lowest_verdict(pt(11, 10)) == "tied within CIs"
    assert lowest_verdict(pt(20, 10)) == "not lowest"


def test_tiny_calibration_writes_the_table_and_a_fit_that_moves_only_unstated_constants(tmp_path):
    cp = CalibrationPlan(bandwidths_hz=(150e3, 1e6), runs=3, episodes=2, train_seeds=(1, 2))
    out = calibrate(cp, tmp_path, "test")
    data = json.loads((tmp_path / "calibration.json").read_text())
    rows = data["rows"]
    assert [(r["bandwidth_hz"], r["reading"]) for r in rows] == [(150e3, "single"), (150e3, "proactive"),
                                                                 (1e6, "single"), (1e6, "proactive")]
    for r in rows:
        # The table's reductions and distance follow from its own MSEs.
        reds = {s: 100 * (r[f"{s}_mse"] / r["tucf_mse"] - 1) for s in PAPER_REDUCTIONS}
        assert all(math.isclose(r[f"{s}_pct"], reds[s]) for s in reds)
        assert math.isclose(r["distance_pp"], max(abs(reds[s] - PAPER_REDUCTIONS[s]) for s in reds))
    # One training per B serves both readings: the DQN schemes' link does not change with the reading.
    assert rows[0]["gsrc_mse"] == rows[1]["gsrc_mse"] and rows[2]["deeppro_mse"] == rows[3]["deeppro_mse"]
    assert data["points"]["B150k-proactive"]["tucf"]["avg_transmissions"] > 1.0
    assert data["points"]["B150k-single"]["tucf"]["avg_transmissions"] == 1.0
    best = min(rows, key=lambda r: (r["distance_pp"], r["rms_pp"]))
    assert data["chosen"] == best and len(list((tmp_path / "checkpoints").glob("*.pt"))) == 2 * 2 * 2
    fit = load_scenario(str(tmp_path / "paper-fit.yaml")).to_dict()
    paper = load_scenario("paper").to_dict()
    changed = {k for k in paper if paper[k] != fit[k]}
    assert changed <= {"name", "channel", "schemes", "base_dir"}
    assert {k for k in paper["channel"] if paper["channel"][k] != fit["channel"][k]} <= {"bandwidth_hz"}
    assert fit["channel"]["bandwidth_hz"] == best["bandwidth_hz"]
    assert fit["schemes"]["tucf"]["link"] == fit["schemes"]["vaqom"]["link"] == best["reading"]
    assert fit["schemes"]["deeppro"] == paper["schemes"]["deeppro"]
    assert "distance" in (tmp_path / "paper-fit.yaml").read_text().splitlines()[4]
    assert (tmp_path / "fig_calibration.png").stat().st_size > 10_000 and out["jobs"] == 4 * 2 + 2 * 2 * 2


def test_fixed_only_calibration_gives_the_vaqom_column_and_no_fit(tmp_path):
    out = calibrate(CalibrationPlan(bandwidths_hz=(150e3,), runs=2, train_seeds=()), tmp_path, "test")
    rows = json.loads((tmp_path / "calibration.json").read_text())["rows"]
    assert out["jobs"] == 4 and out["scenario"] is None and not (tmp_path / "paper-fit.yaml").exists()
    for r in rows:
        assert math.isnan(r["deeppro_pct"]) and math.isnan(r["gsrc_mse"])
        assert math.isclose(r["distance_pp"], abs(r["vaqom_pct"] - PAPER_REDUCTIONS["vaqom"]))
    assert "not run (no training seeds)" in (tmp_path / "calibration.md").read_text()


def test_builtin_paper_fit_differs_from_paper_only_where_the_paper_is_silent():
    fit, paper = load_scenario("paper-fit").to_dict(), load_scenario("paper").to_dict()
    assert {k for k in paper if paper[k] != fit[k]} <= {"name", "channel", "schemes"}
    assert {k for k in paper["channel"] if paper["channel"][k] != fit["channel"][k]} <= {"bandwidth_hz"}


@pytest.mark.parametrize("args, needle", [
    (["--train-seeds", "1,1"], "--train-seeds"),
    (["--train-seeds", "x"], "--train-seeds"),
    (["--bandwidths-khz", "0,100"], "--bandwidths-khz"),
    (["--bandwidths-khz", "100"], "--bandwidths-khz needs --calibrate"),
    (["--ray-address", "auto"], "--ray-address needs --executor ray"),
    (["--fixed-only"], "--fixed-only needs --calibrate"),
    (["--executor", "slurm"], "--executor"),
    (["--preset", "nonesuch"], "--preset"),
    (["--hard-points", "fit-line"], "--hard-points"),
    (["--hard-points", "fit-line=8"], "--hard-points"),
    (["--hard-points", "fit-line=0x2"], "--hard-points"),
    (["--hard-points", "fit-line=8x2,fit-line=9x1"], "--hard-points"),
    (["--hard-points", "nowhere=8x1"], "hard_points names no point of this plan: nowhere"),
    (["--hard-points", "fit-line=3x2"], "point 'fit-line': 3 seeds is fewer than the 5 training seeds"),
    (["--calibrate", "--hard-points", "fit-line=8x2"], "--hard-points is Section V's"),
])
def test_reproduce_rejects_bad_arguments_with_one_line(args, needle, tmp_path, capsys):
    try:
        rc = main(["reproduce", "--out", str(tmp_path / "o"), *args])
    except SystemExit as e:   # argparse's own errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and not (tmp_path / "o").exists(), err
    assert len(err.strip().splitlines()) <= 2   # argparse prints its usage line before the error


def test_a_plan_names_a_known_dqn_preset():
    with pytest.raises(ScenarioError, match="dqn.preset"):
        Plan(preset="nonesuch")
    with pytest.raises(ScenarioError, match="dqn.preset"):
        CalibrationPlan(preset="nonesuch")
    assert Plan().preset == DEFAULT_PRESET and CalibrationPlan().preset == DEFAULT_PRESET


def test_make_executor_names_the_known_ones():
    with pytest.raises(ExecutorError, match="known: local, ray"):
        make_executor("slurm")


def test_bench_evaluate_times_the_forward_passes_of_a_dqn_only(capsys):
    assert main(["bench", "evaluate", "--runs", "6", "--track-runs", "2", "--scheme", "tucf,gsrc", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["runs"] == 6 and out["track_runs"] == 2
    tucf, gsrc = out["schemes"]["tucf"], out["schemes"]["gsrc"]
    assert tucf["summary_forward_s"] == tucf["curves_forward_s"] == 0.0   # a planned scheme has no Q-network
    assert 0 < gsrc["summary_forward_s"] < gsrc["summary_s"] and 0 < gsrc["curves_forward_s"] < gsrc["curves_s"]
    for r in (tucf, gsrc):
        assert r["with_curves_over_without"] == pytest.approx((r["summary_s"] + r["curves_s"]) / r["summary_s"])
        assert r["curves_ms_per_run"] == pytest.approx(1e3 * r["curves_s"] / 2)


def test_a_dqn_job_that_repeats_anothers_training_is_not_run_and_takes_its_numbers(tiny):
    # The sweeps' K_max = 3, T_rep = 5e-5 is the comparison's line for the DQNs (the same link and queue; only
    # TUCF's and VA-QOM's links differ, which no DQN reads): those jobs, and only those, repeat the line's.
    for plan in (Plan(), TINY):
        jobs = reproduce_jobs(plan)
        repeats = same_trainings(jobs, training_groups(jobs))
        assert {(jobs[i].point.key, jobs[i].scheme, jobs[i].train_seed, jobs[o].point.key, jobs[o].train_seed)
                for i, o in repeats.items()} == {("k3-t5e-05", s, seed, "line", seed)
                                                 for s in ("deeppro", "gsrc") for seed in plan.train_seeds}
    out, _, data = tiny
    for scheme in ("deeppro", "gsrc"):
        k3, line = data["points"]["k3-t5e-05"][scheme], data["points"]["line"][scheme]
        assert k3["mse_mean"] == line["mse_mean"] and k3["mse_ci95"] == line["mse_ci95"]
        assert k3["digest"] != line["digest"]        # each point names its own scenario
        timings = [j for j in data["jobs"] if j["point"] == "k3-t5e-05" and j["scheme"] == scheme]
        assert [j["same_as"] for j in timings] == ["line", "line"] and all(j["train_seconds"] == 0 for j in timings)
    # TUCF is not repeated: the sweep gives it the proactive link
    assert data["points"]["k3-t5e-05"]["tucf"]["mse_mean"] != data["points"]["line"]["tucf"]["mse_mean"]
    assert not (out / "checkpoints" / "k3-t5e-05-gsrc-s1.pt").exists()


def test_the_report_names_the_state_each_preset_trains_on():
    # robust-long learns on the paper's S_i (4 inputs), robust-long-relative adds g_i - p_{i-1} (7 inputs): the
    # assumptions and the reading of why we differ say which, from the preset, not a fixed text.
    assert "relative" not in _dqn_state("paper") and "g_i - p_{i-1}" in _dqn_state("relative")
    assert "queue still holds" in _dqn_state("relative-queue") and "queue" not in _dqn_state("relative")
    assert "Q-network 4 -> 64 -> 64" in _dqn_sizes("robust-long")
    assert "Q-network 7 (the relative state" in _dqn_sizes("robust-long-relative")
    # the default: m_{i-1} T too, and its gamma named as ours
    assert "the command the BS sent last" in _dqn_state("relative-last") and "sent last" not in _dqn_state("relative")
    assert "Q-network 10 (the relative state S_i, g_i - p_{i-1}, m_{i-1} T" in _dqn_sizes("robust-long-relative-last")
    assert "gamma 0.9 (paper: 0.1; ours" in _dqn_sizes("robust-long-relative-last")
    assert "gamma 0.1 (paper)" in _dqn_sizes("robust-long-relative")
    assert "it never sees the target" in _state_reading("paper")
    relative = _state_reading("relative")
    assert "it never sees the target" not in relative and "g_i - p_{i-1}" in relative


def test_a_hard_point_trains_more_seeds_counting_on_from_every_points_and_members():
    plan = Plan(train_seeds=(3, 4, 5), hard_points=(("fit-line", 6, 2), ("line-nobudget", 3, 1)))
    assert plan.seeds_at("fit-line") == (3, 4, 5, 6, 7, 8) and plan.seeds_at("line") == (3, 4, 5)
    assert plan.seeds_at("line-nobudget") == (3, 4, 5)
    jobs = reproduce_jobs(plan)
    seeds = {(j.point.key, j.scheme): [] for j in jobs if j.train_seed is not None}
    for j in jobs:
        if j.train_seed is not None:
            seeds[(j.point.key, j.scheme)].append(j.train_seed)
    assert seeds[("fit-line", "deeppro")] == seeds[("fit-line", "gsrc")] == [3, 4, 5, 6, 7, 8]
    assert all(v == [3, 4, 5] for k, v in seeds.items() if k[0] != "fit-line")
    # The six seeds share out fit-line's 200 curve runs: 34, 34, 33, 33, 33, 33.
    shares = [j.curve_runs for j in jobs if j.point.key == "fit-line" and j.scheme == "gsrc"]
    assert shares == [(0, 34), (34, 68), (68, 101), (101, 134), (134, 167), (167, 200)]
    assert {j.members for j in jobs if j.point.key == "fit-line" and j.train_seed} == {2}
    assert {j.members for j in jobs if j.point.key != "fit-line"} == {1}
    assert plan.seeds_note() == "seeds 3, 4, 5 (fit-line: seeds 3-8, each the best of 2 members)"
    assert Plan().seeds_note() == "seeds 1-5 (line-nobudget: seeds 1-10, each the best of 3 members)"
    assert Plan.quick_plan().hard_points == ()


def test_a_hard_points_job_trains_each_seed_as_the_best_of_its_members():
    # One seed at a hard point with 2 members, 2 episodes each (no gradient step): the checkpoint is member 2 s or
    # 2 s + 1's network (the better on held-out draws), its configuration records members = 2, and the command that
    # remakes it says so.
    from gsrc_mav.experiments.jobs import run_job
    from gsrc_mav.experiments.plan import Job, Point

    point = Point("line-nobudget", ("trajectory.kind=line", "queue.budget=false"))
    job = Job(point, "gsrc", 3, runs=3, eval_seed=0, episodes=2, members=2)
    [out] = run_job(job)
    meta = json.loads(out["files"]["line-nobudget-gsrc-s3.json"])
    assert meta["hyperparameters"]["members"] == 2 and "--members 2" in meta["command"]
    assert [m["seed"] for m in meta["members"]["members"]] == [6, 7] and meta["members"]["kept_seed"] in (6, 7)
