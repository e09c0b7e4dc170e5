"""The robust trainer's ingredients, each against a hand computation or an independent method: the Double-DQN
target against one built by hand, the fused Huber / clipped / scheduled step against autograd with torch's
huber_loss, clip_grad_norm_ and RMSprop, the linear LR schedule's end, the target sync counted in gradient steps,
model selection keeping the best-scored network on validation draws disjoint from the evaluation's, and the
presets (``paper`` is Alg. 2's defaults)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from gsrc_mav.model.draws import stream_keys
from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.rl import dqn, selection
from gsrc_mav.rl.checkpoint import load_checkpoint, save_checkpoint
from gsrc_mav.rl.config import DEFAULT_PRESET, PRESETS, VALIDATION_SEED_BASE, DqnConfig, preset, preset_of
from gsrc_mav.rl.dqn import (
    QNetwork,
    ReplayMemory,
    gradient_step,
    gradient_steps_of,
    init_networks,
    learning_rate_at,
    td_target,
)
from gsrc_mav.rl.fused import FusedStep, StackedMemory
from gsrc_mav.rl.selection import Selector, validation_seed
from gsrc_mav.rl.train import train_policy, train_vectorised

from .conftest import PERFECT

OBS_DIM, N_ACTIONS = 4, 9
BRANCHES = (3, 3, 1)     # the 9 actions as a grid of 3 x 3 x 1, for the branched head


def _memory(n: int = 2000, reward_sd: float = 1.0) -> ReplayMemory:
    r = np.random.default_rng(11)
    m = ReplayMemory(n, OBS_DIM)
    m.add_batch(r.normal(size=(n, OBS_DIM)).astype(np.float32), r.integers(N_ACTIONS, size=n),
                (reward_sd * r.normal(size=n)).astype(np.float32), r.normal(size=(n, OBS_DIM)).astype(np.float32),
                (r.random(n) < 0.2).astype(np.float32))
    return m


def test_double_dqn_target_equals_a_hand_built_one():
    # A 1-input, 3-action linear net: Q(s) = W s + b. Online: W = (1, 2, 3), b = 0; target: W = (3, 1, 2), b = 0.
    # At s' = 1 the online argmax is action 2, valued 2 by the target: y = r + gamma 2 (1 - done). Alg. 2's max
    # over the target is 3. At s' = -1 the online argmax is action 0, valued -3 by the target.
    online, target = QNetwork(1, 3, ()), QNetwork(1, 3, ())
    with torch.no_grad():
        online.network[0].weight.copy_(torch.tensor([[1.0], [2.0], [3.0]]))
        target.network[0].weight.copy_(torch.tensor([[3.0], [1.0], [2.0]]))
        online.network[0].bias.zero_()
        target.network[0].bias.zero_()
    r, s_next, done = torch.tensor([0.5, 0.5, 0.5]), torch.tensor([[1.0], [-1.0], [1.0]]), torch.tensor([0., 0., 1.])
    y = td_target(online, target, r, s_next, done, DqnConfig(gamma=0.1, double_dqn=True))
    torch.testing.assert_close(y, torch.tensor([0.5 + 0.1 * 2.0, 0.5 + 0.1 * -3.0, 0.5]))
    y_max = td_target(online, target, r, s_next, done, DqnConfig(gamma=0.1))
    torch.testing.assert_close(y_max, torch.tensor([0.5 + 0.1 * 3.0, 0.5 + 0.1 * -1.0, 0.5]))


@pytest.mark.parametrize("extra", [
    dict(loss="huber", double_dqn=True),
    dict(loss="huber", huber_delta=0.3, max_grad_norm=0.02, lr_schedule="linear"),
    dict(double_dqn=True, max_grad_norm=0.02, target_every_steps=7),
    dict(layer_norm=True),
    dict(layer_norm=True, loss="huber", double_dqn=True, max_grad_norm=0.02),
    dict(head="branched", layer_norm=True, loss="huber"),
    dict(head="branched", double_dqn=True, max_grad_norm=0.02),
])
def test_fused_step_with_the_ingredients_takes_the_autograd_steps(extra):
    # The reference: autograd through torch.nn.functional.huber_loss, torch.nn.utils.clip_grad_norm_ and
    # torch.optim.RMSprop at learning_rate_at's lambda. Rewards of sd 3 put many TD errors beyond delta, and the
    # small clip norms bind (checked below), so every branch is exercised.
    torch.set_num_threads(1)
    cfg = DqnConfig(hidden=(16, 8), batch_size=48, learning_rate=3e-3, gamma=0.5, **extra)
    memory = _memory(reward_sd=3.0)
    total = 40
    q_ref, t_ref = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3), BRANCHES)
    opt = torch.optim.RMSprop(q_ref.parameters(), lr=cfg.learning_rate)
    q, t = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3), BRANCHES)
    fused = FusedStep(q, t, cfg, total_steps=total)
    stacked = StackedMemory.of(memory)
    rng_ref, rng = np.random.default_rng(5), np.random.default_rng(5)
    clipped = 0
    for k in range(total):
        opt.param_groups[0]["lr"] = learning_rate_at(cfg, k, total)
        loss_ref = gradient_step(q_ref, t_ref, opt, memory, cfg, rng_ref)
        norm = float(torch.linalg.vector_norm(torch.cat([p.grad.reshape(-1) for p in q_ref.parameters()])))
        loss = fused(stacked, rng)
        assert loss == pytest.approx(loss_ref, rel=1e-5)
        if cfg.max_grad_norm:
            assert float(torch.linalg.vector_norm(fused.grad)) <= cfg.max_grad_norm * (1 + 1e-5)
            assert norm == pytest.approx(float(torch.linalg.vector_norm(fused.grad)), rel=1e-4)
            clipped += norm >= cfg.max_grad_norm * 0.999
        if cfg.target_every_steps and (k + 1) % cfg.target_every_steps == 0:
            t_ref.load_state_dict(q_ref.state_dict())
    assert clipped > total // 2 or not cfg.max_grad_norm
    for a, b in zip(q_ref.parameters(), q.parameters()):
        torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-4, atol=1e-6)
    for a, b in zip(t_ref.parameters(), t.parameters()):
        torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-4, atol=1e-6)


def test_layer_norm_network_is_linear_layer_norm_relu_by_hand():
    # Independent of nn.Sequential: each hidden layer by hand, x W^T + b, then F.layer_norm over the units (no
    # affine, eps 1e-5), then ReLU; the output layer plain. A second hand check: one row's normalised units have
    # mean 0 and (biased) variance var / (var + eps).
    cfg = DqnConfig(hidden=(16, 8), layer_norm=True)
    q, _ = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(2))
    linears = [m for m in q.network if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 3 and sum(isinstance(m, torch.nn.LayerNorm) for m in q.network) == 2
    x = torch.from_numpy(np.random.default_rng(4).normal(size=(32, OBS_DIM)).astype(np.float32))
    h = x
    for m in linears[:-1]:
        pre = h @ m.weight.detach().T + m.bias.detach()
        y = torch.nn.functional.layer_norm(pre, (pre.shape[1],), eps=1e-5)
        var = pre[0].var(unbiased=False)
        assert float(y[0].mean()) == pytest.approx(0.0, abs=1e-6)
        assert float(y[0].var(unbiased=False)) == pytest.approx(float(var / (var + 1e-5)), rel=1e-5)
        h = torch.relu(y)
    expected = h @ linears[-1].weight.detach().T + linears[-1].bias.detach()
    with torch.no_grad():
        torch.testing.assert_close(q(x), expected)
        # FusedStep's own forward (which its gradient step differentiates by hand) is the same function.
        fused = FusedStep(q, init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(2))[1], cfg)
        torch.testing.assert_close(fused.q_values(x[None])[0], expected, rtol=1e-5, atol=1e-6)
    # Off by default: the network and its state-dict keys are the ones without normalisation.
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in init_networks(OBS_DIM, N_ACTIONS, DqnConfig(),
                                                                         np.random.default_rng(2))[0].network)


def test_huber_loss_of_the_fused_step_is_torchs_and_a_hand_value():
    # One transition, zero network (Q = 0), target y = r (done): error -r. delta = 1: r = 0.5 -> 0.125 (quadratic),
    # r = 3 -> 1 (3 - 0.5) = 2.5 (linear); mean 1.3125. torch's huber_loss agrees.
    cfg = DqnConfig(hidden=(4,), batch_size=2, loss="huber", gamma=0.1)
    m = ReplayMemory(2, OBS_DIM)
    m.add_batch(np.ones((2, OBS_DIM), np.float32), np.array([0, 1]), np.array([0.5, 3.0], np.float32),
                np.ones((2, OBS_DIM), np.float32), np.ones(2, np.float32))
    q, t = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(0))
    for p in (*q.parameters(), *t.parameters()):
        p.data.zero_()
    fused = FusedStep(q, t, cfg)
    # Both rows sampled once each: pick a generator whose two draws from {0, 1} differ.
    seed = next(s for s in range(100) if len(set(np.random.default_rng(s).integers(0, 2, size=2))) == 2)
    loss = fused(StackedMemory.of(m), np.random.default_rng(seed))
    assert loss == pytest.approx(0.5 * (0.125 + 2.5))
    ref = torch.nn.functional.huber_loss(torch.zeros(2), torch.tensor([0.5, 3.0]), delta=1.0)
    assert loss == pytest.approx(float(ref))


def test_linear_learning_rate_reaches_zero_at_the_last_step_of_a_training():
    cfg = DqnConfig(learning_rate=2e-4, lr_schedule="linear")
    assert learning_rate_at(cfg, 0, 100) == 2e-4
    assert learning_rate_at(cfg, 50, 100) == pytest.approx(1e-4)
    assert learning_rate_at(cfg, 100, 100) == 0.0
    assert learning_rate_at(DqnConfig(), 100, 100) == DqnConfig().learning_rate
    # A real (tiny) vectorised training: its FusedStep runs exactly gradient_steps_of(...) steps, the last at
    # lambda / total, so the schedule ends at zero with the training.
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=6, trainer="vectorised", num_envs=3, gradient_steps=2, train_frequency=3,
                    learning_starts=100, hidden=(8,), batch_size=16, learning_rate=1e-3, lr_schedule="linear")
    seen = []
    orig = FusedStep.take_steps

    def spy(self, memory, rng, count):
        seen.extend(learning_rate_at(self.cfg, self.steps + s, self.total_steps) for s in range(count))
        return orig(self, memory, rng, count)

    FusedStep.take_steps = spy
    try:
        train_vectorised(sc, "deeppro", cfg, seed=1)
    finally:
        FusedStep.take_steps = orig
    n_tti = sc.timing.n_tti
    # By hand: 2 rounds of n_tti TTIs of 3 transitions; TTI k trains if 3 k > 100 and k % 3 == 0.
    hand = sum(2 for k in range(1, 2 * n_tti + 1) if 3 * k > 100 and k % 3 == 0)
    assert len(seen) == hand == gradient_steps_of(cfg, 2 * n_tti, 3)
    assert seen[0] == pytest.approx(1e-3) and seen[-1] == pytest.approx(1e-3 / hand)


def test_target_sync_counts_gradient_steps():
    cfg = DqnConfig(hidden=(8,), batch_size=16, learning_rate=1e-2, target_every_steps=3)
    q, t = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(0))
    fused, memory, rng = FusedStep(q, t, cfg), StackedMemory.of(_memory()), np.random.default_rng(1)
    for k in range(1, 8):
        fused(memory, rng)
        assert torch.equal(fused.theta_minus, fused.theta) == (k % 3 == 0), k


class _FakeScorer:
    def __init__(self, scores):
        self.scores = list(scores)

    def __call__(self, q_network):
        return self.scores.pop(0)


def test_model_selection_keeps_the_best_scored_network():
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=100, select_every=4, hidden=(4,))
    q, _ = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(0))
    sel = Selector(sc, "deeppro", cfg, seed=1, obs_spec=None)
    assert sel.marks == [25, 50, 75, 100]
    sel.scorer = _FakeScorer([30.0, 10.0, 20.0, 40.0])
    kept = None
    for episode in range(1, 101):
        with torch.no_grad():
            for p in q.parameters():
                p.fill_(float(episode))      # the network "at episode e" has every weight e
        sel.after(episode, q)
        if episode == 50:
            kept = {k: v.clone() for k, v in q.state_dict().items()}
    result = dqn.TrainResult(q, cfg, None, [None] * 100, 1.0, 0)
    sel.finish(result)
    assert result.selected_episode == 50 and [e for e, _ in result.selection] == [25, 50, 75, 100]
    for k, v in q.state_dict().items():
        assert torch.equal(v, kept[k])
    assert float(result.last_weights["network.0.weight"][0, 0]) == 100.0


def test_validation_draws_are_disjoint_from_the_evaluation_draws():
    evaluation = set(stream_keys(0, 1000).tolist())     # Section V and simulate: seed 0, runs 0..999
    for seed in (0, 1, 2, 3, 4, 5, 99):
        assert validation_seed(seed) == VALIDATION_SEED_BASE + seed
        validation = set(stream_keys(validation_seed(seed), 1000).tolist())
        assert len(validation) == 1000 and not validation & evaluation


def test_selection_inside_a_training_scores_on_the_validation_streams():
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=4, trainer="vectorised", num_envs=2, gradient_steps=1, learning_starts=50, hidden=(8,),
                    batch_size=16, select_every=2, select_runs=3)
    streams = []
    orig = selection.GreedyScorer.__init__

    def spy(self, sc_, scheme, s, obs_spec):
        streams.append(s.tolist())
        orig(self, sc_, scheme, s, obs_spec)

    selection.GreedyScorer.__init__ = spy
    try:
        result = train_vectorised(sc, "deeppro", cfg, seed=7)
    finally:
        selection.GreedyScorer.__init__ = orig
    assert streams == [stream_keys(VALIDATION_SEED_BASE + 7, 3).tolist()]
    assert [e for e, _ in result.selection] == [2, 4] and result.selected_episode in (2, 4)


def test_presets():
    assert "paper" in PRESETS and "vectorised" in PRESETS and "robust" in PRESETS
    # the default: robust-long on the relative state (docs/deeppro.md)
    assert DEFAULT_PRESET == "robust-long-relative-last" and preset(DEFAULT_PRESET, 10).observation == "relative-last"
    assert preset(DEFAULT_PRESET, 10).head == "branched" and preset("robust-long-relative", 10).head == "joint"
    assert preset(DEFAULT_PRESET, 10).gamma == 0.9 and preset("robust-long-relative-branched", 10).gamma == 0.1
    paper = preset("paper", 400)
    assert paper == DqnConfig(episodes=400)
    # Alg. 2 as the paper gives it: one episode at a time, one gradient step per TTI, eq. 12's squared error,
    # RMSprop at 1e-4 throughout, gamma 0.1, epsilon from 1, the last network kept.
    assert (paper.num_envs, paper.gradient_steps, paper.train_frequency, paper.gamma, paper.learning_rate,
            paper.epsilon_start) == (1, 1, 1, 0.1, 1e-4, 1.0)
    assert (paper.loss, paper.double_dqn, paper.max_grad_norm, paper.lr_schedule, paper.target_every_steps,
            paper.select_every) == ("mse", False, 0.0, "constant", 0, 0)
    from gsrc_mav.rl.config import vectorised
    assert preset("vectorised", 1000) == vectorised(1000)
    for name in ("paper", "vectorised", "robust"):
        assert preset_of(preset(name, 64)) == name
    # robust-long is robust with a budget of at most 800 episodes instead of 500: the same trainer below 500.
    assert "robust-long" in PRESETS and preset("robust-long", 300) == preset("robust", 300)
    long = preset("robust-long", 1000)
    assert long.episodes == 800 and preset("robust", 1000).episodes == 500 and preset_of(long) == "robust-long"
    assert dataclasses.replace(long, episodes=500) == preset("robust", 1000)
    # robust-long-relative is robust-long on the relative state with a budget of at most 640 episodes (the relative
    # state learns in fewer: docs/deeppro.md), nothing else; overrides still win.
    relative = preset("robust-long-relative", 1000)
    assert relative == dataclasses.replace(long, observation="relative", episodes=640)
    assert preset("robust-long-relative", 700) == relative
    assert preset_of(relative) == "robust-long-relative"
    assert preset("robust-long-relative", 100, observation="paper") == preset("robust-long", 100)
    assert preset("paper", 10, gamma=0.5).gamma == 0.5
    with pytest.raises(ScenarioError, match="unknown trainer preset 'nope'; known: paper, vectorised, robust, "
                                            "robust-long, robust-long-relative"):
        preset("nope", 10)


def test_train_cli_without_episodes_trains_the_presets_budget():
    """No --episodes: each capped preset trains its own budget (the default preset too, which is robust-long's
    trainer on another state with a cap of its own), the others DqnConfig's."""
    from gsrc_mav.cli.commands.train import config_from_args
    from gsrc_mav.cli.main import build_parser

    got = {name: config_from_args(build_parser().parse_args(["train", "--out", "x.pt", "--preset", name])).episodes
           for name in PRESETS}
    assert got == {"paper": 400, "vectorised": 400, "robust": 500, "robust-long": 800, "robust-long-relative": 640,
                   "robust-long-relative-plan": 640, "robust-long-relative-queue": 640,
                   "robust-long-relative-branched": 640, "robust-long-relative-last": 640}
    assert config_from_args(build_parser().parse_args(["train", "--out", "x.pt"])).episodes == 640


@pytest.mark.parametrize("bad", [dict(loss="l1"), dict(lr_schedule="cosine"), dict(max_grad_norm=-1),
                                 dict(huber_delta=0), dict(target_every_steps=-1), dict(select_every=-2),
                                 dict(select_runs=0), dict(double_dqn="yes"),
                                 dict(layer_norm=1), dict(head="dueling")])
def test_bad_ingredients_are_refused_on_one_line(bad):
    with pytest.raises(ScenarioError) as e:
        DqnConfig(**bad)
    assert "\n" not in str(e.value) and str(e.value).startswith("dqn.")


def test_train_cli_takes_a_preset_and_the_checkpoint_records_it(tmp_path):
    from gsrc_mav.cli.main import main

    out = tmp_path / "p.pt"
    code = main(["train", "--set", PERFECT[0], *[a for o in PERFECT[1:] for a in ("--set", o)],
                 "--preset", "robust", "--episodes", "4", "--num-envs", "2", "--learning-starts", "50",
                 "--select-every", "2", "--select-runs", "2", "--double-dqn", "false", "--eval-runs", "0",
                 "--out", str(out)])
    assert code == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["hyperparameters"]["double_dqn"] is False and meta["hyperparameters"]["episodes"] == 4
    assert meta["preset"] is None     # flags moved it off the preset: recorded as such, the config in full
    assert meta["selection"]["validation_seed"] == VALIDATION_SEED_BASE + 0 and len(meta["selection"]["scores"]) == 2
    assert "--preset robust" in meta["command"] and "--double-dqn false" in meta["command"]


def test_a_layer_norm_training_saves_and_loads_its_network(tmp_path):
    # The vectorised trainer (FusedStep) on a layer_norm network, saved and loaded: the checkpoint's config
    # rebuilds the LayerNorm, so the loaded network gives the trained one's Q-values exactly.
    sc = load_scenario("paper", PERFECT)
    cfg = preset("robust", 4, num_envs=2, learning_starts=50, select_every=2, select_runs=2, layer_norm=True)
    result = train_policy(sc, "deeppro", cfg, seed=3)
    assert result.steps > 0
    path = tmp_path / "ln.pt"
    save_checkpoint(path, result, sc, "deeppro", 3, "test")
    loaded = load_checkpoint(path, sc)
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in loaded.q_network.network) == 2
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(200, result.obs_spec.dim)).astype(np.float32))
    with torch.no_grad():
        assert torch.equal(result.q_network(obs), loaded.q_network(obs))


def test_branched_head_is_v_plus_each_axis_advantage_less_its_mean_by_hand():
    # Axes of 2 and 3 values (6 actions, the last axis fastest): u = (V, A_1(0), A_1(1), A_2(0), A_2(1), A_2(2)) =
    # (10, 1, 3, 0, 6, 3): mean A_1 = 2, mean A_2 = 3, so Q(a_1, a_2) = 10 + (A_1 - 2) + (A_2 - 3):
    # Q(0, .) = 10 - 1 + (-3, 3, 0) = 6, 12, 9 and Q(1, .) = 10 + 1 + (-3, 3, 0) = 8, 14, 11.
    m = dqn.branched_head(6, (2, 3))
    u = torch.tensor([10.0, 1.0, 3.0, 0.0, 6.0, 3.0])
    torch.testing.assert_close(m @ u, torch.tensor([6.0, 12.0, 9.0, 8.0, 14.0, 11.0]))
    net = QNetwork(1, 6, (), branches=(2, 3))
    assert net.network[-1].out_features == 6 and "head" not in net.state_dict()   # 1 + 2 + 3 units, M not saved
    with torch.no_grad():
        net.network[0].weight.zero_()
        net.network[0].bias.copy_(u)
    torch.testing.assert_close(net(torch.zeros(1, 1))[0], m @ u)
    with pytest.raises(ValueError):
        dqn.branched_head(6, (2, 2))


def test_a_branched_training_saves_and_loads_its_network(tmp_path):
    # The vectorised trainer on the branched head (23 units for paper's 11 x 11 x 1 actions), saved and loaded:
    # the checkpoint's config rebuilds the head, so the loaded network gives the trained one's Q-values exactly.
    sc = load_scenario("paper", PERFECT)
    cfg = preset("robust", 4, num_envs=2, learning_starts=50, select_every=2, select_runs=2, head="branched")
    result = train_policy(sc, "deeppro", cfg, seed=3)
    assert result.steps > 0 and result.q_network.network[-1].out_features == 1 + 11 + 11 + 1
    path = tmp_path / "branched.pt"
    save_checkpoint(path, result, sc, "deeppro", 3, "test")
    loaded = load_checkpoint(path, sc)
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(200, result.obs_spec.dim)).astype(np.float32))
    with torch.no_grad():
        assert loaded.q_network(obs).shape == (200, 121)
        assert torch.equal(result.q_network(obs), loaded.q_network(obs))
