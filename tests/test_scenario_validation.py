"""Every class of invalid scenario is exit code 2 and one line naming the field."""

import json
import subprocess
import sys

import numpy as np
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
    ("fleet.vehicles=0", "fleet.vehicles"),                # out of range
    ("fleet.vehicles=two", "fleet.vehicles"),              # wrong type
    ("fleet.sharing=tdma", "fleet.sharing"),               # not a choice
    ("fleet.offsets=[[0, 0, 0], [5, 0, 0]]", "fleet.offsets"),  # a list of the wrong length (N = 1)
    ("fleet.offsets=[[0, 0]]", "fleet.offsets[0]"),        # an offset of two values
    ("fleet.spacing=[0, 5]", "fleet.spacing"),             # wrong length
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
    (["simulate", "--vehicles", "0"], "--vehicles"),
    (["simulate", "--vehicles", "3", "--set", "fleet.offsets=[[0,0,0],[1,0,0]]"],
     "fleet.offsets: 2 offsets for 3 vehicles; give one per vehicle"),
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


class HalfLine:
    """m_i = v / 2 whatever the UAV does: on a perfect channel it flies p_0 + v t / 2 while g = p_0 + v t."""

    def __init__(self, target):
        self.v = (target.g(1) - target.g(0)) / target.tti

    def reset(self):
        pass

    def command(self, i, t_gen, p_prev):
        return self.v / 2


@pytest.fixture
def half_line(monkeypatch):
    from gsrc_mav.model import generators

    monkeypatch.setattr(generators, "GENERATORS", dict(generators.GENERATORS))  # registered for this test only
    generators.register_generator("half_line", lambda sc, target, **kw: HalfLine(target))
    return "half_line"


def test_a_registered_generator_is_a_valid_scenario_value_and_runs(half_line, capsys):
    from gsrc_mav.model.scenario import scenario_from_dict
    from gsrc_mav.sim.simulator import run_scheme

    from .conftest import PERFECT

    data = {"schemes": {"half": {"generator": half_line}}}
    for o in PERFECT:
        key, value = o.split("=")
        data.setdefault("channel", {})[key.split(".")[1]] = float(value)
    sc = scenario_from_dict(data)
    assert sc.scheme("half").generator == half_line and sc.scheme("half").queue == "latest"
    # By hand: the error at t is |v| t / 2, |v|^2 = 3000^2 + 2000^2, at the sample points t = (i + j/9) T of Eq. 9.
    t = (np.arange(99)[:, None] + np.arange(1, 10)[None, :] / 9) * 1e-3
    expected = 13e6 / 4 * float(np.mean(t**2))
    assert [r.mse for r in run_scheme(sc, "half", 2, 0)] == pytest.approx([expected] * 2, rel=1e-9)
    # ... and named from the command line.
    sets = [a for o in PERFECT for a in ("--set", o)]
    assert main(["simulate", "--scheme", "half", "--runs", "2", "--set", f"schemes.half.generator={half_line}",
                 *sets, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["results"]["half"]["mse_mean"] == pytest.approx(expected, rel=1e-9)


def test_the_hold_queue_is_a_valid_scenario_value_and_holds_the_last_command():
    from gsrc_mav.sim.simulator import run_scheme

    # "hold" (a plain autopilot's receiver) keeps the newest velocity until the next replaces it. TUCF's commands
    # on the line are all v, so from the first arrival a_1 on the UAV flies at v however many are lost: by hand the
    # error at t is |v| min(t, a_1). "latest" hovers after T wherever a command is lost, so it differs.
    lossy = ["channel.power_dbm=0", "schemes.tucf_hold.queue=hold"]
    sc = load_scenario("paper", lossy)
    assert sc.scheme("tucf_hold") == type(sc.scheme("tucf"))("planned", "single", "hold")
    held, = run_scheme(sc, "tucf_hold", 1, 3)
    latest, = run_scheme(sc, "tucf", 1, 3)
    assert 0 < held.lost < held.commands
    a_1 = min(rec.link.t_arrival for rec in held.records)
    t = (np.arange(99)[:, None] + np.arange(1, 10)[None, :] / 9) * 1e-3
    assert held.mse == pytest.approx(13e6 * float(np.mean(np.minimum(t, a_1) ** 2)), rel=1e-9)
    assert latest.mse > 10 * held.mse      # (the UAVs fly apart, so their SNRs and losses differ too)


def test_simulate_runs_a_hold_scheme_in_the_event_engine(capsys):
    # The array engine runs latest and vaqom only: `simulate` (engine auto) falls back to the event engine for a
    # hold scheme and gives its numbers; --engine array is the one-line error.
    from gsrc_mav.sim.simulator import run_scheme

    sets = ["--set", "channel.power_dbm=0", "--set", "schemes.th.queue=hold"]
    assert main(["simulate", "--scheme", "th", "--runs", "3", "--seed", "4", *sets, "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["results"]["th"]["mse_mean"]
    sc = load_scenario("paper", ["channel.power_dbm=0", "schemes.th.queue=hold"])
    assert got == pytest.approx(np.mean([r.mse for r in run_scheme(sc, "th", 3, 4)]), rel=1e-12)
    assert main(["simulate", "--scheme", "th", "--runs", "3", "--engine", "array", *sets]) == 2
    assert "the 'hold' queue is not one the array engine runs (latest, vaqom)" in capsys.readouterr().err


def test_an_unknown_generator_or_queue_names_the_known_ones(half_line):
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", ["schemes.x.generator=nosuch"])
    assert str(e.value) == "schemes.x.generator: 'nosuch' is not one of planned, feedback, dqn, half_line"
    with pytest.raises(ScenarioError) as e:
        load_scenario("paper", ["schemes.x.queue=fifo"])
    assert str(e.value) == "schemes.x.queue: 'fifo' is not one of latest, vaqom, hold"
