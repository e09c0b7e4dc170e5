"""The Makefile's plan, read with ``make -n`` (nothing runs): what ``demo`` and ``test`` install and print."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def plan(target: str, tmp_path: Path) -> list[str]:
    # A fresh VENV path so that make plans the whole set-up, as on a fresh clone.
    out = subprocess.run(["make", "-n", "-C", str(ROOT), target, f"VENV={tmp_path / 'venv'}"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


def index(lines: list[str], text: str) -> int:
    return next(n for n, line in enumerate(lines) if text in line)


def test_demo_installs_the_runtime_only_and_heads_each_part(tmp_path):
    lines = plan("demo", tmp_path)
    installs = [line for line in lines if "pip install" in line]
    assert any(line.endswith("install --quiet -e .") for line in installs)
    assert not any("[test" in line for line in installs)
    torch = next(line for line in installs if "torch==" in line)
    assert "--index-url https://download.pytorch.org/whl/cpu" in torch and "--timeout" in torch
    assert index(lines, "1/2 one GSRC run over real UDP sockets") < index(lines, "gsrc-mav up") \
        < index(lines, "2/2 1000 simulated runs per scheme") < index(lines, "gsrc-mav simulate")
    assert index(lines, "emulated µs") < index(lines, "gsrc-mav up")
    # The calibrated scenario first, beside the paper's reductions, then the uncalibrated reading.
    assert index(lines, "simulate --scenario paper-fit --scheme all") < index(lines, "uncalibrated reading") \
        < index(lines, "simulate --scenario paper --scheme all")


def test_test_adds_the_test_extras_and_runs_ruff_then_pytest(tmp_path):
    lines = plan("test", tmp_path)
    # Every extra, so that no test of an optional part (SB3, Ray, pyulog) skips in CI; Numba is a runtime dependency.
    assert index(lines, "install --quiet -e '.[test,bench,cluster,logs]'") < index(lines, "ruff check") \
        < index(lines, "-m pytest")


def test_test_runs_the_determinism_tests_again_on_the_avx2_paths(tmp_path):
    lines = plan("test", tmp_path)
    first = index(lines, "-m pytest -q")
    again = next(line for line in lines[first + 1:] if "-m pytest" in line)
    assert 'NPY_DISABLE_CPU_FEATURES="AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL X86_V4"' in again
    assert "ATEN_CPU_CAPABILITY=avx2" in again and "tests/test_trace_format.py" in again
    for test in again.split("-m pytest -q ")[1].split():
        assert (ROOT / test.split("::")[0]).is_file(), test


def test_no_install_step_hides_a_failure():
    text = (ROOT / "Makefile").read_text()
    assert "|| true" not in text and "\n\t-" not in text   # neither `|| true` nor make's ignore-errors prefix
