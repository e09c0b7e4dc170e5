"""A checkpoint mismatch names the difference that made the digests differ (docs/deeppro.md, "Shipped
checkpoints")."""

import json

import pytest

from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.checkpoint import CHECKPOINT_DIR, CheckpointError, load_checkpoint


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
