"""The JSON interfaces of docs/design.md §5 and their determinism."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.model.trajectories import build_trajectory


def cli(*args):
    p = subprocess.run([sys.executable, "-m", "gsrc_mav", *args], capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr.decode()
    return p.stdout


def test_simulate_json_is_byte_identical_for_the_same_seed():
    args = ("simulate", "--scheme", "tucf,vaqom", "--runs", "30", "--seed", "4", "--json")
    a, b = cli(*args), cli(*args)
    assert a == b
    out = json.loads(a)
    assert set(out) == {"scenario", "results"}
    for name in ("tucf", "vaqom"):
        r = out["results"][name]
        assert {"mse_mean", "mse_ci95", "avg_transmissions", "loss_rate", "runs"} <= set(r)
        assert r["runs"] == 30 and r["avg_transmissions"] == 1.0
    assert out["scenario"]["link"]["k_max"] == 3 and out["scenario"]["channel"]["a"] == 9.61
    assert cli(*args[:-2], "5", "--json") != a


def test_simulate_set_overrides_reach_the_resolved_scenario():
    out = json.loads(cli("simulate", "--scheme", "tucf", "--runs", "2", "--json", "--set", "link.k_max=2",
                         "--set", "schemes.tucf.link=proactive"))
    assert out["scenario"]["schemes"]["tucf"]["link"] == "proactive"
    assert 1.0 < out["results"]["tucf"]["avg_transmissions"] <= 2.0


def test_channel_json_at_p0():
    out = json.loads(cli("channel", "--at", "80,80,20", "--samples", "40000", "--seed", "1", "--json"))
    assert set(out) == {"loss_rate", "p_los", "mean_delay_s", "snr_db_mean_los", "snr_db_mean_nlos"}
    assert out["loss_rate"] == pytest.approx(0.1097, abs=0.006)
    assert out["p_los"] == pytest.approx(0.1001, abs=0.006)
    assert out["snr_db_mean_los"] == pytest.approx(33.37, abs=0.3)
    assert out["snr_db_mean_nlos"] == pytest.approx(14.37, abs=0.1)
    # Eq. 4 averaged over decoded draws lies between t_CC at the mean LoS SNR (75 us) and at threshold (380 us).
    assert 75e-6 < out["mean_delay_s"] < 380e-6


def test_random_trajectory_is_seeded_and_stays_inside_the_disk():
    sc = load_scenario("paper", ["trajectory.kind=random", "trajectory.radius=120", "timing.n_tti=2000"])
    wp = build_trajectory(sc).waypoints
    assert np.all(np.linalg.norm(wp[:, :2], axis=1) <= 120 + 1e-9)
    np.testing.assert_array_equal(wp, build_trajectory(sc).waypoints)
    steps = np.diff(wp, axis=0) / 1e-3
    assert set(np.abs(steps[:, :2]).ravel()) <= {float(v) for v in range(0, 5001, 1000)}
    other = load_scenario("paper", ["trajectory.kind=random", "trajectory.seed=8"])
    assert not np.array_equal(build_trajectory(other).waypoints, build_trajectory(
        load_scenario("paper", ["trajectory.kind=random"])).waypoints)


def test_bench_sim_prints_both_engines_for_each_scheme():
    out = json.loads(cli("bench", "sim", "--episodes", "3", "--runs", "6", "--scheme", "tucf,vaqom,feedback",
                         "--json"))
    assert set(out["schemes"]) == {"tucf", "vaqom", "feedback"}
    for rates in out["schemes"].values():
        assert set(rates) == {"event_episodes_per_s", "array_episodes_per_s", "ratio"}
        assert rates["ratio"] == pytest.approx(rates["array_episodes_per_s"] / rates["event_episodes_per_s"])


def test_docs_field_table_is_the_generated_one():
    from pathlib import Path

    from gsrc_mav.cli.commands.scenario import fields_markdown

    doc = (Path(__file__).parents[1] / "docs" / "scenarios.md").read_text()
    assert fields_markdown() in doc, "docs/scenarios.md's field table is stale: paste `gsrc-mav scenario --fields`"
