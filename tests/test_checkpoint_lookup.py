"""The shipped policies of a built-in scenario other than `paper` are found by its name and fly it, and a checkpoint
mismatch names the difference that made the digests differ (docs/deeppro.md, "Shipped checkpoints")."""

import json

import pytest

from gsrc_mav.cli.main import main
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.checkpoint import CHECKPOINT_DIR, CheckpointError, load_checkpoint, shipped_checkpoint

# Fewer runs than docs/deeppro.md's 1000 (seed 0), for the test's time.
RUNS = 40


@pytest.mark.parametrize("kind", ["line", "random"])
def test_realistic_runs_its_own_shipped_dqns_and_they_beat_tucf(kind, capsys):
    sc = load_scenario("realistic", [f"trajectory.kind={kind}"])
    for scheme in ("deeppro", "gsrc"):
        assert shipped_checkpoint(sc, sc.scheme(scheme)).name == f"realistic-{scheme}-{kind}.pt"
    assert main(["simulate", "--scenario", "realistic", "--set", f"trajectory.kind={kind}", "--scheme",
                 "tucf,deeppro,gsrc", "--runs", str(RUNS), "--json"]) == 0
    res = {s: r["mse_mean"] for s, r in json.loads(capsys.readouterr().out)["results"].items()}
    # Measured: the DQNs' MSE over TUCF's is 1.0e-4 (line) and 8.5e-4 (random) over these runs, 9.5e-5 and 7.5e-4
    # over 1000 (docs/deeppro.md); the bounds leave 10x and 6x. TUCF loses about 30 % (line) and 13 % (random) of its
    # single transmissions; the DQNs' link repeats each command up to K_max = 3 times.
    bound = {"line": 1e-3, "random": 5e-3}[kind]
    assert all(0 < res[s] < bound * res["tucf"] for s in ("deeppro", "gsrc")), res


def test_up_with_a_radio_and_a_fleet_finds_the_same_policy():
    # Neither the socket system's radio nor the fleet is part of a policy's scenario (Scenario.digest).
    sc = load_scenario("realistic", ["radio.preset=sik", "fleet.vehicles=2"])
    assert shipped_checkpoint(sc, sc.scheme("gsrc")).name == "realistic-gsrc-line.pt"


def mismatch(path, sc):
    with pytest.raises(CheckpointError, match="another scenario") as e:
        load_checkpoint(path, sc, scheme=sc.scheme(json.loads(path.with_suffix(".json").read_text())["scheme"]))
    return str(e.value)


def test_a_mismatch_names_the_real_difference_not_the_undigested_sections():
    # The paper checkpoints were stored before the fleet and radio sections existed, and paper-fit's scheme table
    # differs from the built-in one: none of these is in a policy's digest, so none may crowd out the field that is.
    paper = load_scenario("paper", ["timing.n_tti=50", "fleet.vehicles=2", "radio.preset=sik"])
    message = mismatch(CHECKPOINT_DIR / "gsrc-line.pt", paper)
    assert "timing.n_tti: 99 -> 50)" in message and "fleet" not in message and "radio" not in message
    fit = load_scenario("paper-fit", ["queue.q_max=5", "fleet.vehicles=3"])
    message = mismatch(CHECKPOINT_DIR / "paper-fit-deeppro-line.pt", fit)
    assert "queue.q_max: 10 -> 5)" in message and "schemes" not in message and "fleet" not in message
    # A relative-state policy trained on random trajectories serves any trajectory: the trajectory is not named.
    plan = load_scenario("paper", ["channel.power_dbm=20", "trajectory.kind=plan",
                                   "trajectory.file=examples/square.plan"])
    message = mismatch(CHECKPOINT_DIR / "deeppro-relative.pt", plan)
    assert "channel.power_dbm: 18.0 -> 20.0)" in message and "trajectory" not in message
