"""Under CI a skip is an error (tests/conftest.py): a test that skips for a missing package fails there, with its
reason; outside CI it is a skip."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIPS = '''
import pytest
pytest.importorskip("{absent}", reason="{absent} is not installed")   # at collection


def test_never_collected():
    pass
'''
BODY_SKIPS = '''
import pytest


def test_runs():
    pass


def test_importorskip():
    pytest.importorskip("{absent}", reason="{absent} is not installed")


@pytest.mark.skipif(True, reason="no compiler")
def test_marked():
    pass


@pytest.mark.xfail(reason="a known failure, not a skip", strict=True)
def test_xfail():
    assert False
'''
ABSENT = "gsrc_mav_no_such_package"


def inner(tmp_path, ci: str | None, source: str):
    (tmp_path / "test_inner.py").write_text(source.format(absent=ABSENT))
    env = {k: v for k, v in os.environ.items() if k != "CI"} | ({} if ci is None else {"CI": ci})
    # This suite's conftest as a plugin, on a directory of its own (so no other conftest or ini is read).
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rfs", "-p", "tests.conftest", "-p", "no:cacheprovider",
                        "--rootdir", str(tmp_path), str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=120)
    return r.returncode, r.stdout.splitlines()[-1], r.stdout


@pytest.mark.parametrize("ci", [None, "", "false", "0"])
def test_outside_ci_a_skip_is_a_skip(tmp_path, ci):
    rc, last, _ = inner(tmp_path, ci, BODY_SKIPS)
    assert rc == 0 and last.startswith("1 passed, 2 skipped, 1 xfailed"), last
    rc, last, _ = inner(tmp_path, ci, SKIPS)
    assert rc == 5 and last.startswith("1 skipped"), last        # 5: no test ran


@pytest.mark.parametrize("ci", ["true", "1"])
def test_under_ci_each_skip_is_an_error_with_its_reason(tmp_path, ci):
    rc, last, out = inner(tmp_path, ci, BODY_SKIPS)
    # The importorskip fails the test; the skipif mark, evaluated at setup, makes it an error.
    assert rc == 1 and last.startswith("1 failed, 1 passed, 1 xfailed, 1 error"), last
    said = f"skipped under CI (CI={ci}), which installs every extra: "
    assert f"{said}Skipped: {ABSENT} is not installed" in out and f"{said}Skipped: no compiler" in out
    rc, last, out = inner(tmp_path, ci, SKIPS)          # at collection: an error that stops the run, as any
    assert rc == 2 and last.startswith("1 error"), last
    assert f"{said}Skipped: {ABSENT} is not installed" in out
