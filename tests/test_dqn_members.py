"""Candidate trainings of one seed (``members``): each member is the lone training of its member seed, the kept one
is the best of them on the seed's held-out draws (scored again here, network by network), and those draws are
neither an evaluation stream nor any member's validation stream."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from gsrc_mav.model.draws import stream_keys
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.rl.checkpoint import json_path, save_checkpoint
from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.selection import GreedyScorer, held_out_seed, member_seeds, validation_seed
from gsrc_mav.rl.train import train_stacked, train_vectorised

from .conftest import PERFECT

CFG = DqnConfig(episodes=8, trainer="vectorised", num_envs=4, gradient_steps=2, hidden=(16,), batch_size=32,
                learning_starts=100, learning_rate=1e-3, loss="huber", select_every=2, select_runs=5, members=3)


def test_each_seed_keeps_the_member_best_on_its_held_out_draws(tmp_path):
    sc = load_scenario("paper", PERFECT)
    got = train_stacked(sc, "deeppro", CFG, (3, 4))
    one = dataclasses.replace(CFG, members=1)
    for seed, r in zip((3, 4), got):
        lone = [train_vectorised(sc, "deeppro", one, seed=s) for s in member_seeds(seed, 3)]
        scorer = GreedyScorer(sc, "deeppro", stream_keys(held_out_seed(seed), CFG.select_runs), r.obs_spec)
        scores = [scorer(t.q_network) for t in lone]
        assert [m["held_out_mse"] for m in r.members] == [round(s, 4) for s in scores]
        assert [m["selected_episode"] for m in r.members] == [t.selected_episode for t in lone]
        j = int(np.argmin(scores))
        assert r.member_seed == 3 * seed + j
        kept, want = r.q_network.state_dict(), lone[j].q_network.state_dict()
        assert all(torch.equal(kept[k], want[k]) for k in kept)
        assert r.selection == lone[j].selection and r.config.members == 3
    assert len({m["held_out_mse"] for m in got[0].members}) > 1   # three members, three policies
    save_checkpoint(tmp_path / "p.pt", got[0], sc, "deeppro", 3)
    meta = json.loads(json_path(tmp_path / "p.pt").read_text())
    assert meta["members"]["held_out_seed"] == held_out_seed(3) and len(meta["members"]["members"]) == 3
    assert meta["selection"]["validation_seed"] == validation_seed(got[0].member_seed)


def test_member_seeds_are_disjoint_between_seeds_and_one_member_is_the_seed():
    assert member_seeds(4, 1) == [4] and member_seeds(0, 3) == [0, 1, 2] and member_seeds(2, 2) == [4, 5]
    assert len({s for seed in range(20) for s in member_seeds(seed, 3)}) == 60


def test_held_out_draws_are_no_evaluation_or_validation_stream():
    evaluation = set(stream_keys(0, 1000).tolist())
    for seed in (0, 1, 5, 20, 99):
        held = set(stream_keys(held_out_seed(seed), 1000).tolist())
        assert not held & evaluation
        for s in member_seeds(seed, 8):
            assert not held & set(stream_keys(validation_seed(s), 100).tolist())


@pytest.mark.parametrize("bad", [{"members": 0}, {"members": 65}, {"members": 2, "trainer": "reference"},
                                 {"members": 2, "select_every": 0}])
def test_members_refused_where_they_cannot_run(bad):
    with pytest.raises(ScenarioError, match="dqn.members"):
        dataclasses.replace(CFG, **bad)
