"""Every class of invalid scenario is exit code 2 and one line naming the field."""

import json
import subprocess
import sys

import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model.scenario import ScenarioError, load_scenario


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "gsrc_mav", *args], capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.parametrize("override, field", [
    ("channel.bogus=1", "channel.bogus"),                  # unknown key
    ("timing.n_tti=many", "timing.n_tti"),                 # wrong type
    ("timing.n_tti=0", "timing.n_tti"),                    # out of range
    ("channel.bandwidth_hz=-5", "channel.bandwidth_hz"),   # out of range (open bound)
    ("queue.budget=3", "queue.budget"),                    # wrong type
    ("trajectory.kind=spiral", "trajectory.kind"),         # not a choice
    ("link.k_max=30", "link.k_max"),                       # (K_max - 1) T_rep > T
    ("trajectory.p0=[1, 2]", "trajectory.p0"),             # wrong length
    ("schemes.x.queue=fifo", "schemes.x.queue"),           # a composed scheme with a bad part
    ("nosuch=1", "nosuch"),                                # unknown section
])
def test_invalid_override_names_the_field(override, field):
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", [override])
    assert e.value.field_path == field


def test_k_max_times_t_rep_equal_to_t_is_allowed():
    sc = load_scenario("paper", ["link.k_max=5", "link.t_rep=2.5e-4"])
    assert (sc.link.k_max - 1) * sc.link.t_rep == pytest.approx(sc.timing.tti)


def test_yaml_scientific_notation_without_sign_is_a_number():
    assert load_scenario("paper", ["channel.bandwidth_hz=2e6"]).channel.bandwidth_hz == 2e6


def test_cli_bad_override_is_one_line_and_exit_2():
    rc, out, err = run_cli("simulate", "--runs", "1", "--set", "link.k_max=30")
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "link.k_max" in err


@pytest.mark.parametrize("content, needle", [
    ("timing: [1, 2\n", "not valid YAML"),
    ("- 1\n- 2\n", "mapping at the top level"),
    ("timing:\n  tti: fast\n", "timing.tti"),
    ("queue:\n  q_max: 1.5\n", "queue.q_max"),
])
def test_cli_bad_file_is_one_line_and_exit_2(tmp_path, content, needle):
    f = tmp_path / "s.yaml"
    f.write_text(content)
    rc, out, err = run_cli("simulate", "--runs", "1", "--scenario", str(f))
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


@pytest.mark.parametrize("args, needle", [
    (["simulate", "--scenario", "/nonexistent/x.yaml"], "no such file"),
    (["simulate", "--scenario", "nosuchbuiltin"], "unknown scenario"),
    (["simulate", "--set", "justakey"], "key=value"),
    (["simulate", "--runs", "0"], "--runs"),
    (["simulate", "--scheme", "nosuch"], "unknown scheme"),
    (["channel", "--at", "1,2"], "--at"),
    (["simulate", "--bogus"], "unrecognized"),
])
def test_cli_bad_arguments_are_one_line_and_exit_2(args, needle, capsys):
    with pytest.raises(SystemExit) as e:
        rc = main(args)
        raise SystemExit(rc)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_csv_trajectory_relative_to_the_scenario_file(tmp_path):
    rows = "\n".join(f"{80 + i},{80 + 2 * i},20" for i in range(100))
    (tmp_path / "wp.csv").write_text("x,y,z\n" + rows + "\n")
    (tmp_path / "s.yaml").write_text("trajectory:\n  kind: csv\n  file: wp.csv\n")
    rc, out, err = run_cli("simulate", "--runs", "2", "--scenario", str(tmp_path / "s.yaml"), "--json")
    assert rc == 0, err
    assert json.loads(out)["results"]["tucf"]["runs"] == 2


def test_csv_with_too_few_waypoints_names_the_field(tmp_path):
    (tmp_path / "wp.csv").write_text("1,2,3\n4,5,6\n")
    (tmp_path / "s.yaml").write_text("trajectory:\n  kind: csv\n  file: wp.csv\n")
    rc, out, err = run_cli("simulate", "--runs", "1", "--scenario", str(tmp_path / "s.yaml"))
    assert rc == 2 and "trajectory.file" in err and "holds 2 waypoints" in err
