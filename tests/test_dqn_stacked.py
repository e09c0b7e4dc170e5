"""Several trainings in one program (train_stacked, FusedStep over K members): each member's gradient steps are the
autograd reference's on its own memory and generator (torch.optim.RMSprop, huber_loss, clip_grad_norm_), the stacked
memory samples what a lone memory of a member's transitions samples, and a stacked training of seeds (3, 4, 5) gives
seed 4 the weights, episodes and validation scores of seed 4 trained alone."""

import numpy as np
import pytest
import torch

from gsrc_mav.experiments.jobs import training_groups
from gsrc_mav.experiments.plan import Plan, reproduce_jobs
from gsrc_mav.model.scenario import load_scenario
from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.dqn import ReplayMemory, gradient_step, init_networks, learning_rate_at
from gsrc_mav.rl.env import ObservationSpec, action_table
from gsrc_mav.rl.fused import FusedStep, StackedMemory
from gsrc_mav.rl.selection import GreedyScorer, Selector, score_members
from gsrc_mav.rl.train import train_stacked, train_vectorised

from .conftest import PERFECT

OBS_DIM, N_ACTIONS, K = 4, 9, 3


def _transitions(member: int, n: int = 1500):
    """Member ``member``'s own transitions: other states, actions and rewards for every member."""
    g = np.random.default_rng(100 + member)
    return (g.normal(size=(n, OBS_DIM)).astype(np.float32), g.integers(N_ACTIONS, size=n),
            g.normal(scale=2.0, size=n).astype(np.float32), g.normal(size=(n, OBS_DIM)).astype(np.float32),
            (g.random(n) < 0.1).astype(np.float32))


def _memories():
    lone = []
    for k in range(K):
        m = ReplayMemory(2000, OBS_DIM)
        m.add_batch(*_transitions(k))
        lone.append(m)
    stacked = StackedMemory(K, 2000, OBS_DIM)
    stacked.add_batch(*(np.stack(col) for col in zip(*(_transitions(k) for k in range(K)))))
    copied = StackedMemory.of(*lone)       # the lone memories side by side: the same arrays
    assert all(np.array_equal(getattr(copied, f), getattr(stacked, f)) for f in ("obs", "actions", "next_obs"))
    return lone, stacked


def test_stacked_memory_samples_what_each_members_lone_memory_samples():
    lone, stacked = _memories()
    assert stacked.size == lone[0].size == 1500
    got = stacked.sample_members(64, [np.random.default_rng(7 + k) for k in range(K)])
    for k in range(K):
        want = lone[k].sample(64, np.random.default_rng(7 + k))
        assert all(torch.equal(g[k], w) for g, w in zip(got, want))
    # The ring wraps as a lone memory's: 600 more rows into 2000 slots, 100 over the end.
    more = [tuple(col[:600] for col in _transitions(10 + k)) for k in range(K)]
    stacked.add_batch(*(np.stack(col) for col in zip(*more)))
    for k in range(K):
        lone[k].add_batch(*more[k])
        assert np.array_equal(stacked.obs[k], lone[k].obs) and np.array_equal(stacked.actions[k], lone[k].actions)
    assert stacked.size == 2000 and stacked._pos == lone[0]._pos == 100


@pytest.mark.parametrize("extra", [
    dict(),
    dict(loss="huber", double_dqn=True, lr_schedule="linear"),
    dict(layer_norm=True, loss="huber", max_grad_norm=0.05, target_every_steps=7),
    dict(head="branched", layer_norm=True, loss="huber", max_grad_norm=0.05),
])
def test_every_member_of_a_stacked_step_takes_its_own_autograd_steps(extra):
    # K members of different initial weights, each on its own memory and generator, against K autograd references
    # (gradient_step: torch.optim.RMSprop and torch's own loss and clip). The clip is per member: a member whose
    # norm is below the clip is not scaled by another's.
    torch.set_num_threads(1)
    cfg = DqnConfig(hidden=(16, 8), batch_size=48, learning_rate=3e-3, gamma=0.5, **extra)
    lone, stacked = _memories()
    total = 30
    branches = (3, 3) if cfg.head == "branched" else None     # the 9 actions as a 3 x 3 grid
    refs = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k), branches) for k in range(K)]
    opts = [torch.optim.RMSprop(q.parameters(), lr=cfg.learning_rate) for q, _ in refs]
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k), branches) for k in range(K)]
    fused = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg, total_steps=total)
    rng_refs = [np.random.default_rng(5 + k) for k in range(K)]
    rngs = [np.random.default_rng(5 + k) for k in range(K)]
    for step in range(total):
        want = []
        for k, ((q_ref, t_ref), opt) in enumerate(zip(refs, opts)):
            opt.param_groups[0]["lr"] = learning_rate_at(cfg, step, total)
            want.append(gradient_step(q_ref, t_ref, opt, lone[k], cfg, rng_refs[k]))
            if cfg.target_every_steps and (step + 1) % cfg.target_every_steps == 0:
                t_ref.load_state_dict(q_ref.state_dict())
        got = fused(stacked, rngs)
        assert got == pytest.approx(want, rel=1e-5)
    for (q_ref, t_ref), (q, t) in zip(refs, nets):
        for a, b in zip(q_ref.parameters(), q.parameters()):
            torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-4, atol=1e-6)
        for a, b in zip(t_ref.parameters(), t.parameters()):
            torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-4, atol=1e-6)
    # The members moved apart: one stacked buffer, three different networks.
    assert not torch.equal(nets[0][0].network[0].weight, nets[1][0].network[0].weight)


@pytest.mark.parametrize("head", ["joint", "branched"])
def test_a_stacked_training_gives_each_seed_its_lone_training(head):
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=8, trainer="vectorised", num_envs=4, gradient_steps=2, hidden=(16,), batch_size=32,
                    learning_starts=100, learning_rate=1e-3, loss="huber", select_every=2, select_runs=5, head=head)
    stacked = train_stacked(sc, "deeppro", cfg, (3, 4, 5))
    alone = train_vectorised(sc, "deeppro", cfg, seed=4)
    a, b = stacked[1], alone
    sa, sb = a.q_network.state_dict(), b.q_network.state_dict()
    # Bit for bit on this machine: a member's batched products are its lone products (torch.bmm on CPU loops
    # over the members); a BLAS that blocked across members would round differently, which this would show.
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [(h.mse, h.epsilon, h.loss) for h in a.history] == [(h.mse, h.epsilon, h.loss) for h in b.history]
    assert a.selection == b.selection and a.selected_episode == b.selected_episode and a.steps == b.steps
    assert len({round(r.history[-1].mse, 6) for r in stacked}) == 3     # three seeds, three trainings


@pytest.mark.parametrize("scenario", ["paper", "paper-fit"])
def test_the_members_scored_together_score_what_each_scores_alone(scenario):
    """score_members (every member's validation runs in one batch, one stacked forward per TTI) against each
    member's own GreedyScorer: the same mean MSE to the last bit, on the line and on random waypoints."""
    sc = load_scenario(scenario, ["trajectory.kind=random"] if scenario == "paper-fit" else ())
    cfg = DqnConfig(episodes=4, hidden=(16,), layer_norm=True, select_every=1, select_runs=6)
    obs_spec = ObservationSpec.from_scenario(sc, cfg.observation)
    nets = [init_networks(obs_spec.dim, len(action_table(sc)), cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    selectors = [Selector(sc, "deeppro", cfg, seed, obs_spec) for seed in (3, 4, 5)]
    score_members(selectors, 4, [q for q, _ in nets], step)
    alone = [GreedyScorer(sc, "deeppro", s.scorer.streams, obs_spec)(q) for s, (q, _) in zip(selectors, nets)]
    assert [s.scores for s in selectors] == [[(4, a)] for a in alone]
    assert len(set(alone)) == K                           # three networks, three policies
    score_members(selectors, 4, [q for q, _ in nets], step)
    assert all(len(s.scores) == 1 for s in selectors)     # no mark left: not scored again


def test_reproduce_trains_a_points_seeds_as_one_task():
    jobs = reproduce_jobs(Plan.quick_plan(train_seeds=(1, 2, 3)))
    tasks = training_groups(jobs)
    assert sorted(i for t in tasks for i in t) == list(range(len(jobs)))     # every job once
    dqn = [t for t in tasks if jobs[t[0]].train_seed is not None]
    assert tasks[:len(dqn)] == dqn                                           # trainings first
    combos = {(j.point.key, j.scheme) for j in jobs if j.train_seed is not None}
    assert len(dqn) == len(combos)
    for t in dqn:
        assert [jobs[i].train_seed for i in t] == [1, 2, 3]
        assert len({(jobs[i].point.key, jobs[i].scheme, jobs[i].swap) for i in t}) == 1
    assert all(len(t) == 1 and jobs[t[0]].train_seed is None for t in tasks[len(dqn):])
