"""FusedStep (the vectorised trainer's gradient step, written out by hand) against gradient_step (autograd and
torch.optim.RMSprop, the readable reference): from the same weights and the same samples, the same losses and
the same weights after every step, theta^- copies included, for one, two and three hidden layers."""

import numpy as np
import pytest
import torch

from gsrc_mav.rl.dqn import DqnConfig, FusedStep, ReplayMemory, _networks, gradient_step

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
    q_ref, t_ref = _networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3))
    opt = torch.optim.RMSprop(q_ref.parameters(), lr=cfg.learning_rate)
    q, t = _networks(OBS_DIM, N_ACTIONS, cfg, np.random.default_rng(3))
    fused = FusedStep(q, t, cfg)
    rng_ref, rng = np.random.default_rng(5), np.random.default_rng(5)
    x = torch.from_numpy(np.random.default_rng(7).normal(size=(64, OBS_DIM)).astype(np.float32))
    start = q(x).detach().clone()
    for k in range(60):
        loss_ref, loss = gradient_step(q_ref, t_ref, opt, memory, cfg, rng_ref), fused(memory, rng)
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
