"""examples/cpu_paths.py: two reproduce runs on two CPU paths, their CIs and seed spreads side by side."""

import json
import subprocess
import sys
from pathlib import Path

from .conftest import load_example

ROOT = Path(__file__).parents[1]
SCRIPT = ROOT / "examples" / "cpu_paths.py"


def _entry(per_seed, ci):
    mean = sum(per_seed) / len(per_seed)
    return {"mse_mean": mean, "mse_ci95": ci, "seeds_trained": list(range(1, len(per_seed) + 1)),
            "per_seed": [{"seed": k + 1, "mse_mean": m} for k, m in enumerate(per_seed)]}


def _run(path: Path, points: dict, numpy: str) -> Path:
    path.write_text(json.dumps({"points": points, "jobs": [{"cpu_path": {"numpy": numpy, "torch": "T"}}]}))
    return path


def test_cis_and_spreads_of_two_runs_by_hand(tmp_path):
    # fit-line: A 100, 300 (mean 200 ± 150, 3x: beyond 2x), B 150, 250 (mean 200 ± 60, 1.67x): each mean in the
    # other's CI. nobudget: A 0.2, 1.1 (5.5x but 1.1 <= 0.2 + 1: within the floor; mean 0.65 ± 0.1), B 0.3, 0.5
    # (mean 0.4 ± 0.05): 0.4 is 0.25 from 0.65, outside A's 0.1; 0.65 outside B's 0.05. TUCF is not trained: no row.
    # Welch: fit-line s_A^2 / 2 = 20000 / 2, s_B^2 / 2 = 5000 / 2, df = 12500^2 / (10000^2 + 2500^2) = 1.47 -> 1,
    # 12.706 x 111.8: the means (both 200) agree; nobudget 0.2025 + 0.01, df 1.10 -> 1, 12.706 x 0.461 = 5.86 >
    # 0.25: agree. line: 10, 11, 12 against 20, 21, 22: 1/3 + 1/3, df 4, 2.776 x 0.8165 = 2.27 < 10: they do not.
    a = {"fit-line": {"gsrc": _entry([100.0, 300.0], 150.0), "tucf": {"mse_mean": 8000.0, "mse_ci95": 60.0}},
         "line-nobudget": {"gsrc": _entry([0.2, 1.1], 0.1)}, "line": {"deeppro": _entry([10.0, 11.0, 12.0], 1.0)}}
    b = {"fit-line": {"gsrc": _entry([150.0, 250.0], 60.0), "tucf": {"mse_mean": 8000.0, "mse_ci95": 60.0}},
         "line-nobudget": {"gsrc": _entry([0.3, 0.5], 0.05)}, "line": {"deeppro": _entry([20.0, 21.0, 22.0], 1.0)}}
    mod = load_example("cpu_paths")
    out = mod.table(json.loads(_run(tmp_path / "a.json", a, "AVX512").read_text()),
                    json.loads(_run(tmp_path / "b.json", b, "X86_V3").read_text()))
    lines = out.splitlines()
    assert lines[0] == "A: AVX512/T; B: X86_V3/T"
    assert "| fit-line | gsrc | 2 | 200.00 ± 150.00 | 200.00 ± 60.00 | yes | yes | yes | 3.00 (beyond) | 1.67 |" \
        in lines
    assert "| line-nobudget | gsrc | 2 | 0.65 ± 0.10 | 0.40 ± 0.05 | no | no | yes | 5.50 | 1.67 |" in lines
    assert "| line | deeppro | 3 | 11.00 ± 1.00 | 21.00 ± 1.00 | no | no | no | 1.20 | 1.10 |" in lines
    assert not any("| tucf |" in line for line in lines)
    assert lines[-1] == ("Entries: 3. B's mean inside A's CI: 1 of 3; A's inside B's: 1 of 3; the two agree (Welch): "
                         "2 of 3. Seeds within the floor (worst <= max(2 x best, best + 1 m²)): A 2 of 3, B 3 of 3.")
    assert mod.agree([10.0, 11.0, 12.0], [12.0, 13.0, 14.0])        # 2 < 2.27
    assert not mod.agree([10.0, 11.0, 12.0], [12.5, 13.5, 14.5])    # 2.5 > 2.27


def test_a_missing_file_is_one_line_and_exit_2(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "no.json"), str(tmp_path / "no.json")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "cpu_paths:" in r.stderr
