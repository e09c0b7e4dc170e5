import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from gsrc_mav.model.scenario import load_scenario


@pytest.fixture
def paper():
    return load_scenario("paper")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# A channel that always decodes with a negligible delay: mean SNR ~ 1e29 and B = 1e15 Hz give
# P(fail) ~ 1e-28 and t_CC ~ 1e-15 s.
PERFECT = ["channel.power_dbm=100", "channel.noise_dbm=-200", "channel.bandwidth_hz=1e15"]
# A channel that never decodes: mean SNR ~ 1e-19 against gamma_th = 3.55.
DEAD = ["channel.power_dbm=-100", "channel.noise_dbm=50"]


def load_example(name: str):
    """examples/NAME.py as a module (the examples are scripts, not a package)."""
    path = Path(__file__).parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_addoption(parser):
    parser.addoption("--fuzz-long", action="store_true", default=False,
                     help="fuzz each target with 20000 datagrams instead of the suite's 400 (or set GSRC_FUZZ_N)")


@pytest.fixture
def fuzz_n(request) -> int:
    if request.config.getoption("--fuzz-long"):
        return 20000
    return int(os.environ.get("GSRC_FUZZ_N", "400"))


def pytest_configure(config):
    """FusedStep's eager backend for the whole session, module-scoped fixtures and the processes tests start
    included: compiling each tiny test network's kernels would cost seconds per shape. tests/test_dqn_backends.py
    tests the compiled backend (the default outside tests) against it. A GSRC_MAV_STEP already set is kept."""
    os.environ.setdefault("GSRC_MAV_STEP", "eager")


# Under CI a skip is an error: `make test` installs every extra that a test skips without (pyproject's test, bench
# and cluster extras: pytest, MAVSDK, MAVProxy, Stable-Baselines3, Ray; Numba is a runtime dependency) and CI runs
# it on Linux with make and a C++ compiler (torch.compile), so no skip condition can hold there, and a green CI means
# every test ran. Outside CI a skip stays a skip, its reason listed (-ra).
def under_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _skip_is_an_error(report) -> None:
    if report.skipped and not hasattr(report, "wasxfail") and under_ci():
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI (CI={os.environ['CI']}), which installs every extra: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _skip_is_an_error(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _skip_is_an_error(outcome.get_result())     # a module-level importorskip
