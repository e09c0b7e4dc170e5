"""FusedStep's two backends (GSRC_MAV_STEP, a StepBackend per training): the compiled step (torch.compile) takes the
eager step's gradient steps to float rounding, keeps a stacked member's training its lone one bit for bit, every backend
a training ran on is in its record and its checkpoint (a compiled step that fails is a recorded switch to eager under
"auto", a one-line stop under "compiled"), and a bad value is a one-line error; and the weight average (weight_average):
theta_bar is the exponential moving average of theta computed by hand, and the greedy policy scored and kept is
theta_bar's.

The rest of the suite runs the eager backend (conftest.py): compiling each tiny test network's kernels would cost
seconds per shape. The compiled tests compile theirs once per shape (a few seconds each, cached on disk after)."""

import json
import shutil

import numpy as np
import pytest
import torch

from gsrc_mav.model.scenario import ScenarioError, load_scenario
from gsrc_mav.rl import backend as backend_module
from gsrc_mav.rl.backend import StepBackend, StepBackendError, requested_step_backend
from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.dqn import init_networks
from gsrc_mav.rl.env import ObservationSpec, action_table
from gsrc_mav.rl.fused import FusedStep, StackedMemory
from gsrc_mav.rl.selection import GreedyScorer, Selector, score_members
from gsrc_mav.rl.train import train_stacked, train_vectorised

from .conftest import PERFECT

OBS_DIM, N_ACTIONS, K = 4, 9, 2
# torch.compile's CPU backend writes C++: without a compiler, "auto" runs eager (tested below) and these cannot run.
needs_compiler = pytest.mark.skipif(not any(shutil.which(c) for c in ("g++", "c++", "clang++")),
                                    reason="torch.compile needs a C++ compiler")


def _memory(n: int = 1500) -> StackedMemory:
    memory = StackedMemory(K, 2000, OBS_DIM)
    g = np.random.default_rng(3)
    memory.add_batch(g.normal(size=(K, n, OBS_DIM)).astype(np.float32), g.integers(N_ACTIONS, size=(K, n)),
                     g.normal(scale=2.0, size=(K, n)).astype(np.float32),
                     g.normal(size=(K, n, OBS_DIM)).astype(np.float32), (g.random((K, n)) < 0.1).astype(np.float32))
    return memory


def _steps(backend: str, monkeypatch, cfg: DqnConfig, steps: int = 25):
    monkeypatch.setenv("GSRC_MAV_STEP", backend)
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg, total_steps=steps)
    memory, rngs = _memory(), [np.random.default_rng(5 + k) for k in range(K)]
    losses = [step(memory, rngs) for _ in range(steps)]
    assert step.backend.record == [{"backend": backend, "from_step": 0}]
    return step, losses


@needs_compiler
@pytest.mark.parametrize("extra", [
    dict(loss="huber", layer_norm=True),
    dict(double_dqn=True, lr_schedule="linear", max_grad_norm=0.05),
])
def test_the_compiled_step_takes_the_eager_steps(monkeypatch, extra):
    cfg = DqnConfig(hidden=(16, 8), batch_size=48, learning_rate=3e-3, gamma=0.5, **extra)
    eager, want = _steps("eager", monkeypatch, cfg)
    compiled, got = _steps("compiled", monkeypatch, cfg)
    for g, w in zip(got, want):
        assert g == pytest.approx(w, rel=1e-4, abs=1e-6)
    torch.testing.assert_close(compiled.theta, eager.theta, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(compiled.square_avg, eager.square_avg, rtol=1e-3, atol=1e-9)
    torch.testing.assert_close(compiled.grad, eager.grad, rtol=1e-3, atol=1e-6)
    assert not torch.equal(compiled.theta, _steps("eager", monkeypatch, cfg, steps=1)[0].theta)   # it moved


TOGETHER = {
    "huber+ln+linear": dict(loss="huber", layer_norm=True, lr_schedule="linear"),
    "double+clip+average": dict(double_dqn=True, max_grad_norm=0.05, weight_average=0.01, trainer="vectorised"),
    # theta^- copied every 3 gradient steps: take_steps goes one step at a time, syncing after steps 3 and 6
    "target_every_steps": dict(target_every_steps=3),
}


@pytest.mark.parametrize("backend,extra", [
    ("eager", "huber+ln+linear"), ("eager", "double+clip+average"), ("eager", "target_every_steps"),
    pytest.param("compiled", "huber+ln+linear", marks=needs_compiler),
])
def test_steps_taken_together_are_the_single_steps(monkeypatch, backend, extra):
    # take_steps(count) draws count batches as count single steps draw them and takes the same steps, in one
    # call: eager bit for bit (the same operations), compiled to rounding (one graph of count steps).
    cfg = DqnConfig(hidden=(16, 8), batch_size=48, learning_rate=3e-3, **TOGETHER[extra])
    one, want = _steps(backend, monkeypatch, cfg, steps=6)
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k)) for k in range(K)]
    together = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg, total_steps=6)
    memory, rngs = _memory(), [np.random.default_rng(5 + k) for k in range(K)]
    got = together.take_steps(memory, rngs, 2) + together.take_steps(memory, rngs, 4)
    assert together.steps == 6 and len(got) == 6 and all(len(step) == K for step in got)
    if backend == "eager":
        assert got == want
        for name in ("theta", "theta_minus", "square_avg", "grad", "theta_bar"):
            a, b = getattr(together, name), getattr(one, name)
            assert (a is None and b is None) or torch.equal(a, b), name
    else:
        for g, w in zip(got, want):
            assert g == pytest.approx(w, rel=1e-5, abs=1e-7)
        torch.testing.assert_close(together.theta, one.theta, rtol=1e-5, atol=1e-7)
    # The rows drawn next are the ones single steps would draw next: the generators are where theirs are.
    reference = [np.random.default_rng(5 + k) for k in range(K)]
    for r in reference:
        for _ in range(6):
            r.integers(0, memory.size, size=48)
    assert [r.integers(1 << 30) for r in rngs] == [r.integers(1 << 30) for r in reference]
    with pytest.raises(ValueError, match="count >= 1"):
        together.take_steps(memory, rngs, 0)


def test_a_single_networks_steps_taken_together_are_its_single_steps(monkeypatch):
    # One network (not a list): take_steps gives one loss per step, as __call__ gives one float.
    monkeypatch.setenv("GSRC_MAV_STEP", "eager")
    cfg = DqnConfig(hidden=(16,), batch_size=32, learning_rate=3e-3, loss="huber")
    memory = StackedMemory(1, 2000, OBS_DIM)
    g = np.random.default_rng(3)
    memory.add_batch(g.normal(size=(1, 900, OBS_DIM)).astype(np.float32), g.integers(N_ACTIONS, size=(1, 900)),
                     g.normal(size=(1, 900)).astype(np.float32), g.normal(size=(1, 900, OBS_DIM)).astype(np.float32),
                     np.zeros((1, 900), np.float32))
    steps = []
    for together in (False, True):
        q, t = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(9))
        step, rng = FusedStep(q, t, cfg), np.random.default_rng(4)
        losses = step.take_steps(memory, rng, 5) if together else [step(memory, rng) for _ in range(5)]
        assert len(losses) == 5 and all(type(x) is float for x in losses)
        steps.append((losses, step.theta.clone()))
    assert steps[0][0] == steps[1][0] and torch.equal(steps[0][1], steps[1][1])


@needs_compiler
def test_a_compiled_stacked_training_gives_each_seed_its_lone_training(monkeypatch):
    monkeypatch.setenv("GSRC_MAV_STEP", "compiled")
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=8, trainer="vectorised", num_envs=4, gradient_steps=2, hidden=(16,), batch_size=32,
                    learning_starts=100, learning_rate=1e-3, loss="huber", layer_norm=True, select_every=2,
                    select_runs=5)
    stacked = train_stacked(sc, "deeppro", cfg, (3, 4))
    alone = train_vectorised(sc, "deeppro", cfg, seed=4)
    assert stacked[1].step_backends == alone.step_backends == [{"backend": "compiled", "from_step": 0}]
    sa, sb = stacked[1].q_network.state_dict(), alone.q_network.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [h.loss for h in stacked[1].history] == [h.loss for h in alone.history]
    assert stacked[1].selection == alone.selection


def _failing_compile(after: int):
    """A torch.compile whose compiled calls fail from the ``after``-th on (0: at once, as without a C++ compiler;
    later: as dynamo's recompile limit, hit mid-training), the calls before it running ``fn`` eager."""
    calls = [0]

    def compile_(fn, **_):
        def call(*args):
            calls[0] += 1
            if calls[0] > after:
                raise RuntimeError("no C++ compiler\nsecond line")
            return fn(*args)        # (descend takes lambda as a tensor, as the compiled step gets it)
        return call
    return compile_


def test_auto_runs_eager_from_the_step_where_compilation_fails_and_records_it(monkeypatch):
    # Failing at once (no C++ compiler): "auto" warns and takes the eager steps, bit for bit the eager backend's,
    # and the record says eager from step 0 with the reason. Failing after 2 compiled calls (mid-training): the
    # record is compiled from 0, then eager from the step where it failed.
    cfg = DqnConfig(hidden=(16,), batch_size=32, learning_rate=3e-3, loss="huber")
    eager, want = _steps("eager", monkeypatch, cfg, steps=3)
    monkeypatch.setattr(backend_module, "_compiled_fns", {})
    monkeypatch.setattr(torch, "compile", _failing_compile(after=0))
    monkeypatch.setenv("GSRC_MAV_STEP", "auto")
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg, total_steps=3)
    memory, rngs = _memory(), [np.random.default_rng(5 + k) for k in range(K)]
    with pytest.warns(RuntimeWarning, match="torch.compile failed at gradient step 0"):
        got = [step(memory, rngs) for _ in range(3)]
    assert got == want and torch.equal(step.theta, eager.theta)
    assert step.backend.record == [{"backend": "eager", "from_step": 0, "reason": "RuntimeError: no C++ compiler"}]

    monkeypatch.setattr(backend_module, "_compiled_fns", {})
    monkeypatch.setattr(torch, "compile", _failing_compile(after=3))     # step 0: 2 calls (targets, step); 1: 1
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg, total_steps=5)
    with pytest.warns(RuntimeWarning, match="torch.compile failed at gradient step 2"):
        for _ in range(5):
            step(memory, rngs)
    assert step.backend.record == [{"backend": "compiled", "from_step": 0},
                                   {"backend": "eager", "from_step": 2, "reason": "RuntimeError: no C++ compiler"}]
    assert step.steps == 5


def test_a_failing_compiled_step_stops_a_compiled_training_on_one_line(monkeypatch):
    cfg = DqnConfig(hidden=(16,), batch_size=32, learning_rate=3e-3)
    monkeypatch.setattr(backend_module, "_compiled_fns", {})
    monkeypatch.setattr(torch, "compile", _failing_compile(after=2))     # step 0's two calls run, step 1's fails
    monkeypatch.setenv("GSRC_MAV_STEP", "compiled")
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    memory, rngs = _memory(), [np.random.default_rng(5 + k) for k in range(K)]
    step(memory, rngs)
    with pytest.raises(StepBackendError) as e:
        step(memory, rngs)
    assert str(e.value) == ("GSRC_MAV_STEP: the compiled step failed at gradient step 1 (RuntimeError: no C++ "
                            "compiler); GSRC_MAV_STEP=auto goes on eager, recorded")
    assert step.steps == 1 and step.backend.record == [{"backend": "compiled", "from_step": 0}]


def test_a_trainings_backend_record_reaches_its_checkpoint(monkeypatch, tmp_path):
    # A vectorised training whose compiled step fails after its first compiled calls: the result and the saved
    # JSON list both backends with the step each ran from; the loaded policy reads the list back. Two trainings
    # in one process keep their own records (no process-wide backend).
    from gsrc_mav.rl.checkpoint import load_checkpoint, save_checkpoint

    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=4, trainer="vectorised", num_envs=2, gradient_steps=2, hidden=(8,), batch_size=16,
                    learning_starts=50)
    monkeypatch.setattr(backend_module, "_compiled_fns", {})
    monkeypatch.setattr(torch, "compile", _failing_compile(after=40))     # ~25 TTIs of forward passes, then steps
    monkeypatch.setenv("GSRC_MAV_STEP", "auto")
    with pytest.warns(RuntimeWarning, match="torch.compile failed"):
        result = train_vectorised(sc, "deeppro", cfg, seed=2)
    (switch,) = [r for r in result.step_backends if r["backend"] == "eager"]
    assert result.step_backends[0] == {"backend": "compiled", "from_step": 0} and switch["from_step"] > 0
    assert switch["reason"] == "RuntimeError: no C++ compiler"
    path, jpath = save_checkpoint(tmp_path / "b.pt", result, sc, "deeppro", 2, "test")
    assert json.loads(jpath.read_text())["step_backends"] == result.step_backends
    assert load_checkpoint(path, sc).step_backends == result.step_backends
    monkeypatch.setenv("GSRC_MAV_STEP", "eager")
    assert train_vectorised(sc, "deeppro", cfg, seed=2).step_backends == [{"backend": "eager", "from_step": 0}]


def test_an_unknown_backend_is_a_one_line_error(monkeypatch):
    monkeypatch.setenv("GSRC_MAV_STEP", "fast")
    with pytest.raises(ScenarioError, match="GSRC_MAV_STEP"):
        requested_step_backend()
    with pytest.raises(ScenarioError, match="GSRC_MAV_STEP"):
        StepBackend()
    monkeypatch.setenv("GSRC_MAV_STEP", "")
    assert requested_step_backend() == "auto" and StepBackend().mode == "auto"


def test_theta_bar_is_the_moving_average_of_theta(monkeypatch):
    monkeypatch.setenv("GSRC_MAV_STEP", "eager")
    tau = 0.25
    cfg = DqnConfig(hidden=(16,), batch_size=32, learning_rate=3e-3, weight_average=tau, trainer="vectorised")
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    memory, rngs = _memory(), [np.random.default_rng(5 + k) for k in range(K)]
    want = step.theta.clone().double()
    for _ in range(6):
        step(memory, rngs)
        want = want + tau * (step.theta.double() - want)
    torch.testing.assert_close(step.theta_bar.double(), want, rtol=1e-5, atol=1e-7)
    assert not torch.equal(step.theta_bar, step.theta)
    # The averaged networks read theta_bar; the scored and kept networks are theirs.
    assert torch.equal(step.averaged[1].network[0].weight, FusedStep._views(step.theta_bar, K, step._shapes)[0][0][1])
    assert step.greedy_networks([q for q, _ in nets]) == step.averaged


def test_selection_scores_theta_bar_and_a_training_ends_on_it(monkeypatch):
    monkeypatch.setenv("GSRC_MAV_STEP", "eager")
    sc = load_scenario("paper", PERFECT)
    cfg = DqnConfig(episodes=4, trainer="vectorised", hidden=(16,), layer_norm=True, select_every=1, select_runs=6,
                    weight_average=0.5)
    obs_spec = ObservationSpec.from_scenario(sc, cfg.observation)
    nets = [init_networks(obs_spec.dim, len(action_table(sc)), cfg, np.random.default_rng(20 + k)) for k in range(K)]
    step = FusedStep([q for q, _ in nets], [t for _, t in nets], cfg)
    step.theta_bar.mul_(0.5)            # theta_bar != theta: which one is scored shows
    selectors = [Selector(sc, "deeppro", cfg, seed, obs_spec) for seed in (3, 4)]
    score_members(selectors, 4, [q for q, _ in nets], step)
    want = [GreedyScorer(sc, "deeppro", s.scorer.streams, obs_spec)(a) for s, a in zip(selectors, step.averaged)]
    assert [s.scores for s in selectors] == [[(4, w)] for w in want]
    # A training with an average ends on theta_bar: its network is the kept (or last) average.
    cfg = DqnConfig(episodes=8, trainer="vectorised", num_envs=4, gradient_steps=2, hidden=(16,), batch_size=32,
                    learning_starts=100, learning_rate=1e-3, weight_average=0.1)
    result = train_vectorised(sc, "deeppro", cfg, seed=4)
    plain = train_vectorised(sc, "deeppro", DqnConfig(**{**cfg.to_dict(), "hidden": (16,), "weight_average": 0.0}),
                             seed=4)
    assert [h.loss for h in result.history] == [h.loss for h in plain.history]     # the same theta trajectory
    assert not torch.equal(result.q_network.network[0].weight, plain.q_network.network[0].weight)
