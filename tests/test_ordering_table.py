"""examples/ordering_table.py: GSRC against DeepPro and feedback over the proactive link at every Section V point."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from gsrc_mav.experiments import Plan

from .conftest import load_example

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "examples" / "ordering_table.py"


def _m(mean, ci):
    return {"mse_mean": mean, "mse_ci95": ci}


# A hand-made run. random has only the single-transmission feedback (no feedback@proactive), fit-line no DeepPro
# and line-nobudget neither: none of the three has a row.
POINTS = {
    "line": {"tucf": _m(100.0, 2.0), "deeppro": _m(50.0, 5.0), "gsrc": _m(40.0, 4.0),
             "feedback": _m(900.0, 10.0), "feedback@proactive": _m(47.0, 3.5)},
    "random": {"tucf": _m(10.0, 1.0), "deeppro": _m(2.0, 0.1), "gsrc": _m(1.0, 0.1), "feedback": _m(5.0, 0.1)},
    "fit-line": {"tucf": _m(8000.0, 60.0), "gsrc": _m(250.0, 150.0), "feedback@proactive": _m(140.0, 5.0)},
    "line-nobudget": {"vaqom": _m(3.0, 0.6), "gsrc": _m(0.8, 1.1)},
    "k1-t5e-05": {"tucf": _m(500.0, 10.0), "deeppro": _m(90.0, 5.0), "gsrc": _m(115.0, 10.0),
                  "feedback": _m(100.0, 5.0)},
    "k3-t0.0003": {"tucf": _m(1466.96, 19.25), "deeppro": _m(81.8, 8.71), "gsrc": _m(58.71, 6.01),
                   "feedback": _m(68.66, 3.5)},
}


def _results(tmp_path) -> Path:
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"plan": Plan().to_dict(), "points": POINTS}))
    return path


def test_rows_and_the_three_words_on_a_hand_made_run(tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), "--results", str(_results(tmp_path))], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    rows = [line for line in res.stdout.splitlines() if line.startswith("| ") and not line.startswith("| point")]
    # line: GSRC 40 + 4 = 44 < DeepPro 50 - 5 = 45: lower; against feedback@proactive (not the single-transmission
    # feedback's 900) 47 - 3.5 = 43.5 < 44: within. k1: 115 - 10 = 105 > 90 + 5 = 95: higher; against feedback
    # |115 - 100| = 15 = 10 + 5, not beyond the CIs: within. k3-t0.0003: 58.71 + 6.01 = 64.72 < 81.8 - 8.71 = 73.09
    # and < 68.66 - 3.5 = 65.16: lower, lower. In the plan's order: comparison points, then the sweeps.
    assert rows == [
        "| line | 100.00 ± 2.00 | 47.00 ± 3.50 | 50.00 ± 5.00 | 40.00 ± 4.00 | lower | within |",
        "| k1-t5e-05 | 500.00 ± 10.00 | 100.00 ± 5.00 | 90.00 ± 5.00 | 115.00 ± 10.00 | higher | within |",
        "| k3-t0.0003 | 1466.96 ± 19.25 | 68.66 ± 3.50 | 81.80 ± 8.71 | 58.71 ± 6.01 | lower | lower |",
    ]


def test_compare_is_strict_beyond_the_sum_of_the_cis():
    compare = load_example("ordering_table").compare
    assert compare(_m(10.0, 1.0), _m(14.0, 2.0)) == "lower"     # 11 < 12
    assert compare(_m(10.0, 1.0), _m(13.0, 2.0)) == "within"    # 11 = 11
    assert compare(_m(16.5, 1.0), _m(13.0, 2.0)) == "higher"    # 15.5 > 15
    assert compare(_m(16.0, 1.0), _m(13.0, 2.0)) == "within"    # 15 = 15


def test_the_committed_run_gives_every_point_with_the_reports_numbers():
    # Every value cell is a number the committed report.md prints (report.py's formatting, written independently).
    example = load_example("ordering_table")
    data = json.loads((ROOT / "docs" / "reproduce-full" / "results.json").read_text())
    report = (ROOT / "docs" / "reproduce-full" / "report.md").read_text()
    lines = example.table(data).splitlines()[2:]
    keys = [line.split(" | ")[0].lstrip("| ") for line in lines]
    sweeps = [f"k{k}-t5e-05" for k in range(1, 6)] + [f"k3-t{t}" for t in ("1e-05", "0.0001", "0.0002", "0.0003",
                                                                                 "0.0004", "0.0005")]
    assert keys == ["line", "random", "fit-line", "fit-random", *sweeps]
    for line in lines:
        for cell in re.findall(r"\d+\.\d\d ± \d+\.\d\d", line):
            assert cell in report, (line, cell)


def test_a_file_that_is_not_a_results_json_gets_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"rows": []}))
    for path in (bad, tmp_path / "missing.json"):
        res = subprocess.run([sys.executable, str(SCRIPT), "--results", str(path)], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 2 and res.stdout == ""
        assert len(res.stderr.strip().splitlines()) == 1 and "not a reproduce results.json" in res.stderr


def _seeds(*mses):
    return {"mse_mean": sum(mses) / len(mses), "mse_ci95": 1.0,
            "per_seed": [{"seed": k + 1, "mse_mean": m} for k, m in enumerate(mses)]}


def test_the_queues_share_is_paired_seed_by_seed():
    example = load_example("ordering_table")
    # GSRC's policy: over VA-QOM 40, 42; over the latest queue 45, 46: differences -5, -4, mean -4.5, CI
    # t(0.975, 1) x s / sqrt(2) = 12.706 x 0.7071 / 1.4142 = 6.353. DeepPro's: 38 - 44 = -6, 40 - 46 = -6: CI 0.
    points = {"line": {"tucf": _m(100.0, 2.0), "feedback@proactive": _m(47.0, 3.5),
                       "gsrc": _seeds(40.0, 42.0), "deeppro@gsrc": _seeds(45.0, 46.0),
                       "deeppro": _seeds(44.0, 46.0), "gsrc@deeppro": _seeds(38.0, 40.0)}}
    data = {"plan": Plan().to_dict(), "points": points}
    assert example.queue_table(data).splitlines()[2:] == ["| line | -4.50 ± 6.35 | -6.00 ± 0.00 |"]
    assert example.queue_share(points["line"]["gsrc"], points["line"]["deeppro@gsrc"])[1] == \
        pytest.approx(12.706 * 0.5, rel=1e-3)
