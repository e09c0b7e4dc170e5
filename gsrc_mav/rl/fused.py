"""The vectorised trainer's gradient step written out by hand (:class:`FusedStep`): Eq. 12's loss, its gradient
derived by hand and torch's RMSprop of Eq. 13 on one flat buffer of K members' weights, over the members' replay
memories side by side (:class:`StackedMemory`). Checked step by step against the reference's autograd
:func:`~gsrc_mav.rl.dqn.gradient_step` (tests/test_dqn_fused.py, test_dqn_robust.py, test_dqn_stacked.py); the
arithmetic runs on the training's :class:`~gsrc_mav.rl.backend.StepBackend` (compiled or eager).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .backend import StepBackend
from .config import DqnConfig
from .dqn import QNetwork, ReplayMemory, learning_rate_at

# ---- the stacked replay memory -----------------------------------------------------------------------------

class StackedMemory:
    """K replay memories side by side, one per member of the stacked trainer (:class:`FusedStep`'s members; K = 1
    for one training): the members store the same number of transitions at every TTI, so they share the ring's
    position and fill; each is sampled with its own generator, drawing the indices a lone
    :class:`~gsrc_mav.rl.dqn.ReplayMemory` of its transitions would draw."""

    def __init__(self, members: int, capacity: int, obs_dim: int):
        self.members, self.capacity, self.obs_dim = members, capacity, obs_dim
        self.obs = np.zeros((members, capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((members, capacity, obs_dim), np.float32)
        self.actions = np.zeros((members, capacity), np.int64)
        self.rewards = np.zeros((members, capacity), np.float32)
        self.dones = np.zeros((members, capacity), np.float32)
        self.size = 0
        self.added = 0      # rows ever stored (FusedStep's cache of target values follows it)
        self._pos = 0

    @classmethod
    def of(cls, *memories: ReplayMemory) -> StackedMemory:
        """The lone memories side by side (a copy: the same rows, fill and position), each member sampled as its
        memory is. They must share capacity, fill and position, as the members of one stacked training do."""
        first = memories[0]
        if any((m.capacity, m.obs_dim, m.size, m._pos) != (first.capacity, first.obs_dim, first.size, first._pos)
               for m in memories):
            raise ValueError("StackedMemory.of needs memories of the same capacity, fill and position")
        stacked = cls(len(memories), first.capacity, first.obs_dim)
        for name in ("obs", "next_obs", "actions", "rewards", "dones"):
            getattr(stacked, name)[:] = np.stack([getattr(m, name) for m in memories])
        stacked.size, stacked.added, stacked._pos = first.size, first.size, first._pos
        return stacked

    def add_batch(self, obs, actions, rewards, next_obs, dones) -> None:
        """Each argument stacked over the members: (K, n, ...), stored as ``add`` would store them one by one."""
        n = actions.shape[1]
        k = max(0, n - self.capacity)  # rows that a later row of this same batch overwrites
        idx = (self._pos + np.arange(k, n)) % self.capacity
        self.obs[:, idx], self.actions[:, idx], self.rewards[:, idx], self.next_obs[:, idx], self.dones[:, idx] = (
            obs[:, k:], actions[:, k:], rewards[:, k:], next_obs[:, k:], dones[:, k:])
        self._pos = int((self._pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample_rows(self, n: int, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """The rows of a batch of ``n`` per member, member k's drawn with ``rngs[k]`` as ReplayMemory.sample draws
        them, numbered flat (member * capacity + i): one take per array, not a two-index gather."""
        return (np.stack([rng.integers(0, self.size, size=n) for rng in rngs])
                + (np.arange(self.members) * self.capacity)[:, None]).reshape(-1)

    def take(self, flat: np.ndarray):
        """(S, A, R, S', done) of rows ``flat``, stacked over the members: (K, n, ...) (FusedStep's shapes); rows
        of several batches, ``flat`` (B, K * n), give (B, K, n, ...)."""
        k = self.members
        lead = (*flat.shape[:-1], k, flat.shape[-1] // k)

        def one(a: np.ndarray, tail: tuple) -> torch.Tensor:
            return torch.from_numpy(a.reshape(k * self.capacity, *tail).take(flat.reshape(-1), axis=0)
                                    .reshape(*lead, *tail))

        dim = (self.obs_dim,)
        return (one(self.obs, dim), one(self.actions, ()), one(self.rewards, ()), one(self.next_obs, dim),
                one(self.dones, ()))

    def sample_members(self, n: int, rngs: Sequence[np.random.Generator]):
        """:meth:`take` of :meth:`sample_rows`."""
        return self.take(self.sample_rows(n, rngs))

    def last_rows(self, n: int) -> np.ndarray:
        """Ring positions of the ``n`` rows stored last, oldest first (all stored rows if n >= size)."""
        if n >= self.size:
            return np.arange(self.size)
        return (self._pos - np.arange(n, 0, -1)) % self.capacity

    def next_states(self, rows: np.ndarray) -> torch.Tensor:
        """S' of ring positions ``rows`` of every member: (K, len(rows), obs_dim)."""
        return torch.from_numpy(self.next_obs[:, rows])


# ---- the fused step ----------------------------------------------------------------------------------------

class FusedStep:
    """:func:`~gsrc_mav.rl.dqn.gradient_step` for the vectorised trainer, written out by hand: the same batch, Eq. 12's
    loss, its gradient and torch's RMSprop (alpha 0.99, eps 1e-8) of Eq. 13, with theta held in one flat buffer so that
    the update is four tensor operations where autograd and ``torch.optim.RMSprop`` dispatch about a hundred. On this
    CPU a step of the paper-sized network is bound by that dispatch, not by arithmetic. It is checked step by step
    against the autograd step (tests/test_dqn_fused.py); the reference stays the readable one.

    It steps K networks at once (``q_network`` one QNetwork, or a list of K of the same sizes: the members of
    :func:`~gsrc_mav.rl.train.train_stacked`, one per training seed), each on its own batch from its own memory and
    generator: the layers are stacked K-deep and every product is a batched one (``torch.baddbmm``, ``torch.bmm``), so K
    models cost one dispatch where K steps would cost K. Nothing mixes between members: each member's arithmetic is the
    single model's (tests/test_dqn_stacked.py checks it against K single steps).

    Two things are computed once rather than at every step, with the same result: of the output layer only the
    action taken's row (the loss has no other), and Q(S'; theta^-) of each stored transition once per copy of
    theta^- (``cache_targets``, where theta^- is copied every few episodes; tests/test_dqn_fused.py follows the
    cache while the memory wraps).

    The networks' parameters become views of the flat buffer, so the modules, their checkpoints and the greedy
    generator see every update; ``sync_target`` is theta^- = theta. The deviations a configuration may ask for
    (Double DQN target, Huber loss, gradient-norm clip per member, linear lambda over ``total_steps``, theta^- =
    theta every ``target_every_steps``, LayerNorm in the hidden layers) are checked against autograd with torch's
    own functions (tests/test_dqn_robust.py)."""

    ALPHA, EPS = 0.99, 1e-8     # torch.optim.RMSprop's defaults, which the reference uses
    FLT_MIN = float(torch.finfo(torch.float32).tiny)

    def __init__(self, q_network: QNetwork | Sequence[QNetwork], target_network: QNetwork | Sequence[QNetwork],
                 cfg: DqnConfig, total_steps: int = 0, backend: StepBackend | None = None):
        self.single = isinstance(q_network, QNetwork)
        q_networks = [q_network] if self.single else list(q_network)
        target_networks = [target_network] if self.single else list(target_network)
        if not q_networks or len(q_networks) != len(target_networks):
            raise ValueError("FusedStep needs as many target networks as networks, at least one")
        self.members = len(q_networks)
        self.cfg = cfg
        self.backend = StepBackend() if backend is None else backend    # this training's, with its record
        self.layer_norm = cfg.layer_norm
        self.steps = 0                  # gradient steps taken (the LR schedule's and target_every_steps' clock)
        self.total_steps = total_steps  # gradient steps the whole training takes (the linear LR schedule's end)
        self.theta, self.layers = self._stack(q_networks)
        self.theta_minus, _ = self._stack(target_networks)
        self._shapes = tuple((tuple(w.shape[1:]), tuple(b.shape[1:])) for w, b in self.layers)
        self.grad = torch.zeros_like(self.theta)     # the last step's gradient (after the clip)
        self.square_avg = torch.zeros_like(self.theta)
        # theta^- changes only at sync_target: with theta^- copied every few episodes, Q(S', .; theta^-) of each
        # stored row is computed once per copy (and once for each row stored since), not once per sampling.
        self.cache_targets = not cfg.target_every_steps
        self._targets: torch.Tensor | None = None     # (K, capacity) max Q(S'; theta^-), (K, capacity, A) Double
        self._targets_of: tuple[StackedMemory, int] | None = None   # (the memory, its .added) at the last update
        # The branched head's fixed matrix (QNetwork.head; None: one output per action): the output layer holds
        # its units, and the Q-values are that matrix times them.
        self.head = q_networks[0].head
        self.n_actions = self.layers[-1][0].shape[1] if self.head is None else self.head.shape[0]
        # Member k's output rows in the flat (K * actions, H) view of the output layer's weights.
        self._first_row = torch.arange(self.members).unsqueeze(1) * self.n_actions
        # theta_bar, the weight average (cfg.weight_average): its own networks, views of one more flat buffer.
        self.averaged: list[QNetwork] = []
        self.theta_bar: torch.Tensor | None = None
        if cfg.weight_average:
            self.averaged = [copy.deepcopy(q) for q in q_networks]
            self.theta_bar, _ = self._stack(self.averaged)
        self._constants = (cfg.loss, float(cfg.huber_delta), float(cfg.gamma), bool(cfg.double_dqn),
                           bool(cfg.layer_norm), float(cfg.max_grad_norm), float(cfg.weight_average))

    @staticmethod
    def _views(flat: torch.Tensor, k: int, shapes) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Layer by layer, the K members' weights (K, out, in) then their biases (K, out), each block contiguous:
        member k's weight is a contiguous (out, in) matrix, as a single model's."""
        out, at = [], 0
        for ws, bs in shapes:
            nw, nb = k * math.prod(ws), k * math.prod(bs)
            out.append((flat[at:at + nw].view(k, *ws), flat[at + nw:at + nw + nb].view(k, *bs)))
            at += nw + nb
        return out

    @classmethod
    def _stack(cls, nets: Sequence[QNetwork]):
        members = [[m for m in net.network if isinstance(m, nn.Linear)] for net in nets]
        shapes = [(m.weight.shape, m.bias.shape) for m in members[0]]
        if any([(m.weight.shape, m.bias.shape) for m in linears] != shapes for linears in members):
            raise ValueError("FusedStep stacks networks of the same sizes only")
        flat = torch.cat([torch.stack([linears[j].weight.detach() if t == 0 else linears[j].bias.detach()
                                       for linears in members]).reshape(-1)
                          for j in range(len(shapes)) for t in (0, 1)])
        views = cls._views(flat, len(nets), shapes)
        for k, linears in enumerate(members):
            for m, (w, b) in zip(linears, views):
                m.weight.data, m.bias.data = w[k], b[k]    # the module now reads theta from the flat buffer
        return flat, views

    def q_values(self, x: torch.Tensor) -> torch.Tensor:
        """Q(x; theta) of every member, x of shape (K, batch, inputs): (K, batch, actions)."""
        return forward_q(self.theta, x, self._shapes, self.layer_norm, "none", self.head)

    def greedy_q_values(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`q_values` of the networks :meth:`greedy_networks` names (theta_bar's with a weight average).
        Eager always: the scorings' greedy actions are the single network's (:func:`greedy_rows`)."""
        theta = self.theta if self.theta_bar is None else self.theta_bar
        return forward_q(theta, x, self._shapes, self.layer_norm, "none", self.head)

    def _q(self, theta: torch.Tensor, x: torch.Tensor, reduce: str, pad_to: int = 0) -> torch.Tensor:
        """:func:`forward_q` of ``theta`` on the step's backend. Compiled, x's rows are padded to ``pad_to`` (a
        few sizes, each a kernel of its own) and the padding's values dropped."""
        if not self.backend.compiled:
            return self.backend.run(forward_q, theta, x, self._shapes, self.layer_norm, reduce, self.head,
                                    at_step=self.steps)
        rows = x.shape[1]
        if pad_to > rows:
            x = torch.cat((x, x[:, :1].expand(-1, pad_to - rows, -1)), dim=1)
        q = self.backend.run(forward_q, theta, x, self._shapes, self.layer_norm, reduce, self.head,
                             at_step=self.steps)
        return q[:, :rows]

    def greedy_actions(self, x: torch.Tensor) -> np.ndarray:
        """argmax_A Q(x, A; theta) of every member, x (K, batch, inputs): the behaviour policy's greedy actions,
        on the step's backend."""
        return self._q(self.theta, x, "argmax").numpy()

    def greedy_networks(self, q_networks: Sequence[QNetwork]) -> list[QNetwork]:
        """The networks whose greedy policies are scored and kept: theta_bar's with a weight average, else
        ``q_networks`` (theta's)."""
        return self.averaged or list(q_networks)

    def end_on_greedy(self) -> None:
        """With a weight average the greedy policy is theta_bar's: the networks end on it."""
        if self.theta_bar is not None:
            self.theta.copy_(self.theta_bar)

    def sync_target(self) -> None:
        self.theta_minus.copy_(self.theta)
        self._targets_of = None

    CHUNK = 4096    # rows of S' per product when the cached target values are recomputed

    def _target_values(self, memory: StackedMemory, flat: np.ndarray, b_next: torch.Tensor) -> torch.Tensor:
        """Q(S', .; theta^-) of the batches' rows (rows ``flat`` (B, K * n) of ``memory``, S' = ``b_next``
        (B, K, n, inputs)) where Double DQN needs all of them, else max_a Q(S', a; theta^-): from the cache,
        brought up to date first. (B, K, n[, actions])."""
        k, n = b_next.shape[1:3]

        reduce = "none" if self.cfg.double_dqn else "max"
        if not self.cache_targets:
            return torch.stack([self._q(self.theta_minus, b, reduce) for b in b_next])
        n_actions = self.n_actions
        if self._targets is None or self._targets.shape[1] != memory.capacity:
            self._targets = torch.empty((k, memory.capacity) + ((n_actions,) if self.cfg.double_dqn else ()))
        if self._targets_of is None or self._targets_of[0] is not memory:
            rows = np.arange(memory.size)            # theta^- copied (or another memory): every stored row again
            pad_to = self.CHUNK
        else:
            rows = memory.last_rows(memory.added - self._targets_of[1])   # the rows stored since
            pad_to = min(self.CHUNK, 1 << max(len(rows) - 1, 0).bit_length())    # (num_envs rows per TTI)
        self._targets_of = (memory, memory.added)
        for lo in range(0, len(rows), self.CHUNK):
            part = rows[lo:lo + self.CHUNK]
            self._targets[:, part] = self._q(self.theta_minus, memory.next_states(part), reduce, pad_to)
        flat_targets = self._targets.view(k * memory.capacity, *self._targets.shape[2:])
        return flat_targets.index_select(0, torch.from_numpy(flat.reshape(-1))).view(
            *flat.shape[:-1], k, n, *self._targets.shape[2:])

    def __call__(self, memory: StackedMemory, rng: np.random.Generator | Sequence[np.random.Generator]):
        """One gradient step of every member: :meth:`take_steps` of one."""
        return self.take_steps(memory, rng, 1)[0]

    def take_steps(self, memory: StackedMemory, rng: np.random.Generator | Sequence[np.random.Generator],
                   count: int) -> list:
        """``count`` gradient steps of every member, one after the other: each on a batch of ``cfg.batch_size``
        from ``memory`` (one member's, or the members' stacked memory) drawn with ``rng`` (one generator, or one
        per member). Returns each step's TD loss (a list of one per member for several). The arithmetic is
        :func:`descend`'s, on the training's :class:`~gsrc_mav.rl.backend.StepBackend`.

        The batches are drawn as ``count`` single steps draw them, in order, and the steps are the same steps:
        theta^- stays the same between them (it is copied at episode ends), so the batches are gathered, and
        their target values looked up, at once, and the compiled steps run as one call (the dispatch and the
        guards of one call, not of ``count``). Where theta^- is copied every few gradient steps
        (``target_every_steps``), they are taken one at a time."""
        if count < 1:
            raise ValueError(f"take_steps needs count >= 1, got {count}")
        if count > 1 and self.cfg.target_every_steps:     # theta^- may be copied between two of them
            return [loss for _ in range(count) for loss in self._steps(memory, rng, 1)]
        return self._steps(memory, rng, count)

    def _steps(self, memory: StackedMemory, rng, count: int) -> list:
        cfg = self.cfg
        rngs = [rng] if self.single else rng
        flat = np.stack([memory.sample_rows(cfg.batch_size, rngs) for _ in range(count)])
        b_obs, b_act, b_rew, b_next, b_done = memory.take(flat)
        lrs = tuple(learning_rate_at(cfg, self.steps + s, self.total_steps) for s in range(count))
        with torch.no_grad():
            v_next = self._target_values(memory, flat, b_next)
            losses = self.backend.run(descend_steps, self.theta, self.square_avg, self.grad, self.theta_bar, b_obs,
                                      b_act, b_rew, b_next, b_done, v_next, self._first_row, lrs, self._shapes,
                                      self._constants, self.head, at_step=self.steps)
        self.steps += count
        if cfg.target_every_steps and self.steps % cfg.target_every_steps == 0:
            self.sync_target()
        out = losses.tolist()
        return [step[0] for step in out] if self.single else out


def descend(theta: torch.Tensor, square_avg: torch.Tensor, grad: torch.Tensor, theta_bar: torch.Tensor | None,
            b_obs: torch.Tensor, b_act: torch.Tensor, b_rew: torch.Tensor, b_next: torch.Tensor,
            b_done: torch.Tensor, v_next: torch.Tensor, first_row: torch.Tensor, lr: float | torch.Tensor,
            shapes: tuple, constants: tuple, head: torch.Tensor | None = None) -> torch.Tensor:
    """:class:`FusedStep`'s gradient step on its flat buffers, in place: theta (the K members' layers, as
    :meth:`FusedStep._views` lays them out), RMSprop's ``square_avg``, ``grad`` (left holding the step's
    gradient) and the weight average ``theta_bar`` (None: none). The batch is (K, n, ...); ``v_next`` is
    max_a Q(S', a; theta^-) (all of Q(S', .; theta^-) with Double DQN); ``first_row`` member k's first row in the
    flat output layer; ``lr`` lambda (a 0-d tensor where compiled: :meth:`StepBackend.run`). Returns each member's
    TD loss, (K,). A function of tensors and constants only, so that ``torch.compile`` can fuse it
    (:mod:`gsrc_mav.rl.backend`).

    Only the action taken has a loss, so the output layer is worked in that row alone: Q(S, A) is the dot
    product of the last hidden layer with row A of the output weights, its gradient is added into row A only,
    and the gradient that flows back is row A times the error: a third of the products of the dense form
    (which computes all 121 Q-values and multiplies mostly zeros back). With Double DQN, theta's hidden layers
    run over S and S' in one product each. With a branched head (``head``, QNetwork.head's matrix M) the output
    layer's units u give Q = M u: the step works on the output weights M W_u, M b_u as above, and their gradient
    reaches W_u, b_u as M^T times it."""
    loss_kind, huber_delta, gamma, double_dqn, layer_norm, max_grad_norm, weight_average = constants
    k, n = b_act.shape
    layers = FusedStep._views(theta, k, shapes)
    inputs: list[torch.Tensor] = []
    norms: list[tuple[torch.Tensor, ...]] = []
    hidden = _hidden(layers, torch.cat((b_obs, b_next), dim=1) if double_dqn else b_obs, layer_norm, inputs, norms)
    w_out, b_out = layers[-1] if head is None else _joint(layers[-1], head)
    # y = R + gamma Q(S', A*; theta^-) (1 - done), A* theta^-'s argmax (Alg. 2) or theta's (Double DQN).
    if double_dqn:
        best = torch.baddbmm(b_out.unsqueeze(1), hidden[:, n:], w_out.transpose(1, 2)).argmax(dim=2)
        v_next = v_next.gather(2, best.unsqueeze(2)).squeeze(2)
    target = b_rew + gamma * v_next * (1.0 - b_done)
    h = hidden[:, :n]
    slot = (b_act + first_row).reshape(-1)                                       # row A of member k
    w_taken = w_out.reshape(-1, h.shape[2]).index_select(0, slot).view(k, n, -1)   # (K, n, H)
    err = (h * w_taken).sum(dim=2) + b_out.reshape(-1).index_select(0, slot).view(k, n) - target
    # d loss / d Q(S, A): 2 (Q - y) / n for Eq. 12, (Q - y) clipped to +-delta over n for the Huber loss
    # (torch's huber_loss, mean reduction). Into row A of the output layer, then back through the layers.
    if loss_kind == "huber":
        d, a = huber_delta, err.abs()
        loss = torch.where(a <= d, 0.5 * err * err, d * (a - 0.5 * d)).mean(dim=1)
        d_taken = err.clamp(-d, d) / n
    else:
        loss = (err * err).sum(dim=1) / n
        d_taken = err * (2.0 / n)
    grads: list[tuple[torch.Tensor, torch.Tensor]] = [()] * len(layers)   # (weight, bias) per layer, as theta
    grads[-1] = (torch.zeros_like(w_out).view(-1, w_out.shape[2]).index_add_(
                     0, slot, (d_taken.unsqueeze(2) * h).reshape(-1, h.shape[2])).view(w_out.shape),
                 torch.zeros_like(b_out).view(-1).index_add_(0, slot, d_taken.reshape(-1)).view(b_out.shape))
    if head is not None:    # d loss / d u = M^T d loss / d Q
        grads[-1] = (_per_member(head.T, grads[-1][0]), _per_member(grads[-1][1].unsqueeze(1), head).squeeze(1))
    delta = torch.ops.aten.threshold_backward(d_taken.unsqueeze(2) * w_taken, h, 0.0)   # through ReLU
    for j in range(len(layers) - 2, -1, -1):
        if layer_norm:      # back through y = (x - mean) / sigma: (g - mean g - y mean(g y)) / sigma
            pre, mean, rstd = norms[j]
            delta = torch.ops.aten.native_layer_norm_backward(
                delta, pre[:, :n], (pre.shape[2],), mean[:, :n], rstd[:, :n], None, None, [True, False, False])[0]
        grads[j] = (torch.bmm(delta.transpose(1, 2), inputs[j][:, :n]), torch.sum(delta, dim=1))
        if j:
            delta = torch.ops.aten.threshold_backward(torch.bmm(delta, layers[j][0]), inputs[j][:, :n], 0.0)
    ordered = [g for pair in grads for g in pair]
    if max_grad_norm > 0:   # as torch.nn.utils.clip_grad_norm_, each member on its own norm
        square = sum(g.reshape(k, -1).square().sum(dim=1) for g in ordered)
        scale = (max_grad_norm / (torch.sqrt(square) + 1e-6)).clamp(max=1.0)    # x 1.0 leaves a gradient as it is
        ordered = [g * scale.view(k, *([1] * (g.dim() - 1))) for g in ordered]
    grad.copy_(torch.cat([g.reshape(-1) for g in ordered]))
    # RMSprop, Eq. 13, over all of theta (every member's) at once.
    # Clamped at the smallest normal float: a weight whose gradient stays 0 (an output row no batch took) decays
    # its average into subnormals, whose square root costs ~30x; sqrt(FLT_MIN) + eps is eps, as sqrt of any
    # subnormal + eps is, so the update is the same number.
    square_avg.mul_(FusedStep.ALPHA).addcmul_(grad, grad, value=1.0 - FusedStep.ALPHA).clamp_min_(FusedStep.FLT_MIN)
    if isinstance(lr, torch.Tensor):    # compiled: a 0-d tensor, so that a new lambda is not a new kernel
        theta.sub_(lr * grad / torch.sqrt(square_avg).add_(FusedStep.EPS))
    else:
        theta.addcdiv_(grad, torch.sqrt(square_avg).add_(FusedStep.EPS), value=-lr)
    if theta_bar is not None:       # theta_bar += tau (theta - theta_bar)
        theta_bar.lerp_(theta, weight_average)
    return loss


def descend_steps(theta: torch.Tensor, square_avg: torch.Tensor, grad: torch.Tensor, theta_bar: torch.Tensor | None,
                  b_obs: torch.Tensor, b_act: torch.Tensor, b_rew: torch.Tensor, b_next: torch.Tensor,
                  b_done: torch.Tensor, v_next: torch.Tensor, first_row: torch.Tensor,
                  lrs: tuple[float, ...] | torch.Tensor, shapes: tuple, constants: tuple,
                  head: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`descend` once per batch of (B, K, n, ...), in order, batch b at lambda ``lrs[b]`` (a tensor (B,)
    where compiled): each member's TD losses, (B, K)."""
    return torch.stack([descend(theta, square_avg, grad, theta_bar, b_obs[b], b_act[b], b_rew[b], b_next[b],
                                b_done[b], v_next[b], first_row, lrs[b], shapes, constants, head)
                        for b in range(b_act.shape[0])])


def forward_q(theta: torch.Tensor, x: torch.Tensor, shapes: tuple, layer_norm: bool, reduce: str,
              head: torch.Tensor | None = None) -> torch.Tensor:
    """Q(x) of the K members whose layers flat buffer ``theta`` holds (:meth:`FusedStep._views`), x (K, rows,
    inputs): all Q-values (``reduce`` "none"), their max ("max") or argmax ("argmax") over the actions; ``head``
    the branched head's matrix (None: one output per action)."""
    layers = FusedStep._views(theta, x.shape[0], shapes)
    w, b = layers[-1] if head is None else _joint(layers[-1], head)
    q = torch.baddbmm(b.unsqueeze(1), _hidden(layers, x, layer_norm), w.transpose(1, 2))
    if reduce == "max":
        return q.max(dim=2).values
    return q.argmax(dim=2) if reduce == "argmax" else q


def _joint(layer: tuple[torch.Tensor, torch.Tensor], head: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The branched output layer (W_u (K, units, H), b_u (K, units)) as one output per action: M W_u, M b_u."""
    w_u, b_u = layer
    return _per_member(head, w_u), _per_member(b_u.unsqueeze(1), head.T).squeeze(1)


def _per_member(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b with the members' products taken one by one (torch.bmm on CPU), as a lone member's are: a broadcast
    matmul over K members would be one product whose rounding depends on K. a or b may be one matrix for all."""
    k = max(a.shape[0] if a.dim() == 3 else 1, b.shape[0] if b.dim() == 3 else 1)
    return torch.bmm(a.expand(k, *a.shape[-2:]), b.expand(k, *b.shape[-2:]))


def _hidden(layers, x: torch.Tensor, layer_norm: bool, keep: list | None = None,
            norms: list | None = None) -> torch.Tensor:
    """The hidden layers of ``layers`` over x (K, rows, inputs): the last hidden activations. ``keep`` gets each
    layer's input (the output layer's last), ``norms`` each hidden pre-activation, mean and 1 / sigma (layer_norm
    only), for the backward pass."""
    for w, b in layers[:-1]:
        if keep is not None:
            keep.append(x)
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if layer_norm:      # (x - mean) / sqrt(var + eps) over the units: torch's own kernel, one call
            pre = x
            x, mean, rstd = torch.native_layer_norm(pre, (pre.shape[2],), None, None, QNetwork.LN_EPS)
            if norms is not None:
                norms.append((pre, mean, rstd))
        x = torch.relu_(x)
    if keep is not None:
        keep.append(x)
    return x


