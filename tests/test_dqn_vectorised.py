"""Alg. 2 over vectorised environments (train_vectorised): it learns the trivially learnable case to zero error,
the trainer is the one the configuration names (train_policy; a reference config with num_envs > 1 is refused),
the same seed trains the same weights, episodes and epsilon are counted over all envs, and the replay memory stores
a batch as it would store its rows one by one."""

import numpy as np
import pytest
import torch

from gsrc_mav.model.draws import stream_key
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.rl import dqn
from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.dqn import ReplayMemory
from gsrc_mav.rl.policy import generator_from_result
from gsrc_mav.rl.train import train_policies, train_policy, train_vectorised
from gsrc_mav.sim.simulator import run_episode

from .conftest import PERFECT

FAST = dict(trainer="vectorised", hidden=(32,), learning_starts=200, exploration_fraction=0.1, learning_rate=1e-3,
            target_every=1, batch_size=32)
LINE4 = PERFECT + ["actions.vx=[0,3000]", "actions.vy=[0,2000]"]


def greedy_mse(result, sc):
    target = build_trajectory(sc)
    return run_episode(sc, sc.scheme("deeppro"), stream_key(0), generator_from_result(result, sc, target),
                       target).mse


def test_vectorised_trainer_learns_a_constant_velocity_target_on_a_perfect_channel_to_zero_error():
    # As tests/test_dqn.py's scalar case: with V^X = {0, 3000}, V^Y = {0, 2000} the line's own velocity is optimal
    # in every state and its greedy episode has MSE 0 exactly; any other action once leaves >= 2 m for good. Here
    # 4 episodes side by side, 48 episodes allowed, epsilon decaying over the first 14 (3.6 rounds: a decay
    # shorter than a round would explore only the early TTIs, t being part of S_i); training stops at the first
    # greedy MSE of 0, scored after every round. Seed 0 took 2 rounds; over seeds 0..5, 1-9 of the 12.
    sc = load_scenario("paper", LINE4)
    cfg = DqnConfig(episodes=48, num_envs=4, gradient_steps=4, **dict(FAST, exploration_fraction=0.3))
    target = build_trajectory(sc)
    scores = []

    def learned(log, q_network):
        from gsrc_mav.rl.env import ObservationSpec, action_table
        from gsrc_mav.rl.policy import DqnGenerator

        gen = DqnGenerator(q_network, ObservationSpec.from_scenario(sc), action_table(sc), target)
        scores.append(run_episode(sc, sc.scheme("deeppro"), stream_key(0), gen, target).mse)
        return scores[-1] < 1e-6

    result = train_vectorised(sc, "deeppro", cfg, seed=0, stop=learned)
    assert result.history[0].mse > 100                       # the first round explores (epsilon ~ 1)
    assert scores[-1] < 1e-6 and len(result.history) < 48    # learned within the budget
    assert len(result.history) % 4 == 0 and greedy_mse(result, sc) < 1e-6


def test_the_trainer_is_the_one_the_config_names_and_the_same_seed_trains_the_same_weights():
    sc = load_scenario("paper")
    cfg = DqnConfig(episodes=6, num_envs=3, gradient_steps=2, **dict(FAST, learning_starts=100))
    a, b = train_policy(sc, "gsrc", cfg, seed=3), train_vectorised(sc, "gsrc", cfg, seed=3)
    c = train_policies(sc, "gsrc", cfg, (4,))[0]
    assert a.step_backends == [{"backend": "eager", "from_step": 0}]      # FusedStep's (the suite runs eager)
    sa, sb, sc_ = a.q_network.state_dict(), b.q_network.state_dict(), c.q_network.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [(h.mse, h.epsilon) for h in a.history] == [(h.mse, h.epsilon) for h in b.history]
    assert not all(torch.equal(sa[k], sc_[k]) for k in sa)
    # 6 episodes = 2 rounds of 3, 99 transitions each: 594 stored, and every episode logged.
    assert a.steps == 6 * 99 and [h.episode for h in a.history] == [1, 2, 3, 4, 5, 6]
    # The reference trainer (the config's default) runs Alg. 2's loop, autograd; each loop refuses the other's config.
    ref = train_policy(sc, "gsrc", DqnConfig(episodes=1, **dict(FAST, trainer="reference")), seed=3)
    assert ref.step_backends == [{"backend": "autograd", "from_step": 0}] and len(ref.history) == 1
    with pytest.raises(ScenarioError, match="^dqn.trainer: 'vectorised': this is Alg. 2's reference loop"):
        dqn.train(sc, "gsrc", cfg, seed=3)
    with pytest.raises(ScenarioError, match="^dqn.trainer: 'reference': this is the vectorised trainer"):
        train_vectorised(sc, "gsrc", DqnConfig(episodes=1, **dict(FAST, trainer="reference")), seed=3)


def test_episodes_round_up_to_whole_rounds_and_epsilon_decays_over_all_transitions():
    # 5 episodes over 4 envs: 2 rounds, 8 episodes, 792 transitions. The decay spans 1.0 * 5 * 99 = 495
    # transitions; a round's epsilon is read at its last TTI, after 98 TTIs of 4: at 392 transitions it is
    # 1 - 0.98 * 392 / 495 = 0.22392, at 396 + 392 = 788 it has reached its end, 0.02.
    sc = load_scenario("paper", LINE4)
    cfg = DqnConfig(episodes=5, num_envs=4, **dict(FAST, learning_starts=10_000, exploration_fraction=1.0))
    result = train_vectorised(sc, "deeppro", cfg, seed=0)
    assert len(result.history) == 8 and result.steps == 8 * 99
    assert [h.epsilon for h in result.history] == pytest.approx([1 - 0.98 * 392 / 495] * 4 + [0.02] * 4)
    assert all(np.isnan(h.loss) for h in result.history)      # learning never started


def test_replay_memory_add_batch_equals_adding_the_rows_one_by_one_across_the_wrap():
    rng = np.random.default_rng(0)
    rows = [(rng.normal(size=(n, 2)).astype(np.float32), rng.integers(0, 9, n), rng.normal(size=n).astype(np.float32),
             rng.normal(size=(n, 2)).astype(np.float32), (rng.random(n) < 0.3).astype(np.float32))
            for n in (3, 4, 9)]                                  # 16 rows into 5 slots: wraps, then overfills
    one, batch = ReplayMemory(5, 2), ReplayMemory(5, 2)
    for obs, act, rew, nxt, done in rows:
        for j in range(len(act)):
            one.add(obs[j], int(act[j]), float(rew[j]), nxt[j], bool(done[j]))
        batch.add_batch(obs, act, rew, nxt, done)
        assert (batch.size, batch._pos) == (one.size, one._pos)
        for f in ("obs", "actions", "rewards", "next_obs", "dones"):
            assert np.array_equal(getattr(batch, f), getattr(one, f)), f


def test_vectorised_hyperparameters_are_validated():
    for bad in ({"num_envs": 0}, {"gradient_steps": 0}):
        with pytest.raises(ScenarioError, match=next(iter(bad))):
            DqnConfig(**bad)
    # The reference loop plays one episode at a time and keeps no weight average: a config asking it for either,
    # or an unknown trainer, is a one-line error, never a silent change of trainer.
    for bad in ({"num_envs": 4}, {"weight_average": 0.1}, {"trainer": "fast"}):
        with pytest.raises(ScenarioError, match="^dqn.trainer: ") as e:
            DqnConfig(**bad)
        assert "\n" not in str(e.value)
    assert DqnConfig(trainer="vectorised", num_envs=4).num_envs == 4


def test_train_cli_vectorised_flag_takes_the_preset_and_records_it(tmp_path, capsys):
    import json

    from gsrc_mav.cli.main import main
    from gsrc_mav.rl.checkpoint import load_checkpoint
    from gsrc_mav.rl.config import VECTORISED

    out = tmp_path / "v.pt"
    # An explicit --num-envs wins over the preset's, its gradient steps per TTI scaled to keep the preset's ratio
    # to transitions (8 per 32 envs: 1 for 2, at least one); batch_size comes from the preset.
    assert main(["train", "--scheme", "deeppro", "--episodes", "4", "--vectorised", "--num-envs", "2", "--hidden",
                 "8", "--eval-runs", "0", "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    meta = json.loads(out.with_suffix(".json").read_text())
    hp = meta["hyperparameters"]
    assert hp["num_envs"] == 2 and hp["gradient_steps"] == 1
    assert hp["batch_size"] == VECTORISED["batch_size"] and len(meta["history_mse"]) == 4
    assert "--preset vectorised --episodes 4" in meta["command"] and "--hidden 8 --num-envs 2" in meta["command"]
    assert meta["preset"] is None   # --hidden moved it off the preset; the JSON records the config in full
    assert load_checkpoint(out, load_scenario("paper")).obs_spec.kind == "paper"


def test_vectorised_preset_keeps_its_ratio_of_gradient_steps_to_transitions_and_fits_the_budget():
    from gsrc_mav.rl.config import VECTORISED, vectorised

    full = vectorised(1000)
    assert (full.num_envs, full.gradient_steps, full.batch_size) == (32, 8, 256) == tuple(
        VECTORISED[k] for k in ("num_envs", "gradient_steps", "batch_size"))
    assert (vectorised(64, num_envs=8).num_envs, vectorised(64, num_envs=8).gradient_steps) == (8, 2)
    tiny = vectorised(2)      # reproduce's smoke sizes: no more envs than episodes, at least one step per TTI
    assert (tiny.num_envs, tiny.gradient_steps, tiny.episodes) == (2, 1, 2)
