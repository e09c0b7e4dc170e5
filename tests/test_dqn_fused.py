"""FusedStep (the vectorised trainer's gradient step, written out by hand) against gradient_step (autograd and
torch.optim.RMSprop, the readable reference): from the same weights and the same samples, the same losses and
the same weights after every step, theta^- copies included, for one, two and three hidden layers."""

import numpy as np
import pytest
import torch

from gsrc_mav.rl.config import DqnConfig
from gsrc_mav.rl.dqn import ReplayMemory, gradient_step, init_networks
from gsrc_mav.rl.fused import FusedStep, StackedMemory

OBS_DIM, N_ACTIONS = 4, 9


def _memory(n: int = 2000) -> ReplayMemory:
    r = np.random.default_rng(11)
    m = ReplayMemory(n, OBS_DIM)
    m.add_batch(r.normal(size=(n, OBS_DIM)).astype(np.float32), r.integers(N_ACTIONS, size=n),
                r.normal(size=n).astype(np.float32), r.normal(size=(n, OBS_DIM)).astype(np.float32),
                (r.random(n) < 0.2).astype(np.float32))
    return m


@pytest.mark.parametrize("hidden", [(16,), (32, 16), (8, 8, 8)])
def test_fused_step_takes_the_reference_steps(hidden):
    torch.set_num_threads(1)
    cfg = DqnConfig(hidden=hidden, batch_size=48, learning_rate=3e-3, gamma=0.1)
    memory = _memory()
    stacked = StackedMemory.of(memory)      # the same rows, as FusedStep reads them
    q_ref, t_ref = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3))
    opt = torch.optim.RMSprop(q_ref.parameters(), lr=cfg.learning_rate)
    q, t = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3))
    fused = FusedStep(q, t, cfg)
    rng_ref, rng = np.random.default_rng(5), np.random.default_rng(5)
    x = torch.from_numpy(np.random.default_rng(7).normal(size=(64, OBS_DIM)).astype(np.float32))
    start = q(x).detach().clone()
    for k in range(60):
        loss_ref, loss = gradient_step(q_ref, t_ref, opt, memory, cfg, rng_ref), fused(stacked, rng)
        assert loss == pytest.approx(loss_ref, rel=1e-5)
        if k % 20 == 19:    # theta^- = theta
            t_ref.load_state_dict(q_ref.state_dict())
            fused.sync_target()
    for a, b in zip(q_ref.parameters(), q.parameters()):
        torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-5, atol=1e-6)
    # The module reads theta from the fused buffer: its outputs moved, as the reference's did.
    with torch.no_grad():
        torch.testing.assert_close(q(x), q_ref(x), rtol=1e-5, atol=1e-6)
        assert not torch.allclose(q(x), start)
        torch.testing.assert_close(t(x), t_ref(x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("double_dqn,layer_norm", [(False, False), (True, True)])
def test_cached_target_values_follow_the_memory_and_the_copies(double_dqn, layer_norm):
    """The cache of Q(S'; theta^-) while the memory fills, wraps round its ring and theta^- is copied (rows stored
    after the cache was computed, rows overwritten, every copy): the losses the reference's at every step, the
    weights those of the same step computing Q(S'; theta^-) of each batch afresh."""
    torch.set_num_threads(1)
    cfg = DqnConfig(hidden=(16, 16), batch_size=32, learning_rate=3e-3, gamma=0.9, double_dqn=double_dqn,
                    layer_norm=layer_norm, loss="huber")
    r = np.random.default_rng(11)
    memories = [ReplayMemory(300, OBS_DIM), StackedMemory(1, 300, OBS_DIM), StackedMemory(1, 300, OBS_DIM)]

    def add(n):
        rows = (r.normal(size=(n, OBS_DIM)).astype(np.float32), r.integers(N_ACTIONS, size=n),
                r.normal(size=n).astype(np.float32), r.normal(size=(n, OBS_DIM)).astype(np.float32),
                (r.random(n) < 0.2).astype(np.float32))
        memories[0].add_batch(*rows)
        for m in memories[1:]:
            m.add_batch(*(a[None] for a in rows))

    q_ref, t_ref = init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3))
    opt = torch.optim.RMSprop(q_ref.parameters(), lr=cfg.learning_rate)
    nets = [init_networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3)) for _ in range(2)]
    cached, fresh = (FusedStep(q, t, cfg) for q, t in nets)
    fresh.cache_targets = False
    assert cached.cache_targets
    rngs = [np.random.default_rng(5) for _ in range(3)]
    add(100)
    for k in range(80):
        add(int(r.integers(1, 40)))                 # 100 + ~1600 rows through a ring of 300
        loss_ref = gradient_step(q_ref, t_ref, opt, memories[0], cfg, rngs[0])
        loss, loss_fresh = cached(memories[1], rngs[1]), fresh(memories[2], rngs[2])
        assert loss == pytest.approx(loss_ref, rel=1e-5) and loss == pytest.approx(loss_fresh, rel=1e-6)
        if k % 9 == 8:
            t_ref.load_state_dict(q_ref.state_dict())
            cached.sync_target()
            fresh.sync_target()
    assert memories[1].added > 1500
    for a, b in zip(nets[1][0].parameters(), nets[0][0].parameters()):
        torch.testing.assert_close(b.detach(), a.detach(), rtol=1e-5, atol=1e-6)
