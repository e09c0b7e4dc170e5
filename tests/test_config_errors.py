"""Every class of invalid scenario, through the CLI of every command that reads one (simulate, proxy, vehicle,
bs): exit code 2 and exactly one line on stderr that names the field. Nothing is started: the scenario is
validated before any socket opens."""

from __future__ import annotations

import subprocess
import sys

import pytest

from gsrc_mav.cli.main import main

COMMANDS = {"simulate": ["simulate", "--runs", "1"], "proxy": ["proxy", "--scheme", "tucf"],
            "vehicle": ["vehicle"], "bs": ["bs"]}


def _files(tmp_path):
    (tmp_path / "unparsable.yaml").write_text("timing: [1, 2\n")
    (tmp_path / "unknown.yaml").write_text("timing:\n  nosuch: 1\n")
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00garbage")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe1,2,3\n")
    return tmp_path


# (class, arguments, what the one line must name)
CASES = [
    ("unknown key", ["--set", "channel.bogus=1"], "channel.bogus"),
    ("unknown key in a file", ["--scenario", "{d}/unknown.yaml"], "timing.nosuch"),
    ("wrong type", ["--set", "timing.n_tti=many"], "timing.n_tti"),
    ("out of range", ["--set", "channel.bandwidth_hz=-5"], "channel.bandwidth_hz"),
    ("not finite", ["--set", "trajectory.p0=[.nan,0,0]"], "trajectory.p0[0]"),
    ("(k_max - 1) t_rep > T", ["--set", "link.k_max=30"], "link.k_max"),
    ("missing file", ["--scenario", "{d}/nosuch.yaml"], "no such file"),
    ("unparsable YAML", ["--scenario", "{d}/unparsable.yaml"], "not valid YAML at line"),
    ("not a mapping", ["--scenario", "{d}/list.yaml"], "mapping at the top level"),
    ("binary file", ["--scenario", "{d}/binary.yaml"], "not UTF-8"),
    ("bad --set, no =", ["--set", "timing.n_tti"], "--set: expected key=value"),
    ("bad --set, unparsable value", ["--set", "timing.n_tti=[1,"], "timing.n_tti: cannot parse"),
    ("bad --set, empty key", ["--set", "=5"], "--set: bad field name"),
    ("unknown generator", ["--set", "schemes.x.generator=nosuch"],
     "schemes.x.generator: 'nosuch' is not one of planned, feedback, dqn"),
    ("unknown queue", ["--set", "schemes.x.queue=fifo"], "schemes.x.queue: 'fifo' is not one of latest, vaqom, hold"),
    ("binary waypoint file", ["--set", "trajectory.kind=csv", "--set", "trajectory.file={d}/bin.csv"],
     "trajectory.file"),
]


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("what, args, needle", CASES, ids=[c[0] for c in CASES])
def test_invalid_scenario_is_exit_2_and_one_line_naming_the_field(command, what, args, needle, tmp_path, capsys):
    d = _files(tmp_path)
    argv = COMMANDS[command] + [a.format(d=d) for a in args]
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"gsrc-mav {command}: error: ") and needle in err, err


@pytest.mark.parametrize("command", list(COMMANDS))
def test_invalid_scenario_exit_code_from_a_real_process(command):
    p = subprocess.run([sys.executable, "-m", "gsrc_mav", *COMMANDS[command], "--set", "link.t_rep=-1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [p.stderr.strip()] and "link.t_rep" in p.stderr
