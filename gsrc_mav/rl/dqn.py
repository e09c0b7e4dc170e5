"""DeepPro's C&C generator: the DQN of Alg. 2, in one module to read beside the paper (CleanRL's layout).

The hyper-parameters are :class:`~gsrc_mav.rl.config.DqnConfig`, in ``config.py`` beside this module so that
``gsrc-mav train --help`` lists them without importing torch (the paper gives epsilon_start = 1, gamma = 0.1 and
RMSprop's lambda = 1e-4; every other size is ours and says so). Here, top to bottom: the Q-network, the epsilon
schedule, the replay memory, the training loop of Alg. 2, and the checkpoint format with the greedy
:class:`DqnGenerator` that ``make_generator("dqn", ...)`` returns. Randomness comes from one
``numpy.random.Generator`` built from the seed; torch's initialisation draws from a torch generator seeded from it,
so the same seed trains the same weights.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..model.scenario import BUILTIN_SCHEMES, PAPER_SCHEMES, Scenario, ScenarioError, SchemeSpec, Trajectory
from ..model.trajectories import TargetTrajectory
from .config import VECTORISED, DqnConfig, preset_of  # noqa: F401  (VECTORISED: the vectorised trainer's preset)
from .env import ObservationSpec, WaypointEnv, action_table

CHECKPOINT_DIR = Path(__file__).parents[1] / "checkpoints"
FORMAT = "gsrc-mav-dqn/1"


# ---- the Q-network ---------------------------------------------------------------------------------------

class QNetwork(nn.Module):
    """Q(S, .; theta): one value per action of V^X x V^Y x V^Z. With ``layer_norm``, each hidden pre-activation is
    normalised over its units before the ReLU, without affine parameters: theta stays the Linear layers' weights
    and biases alone (FusedStep's flat buffer, the checkpoints' tensors), and the following Linear already scales
    and shifts what the normalisation emits (PQN's placement; Bjorck et al. normalise to bound the features)."""

    LN_EPS = 1e-5   # torch.nn.LayerNorm's default, which FusedStep uses too

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...], layer_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            norm = [nn.LayerNorm(h, eps=self.LN_EPS, elementwise_affine=False)] if layer_norm else []
            layers += [nn.Linear(width, h), *norm, nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.network = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """epsilon at step t: linear from ``start`` to ``end`` over ``duration`` steps, then ``end``."""
    slope = (end - start) / max(duration, 1)
    return max(slope * t + start, end) if end <= start else min(slope * t + start, end)


# ---- the replay memory -----------------------------------------------------------------------------------

class ReplayMemory:
    """M: a ring buffer of (S_i, A_i, R_i, S_{i+1}, done), sampled uniformly."""

    members = 1

    def __init__(self, capacity: int, obs_dim: int):
        self.capacity, self.obs_dim = capacity, obs_dim
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.size = 0
        self.added = 0      # rows ever stored (FusedStep's cache of target values follows it)
        self._pos = 0

    def add(self, obs, action: int, reward: float, next_obs, done: bool) -> None:
        k = self._pos
        self.obs[k], self.actions[k], self.rewards[k], self.next_obs[k], self.dones[k] = (
            obs, action, reward, next_obs, float(done))
        self._pos = (k + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.added += 1

    def add_batch(self, obs, actions, rewards, next_obs, dones) -> None:
        """Rows of transitions at once (the vectorised trainer), stored as ``add`` would store them one by one."""
        n = len(actions)
        k = max(0, n - self.capacity)  # rows that a later row of this same batch overwrites
        idx = (self._pos + np.arange(k, n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx] = (
            obs[k:], actions[k:], rewards[k:], next_obs[k:], dones[k:])
        self._pos = int((self._pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample(self, n: int, rng: np.random.Generator):
        """A batch of ``n`` drawn uniformly with ``rng``: (S, A, R, S', done), each of ``n`` rows."""
        return tuple(t[0] for t in self.take(self.sample_rows(n, [rng])))

    def sample_rows(self, n: int, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """The rows of a batch of ``n`` per member, member k's drawn with ``rngs[k]`` as :meth:`sample` draws them,
        numbered flat (member * capacity + i)."""
        (rng,) = rngs
        return rng.integers(0, self.size, size=n)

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
        return torch.from_numpy(self.next_obs.reshape(self.members, self.capacity, self.obs_dim)[:, rows])


class StackedMemory(ReplayMemory):
    """K replay memories side by side, one per member of :func:`train_stacked`: the members store the same number
    of transitions at every TTI, so they share the ring's position and fill; each is sampled with its own
    generator, drawing the indices a lone :class:`ReplayMemory` of its transitions would draw."""

    def __init__(self, members: int, capacity: int, obs_dim: int):
        self.members, self.capacity, self.obs_dim = members, capacity, obs_dim
        self.obs = np.zeros((members, capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((members, capacity, obs_dim), np.float32)
        self.actions = np.zeros((members, capacity), np.int64)
        self.rewards = np.zeros((members, capacity), np.float32)
        self.dones = np.zeros((members, capacity), np.float32)
        self.size = 0
        self.added = 0
        self._pos = 0

    def add(self, *_):
        raise TypeError("a StackedMemory stores every member's rows at once: add_batch")

    def add_batch(self, obs, actions, rewards, next_obs, dones) -> None:
        """Each argument stacked over the members: (K, n, ...)."""
        n = actions.shape[1]
        k = max(0, n - self.capacity)
        idx = (self._pos + np.arange(k, n)) % self.capacity
        self.obs[:, idx], self.actions[:, idx], self.rewards[:, idx], self.next_obs[:, idx], self.dones[:, idx] = (
            obs[:, k:], actions[:, k:], rewards[:, k:], next_obs[:, k:], dones[:, k:])
        self._pos = int((self._pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample(self, n, rng):
        raise TypeError("a StackedMemory is sampled per member: sample_members")

    def sample_rows(self, n: int, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        # Row member * capacity + i of the arrays seen flat: one take per array, not a two-index gather.
        return (np.stack([rng.integers(0, self.size, size=n) for rng in rngs])
                + (np.arange(self.members) * self.capacity)[:, None]).reshape(-1)


# ---- training: Alg. 2 ------------------------------------------------------------------------------------

@dataclass
class EpisodeLog:
    episode: int
    mse: float          # Eq. 9 over the episode just played (with exploration)
    epsilon: float      # at its last TTI
    loss: float         # mean TD loss over its gradient steps (nan before learning starts)


@dataclass
class TrainResult:
    q_network: QNetwork
    config: DqnConfig
    obs_spec: ObservationSpec
    history: list[EpisodeLog]
    seconds: float
    steps: int
    selection: list[tuple[int, float]] = dataclasses.field(default_factory=list)  # (episode, validation MSE)
    selected_episode: int | None = None     # the episode whose network was kept (None: the last, Alg. 2)
    select_seconds: float = 0.0             # of ``seconds``, the time spent scoring on validation draws
    last_weights: dict[str, torch.Tensor] | None = None  # the last network's, where selection kept another
    step_backend: str = "autograd"          # the gradient steps' arithmetic: autograd (train), eager or compiled


def _seed_torch(rng: np.random.Generator) -> torch.Generator:
    return torch.Generator().manual_seed(int(rng.integers(2**63)))


def _init_network(net: QNetwork, gen: torch.Generator) -> None:
    """PyTorch's default Linear initialisation, drawn from ``gen`` instead of torch's global generator."""
    for m in net.modules():
        if isinstance(m, nn.Linear):
            bound = 1.0 / math.sqrt(m.in_features)
            with torch.no_grad():
                m.weight.uniform_(-bound, bound, generator=gen)
                m.bias.uniform_(-bound, bound, generator=gen)


def learning_rate_at(cfg: DqnConfig, step: int, total_steps: int) -> float:
    """lambda_RMS at gradient step ``step`` (0-based) of ``total_steps``: constant, or linear from
    ``cfg.learning_rate`` at the first step to 0 after the last."""
    if cfg.lr_schedule == "linear" and total_steps > 0:
        return cfg.learning_rate * max(0.0, 1.0 - step / total_steps)
    return cfg.learning_rate


def td_target(q_network, target_network, b_rew: torch.Tensor, b_next: torch.Tensor, b_done: torch.Tensor,
              cfg: DqnConfig) -> torch.Tensor:
    """y = R + gamma Q(S', A*; theta^-) (1 - done): A* the argmax of theta^- (Alg. 2) or, with ``double_dqn``,
    of theta (Double DQN). ``*_network``: callables from a batch of states to Q-values (the actions on the last
    axis: a batch, or a stack of members' batches)."""
    with torch.no_grad():
        q_next = target_network(b_next)
        if cfg.double_dqn:
            best = q_network(b_next).argmax(dim=-1)
            v_next = q_next.gather(-1, best.unsqueeze(-1)).squeeze(-1)
        else:
            v_next = q_next.max(dim=-1).values
        return b_rew + cfg.gamma * v_next * (1.0 - b_done)


def gradient_step(q_network: QNetwork, target_network: QNetwork, optimizer: torch.optim.Optimizer,
                  memory: ReplayMemory, cfg: DqnConfig, rng: np.random.Generator) -> float:
    """Sample a batch from M; gradient of Eq. 12 (or the Huber loss); the gradient's norm clipped if asked;
    RMSprop update of theta, Eq. 13, at the optimiser's current lambda. Returns the TD loss."""
    b_obs, b_act, b_rew, b_next, b_done = memory.sample(cfg.batch_size, rng)
    target = td_target(q_network, target_network, b_rew, b_next, b_done, cfg)
    q = q_network(b_obs).gather(1, b_act[:, None]).squeeze(1)
    if cfg.loss == "huber":
        loss = torch.nn.functional.huber_loss(q, target, delta=cfg.huber_delta)
    else:
        loss = torch.mean((target - q) ** 2)
    optimizer.zero_grad()
    loss.backward()
    if cfg.max_grad_norm > 0:
        nn.utils.clip_grad_norm_(q_network.parameters(), cfg.max_grad_norm)
    optimizer.step()
    return loss.item()


class FusedStep:
    """:func:`gradient_step` for the vectorised trainer, written out by hand: the same batch, Eq. 12's loss, its
    gradient and torch's RMSprop (alpha 0.99, eps 1e-8) of Eq. 13, with theta held in one flat buffer so that
    the update is four tensor operations where autograd and ``torch.optim.RMSprop`` dispatch about a hundred.
    On this CPU a step of the paper-sized network is bound by that dispatch, not by arithmetic. It is checked
    step by step against :func:`gradient_step` (tests/test_dqn_fused.py); the reference stays the readable one.

    It steps K networks at once (``q_network`` one QNetwork, or a list of K of the same sizes: the members of
    :func:`train_stacked`, one per training seed), each on its own batch from its own memory and generator: the
    layers are stacked K-deep and every product is a batched one (``torch.baddbmm``, ``torch.bmm``), so K models
    cost one dispatch where K steps would cost K. Nothing mixes between members: each member's arithmetic is the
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
                 cfg: DqnConfig, total_steps: int = 0):
        self.single = isinstance(q_network, QNetwork)
        q_networks = [q_network] if self.single else list(q_network)
        target_networks = [target_network] if self.single else list(target_network)
        if not q_networks or len(q_networks) != len(target_networks):
            raise ValueError("FusedStep needs as many target networks as networks, at least one")
        self.members = len(q_networks)
        self.cfg = cfg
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
        self._targets_of: tuple[ReplayMemory, int] | None = None   # (the memory, its .added) at the last update
        # Member k's output rows in the flat (K * actions, H) view of the output layer's weights.
        self._first_row = torch.arange(self.members).unsqueeze(1) * self.layers[-1][0].shape[1]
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
        return forward_q(self.theta, x, self._shapes, self.layer_norm, "none")

    def greedy_q_values(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`q_values` of the networks :meth:`greedy_networks` names (theta_bar's with a weight average).
        Eager always: the scorings' greedy actions are the single network's (:func:`greedy_rows`)."""
        theta = self.theta if self.theta_bar is None else self.theta_bar
        return forward_q(theta, x, self._shapes, self.layer_norm, "none")

    def _q(self, theta: torch.Tensor, x: torch.Tensor, reduce: str, pad_to: int = 0) -> torch.Tensor:
        """:func:`forward_q` of ``theta`` on the step's backend. Compiled, x's rows are padded to ``pad_to`` (a
        few sizes, each a kernel of its own) and the padding's values dropped."""
        if _compiled(forward_q) is None:
            return forward_q(theta, x, self._shapes, self.layer_norm, reduce)
        rows = x.shape[1]
        if pad_to > rows:
            x = torch.cat((x, x[:, :1].expand(-1, pad_to - rows, -1)), dim=1)
        return _on_backend(forward_q, theta, x, self._shapes, self.layer_norm, reduce)[:, :rows]

    def greedy_actions(self, x: torch.Tensor) -> np.ndarray:
        """argmax_A Q(x, A; theta) of every member, x (K, batch, inputs): the behaviour policy's greedy actions,
        on the step's backend (:func:`step_backend`)."""
        return self._q(self.theta, x, "argmax").numpy()

    def greedy_networks(self, q_networks: Sequence[QNetwork]) -> list[QNetwork]:
        """The networks whose greedy policies are scored and kept: theta_bar's with a weight average, else
        ``q_networks`` (theta's)."""
        return self.averaged or list(q_networks)

    def sync_target(self) -> None:
        self.theta_minus.copy_(self.theta)
        self._targets_of = None

    CHUNK = 4096    # rows of S' per product when the cached target values are recomputed

    def _target_values(self, memory: ReplayMemory, flat: np.ndarray, b_next: torch.Tensor) -> torch.Tensor:
        """Q(S', .; theta^-) of the batches' rows (rows ``flat`` (B, K * n) of ``memory``, S' = ``b_next``
        (B, K, n, inputs)) where Double DQN needs all of them, else max_a Q(S', a; theta^-): from the cache,
        brought up to date first. (B, K, n[, actions])."""
        k, n = b_next.shape[1:3]

        reduce = "none" if self.cfg.double_dqn else "max"
        if not self.cache_targets:
            return torch.stack([self._q(self.theta_minus, b, reduce) for b in b_next])
        n_actions = self.layers[-1][0].shape[1]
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

    def __call__(self, memory: ReplayMemory, rng: np.random.Generator | Sequence[np.random.Generator]):
        """One gradient step of every member: :meth:`take_steps` of one."""
        return self.take_steps(memory, rng, 1)[0]

    def take_steps(self, memory: ReplayMemory, rng: np.random.Generator | Sequence[np.random.Generator],
                   count: int) -> list:
        """``count`` gradient steps of every member, one after the other: each on a batch of ``cfg.batch_size``
        from ``memory`` (one member's, or the members' stacked memory) drawn with ``rng`` (one generator, or one
        per member). Returns each step's TD loss (a list of one per member for several). The arithmetic is
        :func:`descend`'s, compiled where :func:`step_backend` says so.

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

    def _steps(self, memory: ReplayMemory, rng, count: int) -> list:
        cfg = self.cfg
        rngs = [rng] if self.single else rng
        flat = np.stack([memory.sample_rows(cfg.batch_size, rngs) for _ in range(count)])
        b_obs, b_act, b_rew, b_next, b_done = memory.take(flat)
        lrs = tuple(learning_rate_at(cfg, self.steps + s, self.total_steps) for s in range(count))
        with torch.no_grad():
            v_next = self._target_values(memory, flat, b_next)
            losses = _on_backend(descend_steps, self.theta, self.square_avg, self.grad, self.theta_bar, b_obs,
                                 b_act, b_rew, b_next, b_done, v_next, self._first_row, lrs, self._shapes,
                                 self._constants)
        self.steps += count
        if cfg.target_every_steps and self.steps % cfg.target_every_steps == 0:
            self.sync_target()
        out = losses.tolist()
        return [step[0] for step in out] if self.single else out


def descend(theta: torch.Tensor, square_avg: torch.Tensor, grad: torch.Tensor, theta_bar: torch.Tensor | None,
            b_obs: torch.Tensor, b_act: torch.Tensor, b_rew: torch.Tensor, b_next: torch.Tensor,
            b_done: torch.Tensor, v_next: torch.Tensor, first_row: torch.Tensor, lr: float | torch.Tensor,
            shapes: tuple, constants: tuple) -> torch.Tensor:
    """:class:`FusedStep`'s gradient step on its flat buffers, in place: theta (the K members' layers, as
    :meth:`FusedStep._views` lays them out), RMSprop's ``square_avg``, ``grad`` (left holding the step's
    gradient) and the weight average ``theta_bar`` (None: none). The batch is (K, n, ...); ``v_next`` is
    max_a Q(S', a; theta^-) (all of Q(S', .; theta^-) with Double DQN); ``first_row`` member k's first row in the
    flat output layer; ``lr`` lambda (a 0-d tensor where compiled: :func:`_on_backend`). Returns each member's
    TD loss, (K,). A function of tensors and constants only, so that ``torch.compile`` can fuse it
    (:func:`step_backend`).

    Only the action taken has a loss, so the output layer is worked in that row alone: Q(S, A) is the dot
    product of the last hidden layer with row A of the output weights, its gradient is added into row A only,
    and the gradient that flows back is row A times the error: a third of the products of the dense form
    (which computes all 121 Q-values and multiplies mostly zeros back). With Double DQN, theta's hidden layers
    run over S and S' in one product each."""
    loss_kind, huber_delta, gamma, double_dqn, layer_norm, max_grad_norm, weight_average = constants
    k, n = b_act.shape
    layers = FusedStep._views(theta, k, shapes)
    inputs: list[torch.Tensor] = []
    norms: list[tuple[torch.Tensor, ...]] = []
    hidden = _hidden(layers, torch.cat((b_obs, b_next), dim=1) if double_dqn else b_obs, layer_norm, inputs, norms)
    w_out, b_out = layers[-1]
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
                  lrs: tuple[float, ...] | torch.Tensor, shapes: tuple, constants: tuple) -> torch.Tensor:
    """:func:`descend` once per batch of (B, K, n, ...), in order, batch b at lambda ``lrs[b]`` (a tensor (B,)
    where compiled): each member's TD losses, (B, K)."""
    return torch.stack([descend(theta, square_avg, grad, theta_bar, b_obs[b], b_act[b], b_rew[b], b_next[b],
                                b_done[b], v_next[b], first_row, lrs[b], shapes, constants)
                        for b in range(b_act.shape[0])])


# FusedStep's arithmetic, compiled or not. GSRC_MAV_STEP picks it: "compiled" (torch.compile's C++ kernels fuse
# the step's elementwise work and its layer norms around the batched products, and a TTI's steps run as one call:
# examples/stacked_step.py, docs/deeppro.md), "eager" (torch's operators one by one), or "auto" (the
# default: compiled where torch.compile works here, else eager after one warning). The two round differently, so
# a seed's training is reproducible within one backend; the checkpoint records which.
STEP_BACKENDS = ("auto", "compiled", "eager")
_compiled_fns: dict[Callable, Callable] = {}
_compile_failed: str | None = None      # why "auto" fell back to eager in this process
_backend_used: str | None = None        # the backend of the last step taken in this process


def requested_step_backend() -> str:
    """GSRC_MAV_STEP's value (auto when unset); anything else is a one-line error."""
    mode = os.environ.get("GSRC_MAV_STEP", "auto") or "auto"
    if mode not in STEP_BACKENDS:
        raise ScenarioError("GSRC_MAV_STEP", f"{mode!r} is not one of {', '.join(STEP_BACKENDS)}")
    return mode


def step_backend() -> str | None:
    """The backend FusedStep's last gradient step in this process ran on (compiled or eager; None before one)."""
    return _backend_used


def _compiled(fn: Callable) -> Callable | None:
    """``fn`` compiled (once per process), or None where the backend is eager (asked, or "auto" after a failed
    compilation)."""
    mode = requested_step_backend()
    if mode == "eager" or (mode == "auto" and _compile_failed):
        return None
    if fn not in _compiled_fns:
        import torch._dynamo.config as dynamo_config
        import torch._inductor.config as inductor_config

        # Every shape a process trains gets its own kernels; a silent fall back to eager past dynamo's limit
        # would change the rounding unannounced, so the limit is raised and hitting it is an error.
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        dynamo_config.fail_on_recompile_limit_hit = True
        inductor_config.compile_threads = 1     # no compile pool inside reproduce's worker processes
        _compiled_fns[fn] = torch.compile(fn, dynamic=False)
    return _compiled_fns[fn]


def _on_backend(fn: Callable, *args):
    """``fn(*args)`` on the backend :func:`requested_step_backend` asks for. The compiled function gets each float
    argument as a 0-d tensor and each tuple of floats (descend_steps' lambdas) as a 1-d one: a float would be a
    constant of the kernel, one kernel per value."""
    global _compile_failed, _backend_used
    c = _compiled(fn)
    if c is not None:
        try:
            out = c(*(torch.tensor(a, dtype=torch.float32) if _floats(a) else a for a in args))
            _backend_used = "compiled"
            return out
        except Exception as e:     # no C++ compiler, an unsupported platform: the graph fails before it runs
            if requested_step_backend() == "compiled":
                raise
            _compile_failed = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            import warnings

            warnings.warn(f"torch.compile failed ({_compile_failed}); FusedStep runs eager (GSRC_MAV_STEP=eager "
                          "silences this)", RuntimeWarning, stacklevel=2)
    _backend_used = "eager"
    return fn(*args)


def _floats(a) -> bool:
    return type(a) is float or (type(a) is tuple and bool(a) and all(type(x) is float for x in a))


def forward_q(theta: torch.Tensor, x: torch.Tensor, shapes: tuple, layer_norm: bool, reduce: str) -> torch.Tensor:
    """Q(x) of the K members whose layers flat buffer ``theta`` holds (:meth:`FusedStep._views`), x (K, rows,
    inputs): all Q-values (``reduce`` "none"), their max ("max") or argmax ("argmax") over the actions."""
    layers = FusedStep._views(theta, x.shape[0], shapes)
    w, b = layers[-1]
    q = torch.baddbmm(b.unsqueeze(1), _hidden(layers, x, layer_norm), w.transpose(1, 2))
    if reduce == "max":
        return q.max(dim=2).values
    return q.argmax(dim=2) if reduce == "argmax" else q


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


# ---- model selection: the greedy policy scored on validation draws, the best kept ----------------------------

def validation_seed(train_seed: int) -> int:
    """The master seed of a training's validation draws: VALIDATION_SEED_BASE + seed, never an evaluation seed."""
    from .config import VALIDATION_SEED_BASE

    return VALIDATION_SEED_BASE + int(train_seed)


class GreedyScorer:
    """Mean MSE (Eq. 9) of a Q-network's greedy policy over fixed draw streams on the array engine: one batched
    forward pass per TTI for all runs."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec | str, streams: np.ndarray, obs_spec: ObservationSpec):
        from ..model.trajectories import build_trajectory

        self.sc = sc
        self.scheme = sc.scheme(scheme) if isinstance(scheme, str) else scheme
        self.streams = streams
        self.target, self.actions, self.obs_spec = build_trajectory(sc), action_table(sc), obs_spec

    def __call__(self, q_network: QNetwork) -> float:
        from ..sim.array import run_array

        generator = DqnGenerator(q_network, self.obs_spec, self.actions, self.target)
        try:
            return float(np.mean(run_array(self.sc, self.scheme, self.streams, generator, self.target).mse))
        finally:
            q_network.train()


def score_members(selectors: Sequence[Selector], episodes_done: int, q_networks: Sequence[QNetwork],
                  step: FusedStep) -> None:
    """:meth:`Selector.after` of every member of :func:`train_stacked` at once: their validation runs in one batch
    of the array engine, the members' greedy policies in one stacked forward pass per TTI. Each member's score is
    the one its own scoring gives (the same runs, and each action the one its network picks: :func:`greedy_rows`)."""
    if not selectors[0].due(episodes_done):
        return
    from ..sim.array import run_array

    t0 = time.perf_counter()
    scorer = selectors[0].scorer
    runs = len(scorer.streams)
    q_networks = step.greedy_networks(q_networks)
    generator = StackedGreedy(step, q_networks, scorer.obs_spec, scorer.actions, scorer.target, runs)
    mse = run_array(scorer.sc, scorer.scheme, np.concatenate([s.scorer.streams for s in selectors]), generator,
                    scorer.target).mse
    seconds = (time.perf_counter() - t0) / len(selectors)
    for k, (selector, q_network) in enumerate(zip(selectors, q_networks)):
        selector.record(episodes_done, float(np.mean(mse[k * runs:(k + 1) * runs])), q_network, seconds)


class Selector:
    """``cfg.select_every`` scorings evenly over ``cfg.episodes`` (the last at the end) on ``cfg.select_runs``
    validation runs; :meth:`finish` loads the best-scored weights into the network (ties: the later)."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int, obs_spec: ObservationSpec):
        from ..model.draws import stream_keys

        n = cfg.select_every
        self.marks = sorted({max(1, math.ceil(j * cfg.episodes / n)) for j in range(1, n + 1)}) if n else []
        self.scorer = (GreedyScorer(sc, scheme, stream_keys(validation_seed(seed), cfg.select_runs), obs_spec)
                       if n else None)
        self.scores: list[tuple[int, float]] = []
        self.best: tuple[float, int, dict] | None = None
        self.seconds = 0.0

    def due(self, episodes_done: int) -> bool:
        """Whether ``episodes_done`` passed the next mark (the vectorised trainer ends rounds of num_envs)."""
        return bool(self.marks) and episodes_done >= self.marks[0]

    def after(self, episodes_done: int, q_network: QNetwork) -> None:
        """Score if :meth:`due`."""
        if self.due(episodes_done):
            t0 = time.perf_counter()
            mse = self.scorer(q_network)
            self.record(episodes_done, mse, q_network, time.perf_counter() - t0)

    def record(self, episodes_done: int, mse: float, q_network: QNetwork, seconds: float) -> None:
        """The scoring ``mse`` of ``q_network`` after ``episodes_done`` episodes (``seconds`` its cost)."""
        while self.marks and self.marks[0] <= episodes_done:
            self.marks.pop(0)
        self.seconds += seconds
        self.scores.append((episodes_done, mse))
        if self.best is None or mse <= self.best[0]:
            self.best = (mse, episodes_done, {k: v.clone() for k, v in q_network.state_dict().items()})

    def finish(self, result: TrainResult) -> TrainResult:
        if self.best is None:
            return result
        if self.scores[-1][0] != len(result.history):   # stopped early: score the last network too
            self.marks = [len(result.history)]
            self.after(len(result.history), result.q_network)
        _, episode, weights = self.best
        result.last_weights = {k: v.clone() for k, v in result.q_network.state_dict().items()}
        result.q_network.load_state_dict(weights)   # in place: FusedStep's flat buffer keeps its views
        result.selection, result.selected_episode, result.select_seconds = self.scores, episode, self.seconds
        return result


def _networks(obs_dim: int, n_actions: int, cfg: DqnConfig, rng: np.random.Generator):
    """Initialisation of theta and theta^- = theta."""
    q_network = QNetwork(obs_dim, n_actions, cfg.hidden, cfg.layer_norm)
    _init_network(q_network, _seed_torch(rng))
    target_network = QNetwork(obs_dim, n_actions, cfg.hidden, cfg.layer_norm)
    target_network.load_state_dict(q_network.state_dict())
    return q_network, target_network


def gradient_steps_of(cfg: DqnConfig, ttis: int, n_envs: int) -> int:
    """Gradient steps a training of ``ttis`` steps of ``n_envs`` episodes takes (the LR schedule's length): at
    every ``train_frequency``-th step once more than ``learning_starts`` transitions are stored."""
    tti = np.arange(1, ttis + 1)
    return int(np.count_nonzero((tti * n_envs > cfg.learning_starts) & (tti % cfg.train_frequency == 0))
               * cfg.gradient_steps)


def train(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int,
          on_episode: Callable[[EpisodeLog], None] | None = None,
          stop: Callable[[EpisodeLog, QNetwork], bool] | None = None) -> TrainResult:
    """Alg. 2 on the scenario's link and queue of ``scheme``; ``stop(log, q_network)`` may end training early
    (benchmarks). With ``cfg.num_envs > 1`` (or a weight average, which FusedStep keeps) this is
    :func:`train_vectorised`."""
    if cfg.num_envs > 1 or cfg.weight_average:
        return train_vectorised(sc, scheme, cfg, seed, on_episode, stop)
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    env = WaypointEnv(sc, scheme, cfg.observation, cfg.trajectories)
    n_actions = env.action_space.n
    obs_dim = env.obs_spec.dim

    # Initialisation of replay memory M, theta and theta^-.
    q_network, target_network = _networks(obs_dim, n_actions, cfg, rng)
    optimizer = torch.optim.RMSprop(q_network.parameters(), lr=cfg.learning_rate)
    memory = ReplayMemory(cfg.memory_size, obs_dim)
    decay_steps = int(cfg.exploration_fraction * cfg.episodes * env.sc.timing.n_tti)
    total_steps = gradient_steps_of(cfg, cfg.episodes * env.sc.timing.n_tti, 1)
    selector = Selector(env.sc, scheme, cfg, seed, env.obs_spec)
    updates = 0         # gradient steps taken

    history: list[EpisodeLog] = []
    step = 0
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    for episode in range(1, cfg.episodes + 1):
        losses = []
        done = False
        epsilon = cfg.epsilon_start
        while not done:
            # epsilon-greedy action selection.
            epsilon = linear_schedule(cfg.epsilon_start, cfg.epsilon_end, decay_steps, step)
            if rng.random() < epsilon:
                action = int(rng.integers(n_actions))
            else:
                with torch.no_grad():
                    action = int(q_network(torch.from_numpy(obs)).argmax())
            # The BS observes S_{i+1} and R_i (the channel stays hidden inside the env); store the transition.
            next_obs, reward, done, _, info = env.step(action)
            memory.add(obs, action, reward * cfg.reward_scale, next_obs, done)
            obs = next_obs
            step += 1

            if step > cfg.learning_starts and step % cfg.train_frequency == 0:
                for _ in range(cfg.gradient_steps):
                    optimizer.param_groups[0]["lr"] = learning_rate_at(cfg, updates, total_steps)
                    losses.append(gradient_step(q_network, target_network, optimizer, memory, cfg, rng))
                    updates += 1
                    if cfg.target_every_steps and updates % cfg.target_every_steps == 0:
                        target_network.load_state_dict(q_network.state_dict())

        # Bookkeeping, then theta^- = theta every N^theta episodes.
        log = EpisodeLog(episode, float(info["mse"]), float(epsilon), float(np.mean(losses)) if losses else math.nan)
        history.append(log)
        if not cfg.target_every_steps and episode % cfg.target_every == 0:
            target_network.load_state_dict(q_network.state_dict())
        if on_episode is not None:
            on_episode(log)
        selector.after(episode, q_network)
        if stop is not None and stop(log, q_network):
            break
        obs, _ = env.reset()
    return selector.finish(TrainResult(q_network, cfg, env.obs_spec, history, time.perf_counter() - t0, step))


def train_vectorised(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seed: int,
                     on_episode: Callable[[EpisodeLog], None] | None = None,
                     stop: Callable[[EpisodeLog, QNetwork], bool] | None = None,
                     engine: str = "auto") -> TrainResult:
    """Alg. 2 over ``cfg.num_envs`` episodes played side by side (:class:`~gsrc_mav.rl.vector_env.WaypointVectorEnv`).

    The algorithm is :func:`train`'s: the same replay memory, target network, epsilon-greedy schedule (over
    transitions), RMSprop and gamma. What changes is the bookkeeping of time: each TTI of the batch stores
    ``num_envs`` transitions, picks their actions with one forward pass, and takes ``cfg.gradient_steps`` gradient
    steps every ``cfg.train_frequency`` TTIs. ``cfg.episodes`` counts episodes over all envs, rounded up to whole
    rounds of ``num_envs``; theta^- = theta when the count passes a multiple of N^theta; ``on_episode`` sees every
    episode's log and ``stop`` the last of each round. It is :func:`train_stacked` of one seed.
    """
    member_log = None if on_episode is None else (lambda _k, log: on_episode(log))
    member_stop = None if stop is None else (lambda logs, nets: stop(logs[0], nets[0]))
    return train_stacked(sc, scheme, cfg, (seed,), member_log, member_stop, engine)[0]


def train_stacked(sc: Scenario, scheme: SchemeSpec | str, cfg: DqnConfig, seeds: Sequence[int],
                  on_episode: Callable[[int, EpisodeLog], None] | None = None,
                  stop: Callable[[list[EpisodeLog], list[QNetwork]], bool] | None = None,
                  engine: str = "auto") -> list[TrainResult]:
    """:func:`train_vectorised` of every seed in ``seeds`` in one program: K trainings whose gradient steps are
    taken together (:class:`FusedStep` over K members), each with its own generator, environments, memory,
    networks and model selection, drawing what a lone training of its seed draws, in the same order. Returns one
    :class:`TrainResult` per seed, in order; each one's ``seconds`` is the program's time over K.
    ``on_episode(k, log)`` sees member k's episodes; ``stop(last logs, networks)`` may end all of them."""
    from .vector_env import WaypointVectorEnv

    torch.set_num_threads(1)
    if not seeds:
        raise ValueError("train_stacked needs at least one seed")
    rngs = [np.random.default_rng(seed) for seed in seeds]
    envs = [WaypointVectorEnv(cfg.num_envs, sc, scheme, cfg.observation, cfg.trajectories, engine=engine)
            for _ in seeds]
    n_envs, n_actions, obs_dim, n_tti = envs[0].num_envs, len(envs[0].actions), envs[0].obs_spec.dim, envs[0].n_tti
    rounds = -(-cfg.episodes // n_envs)
    members = range(len(seeds))

    # Initialisation of replay memory M, theta and theta^- of every member.
    networks = [_networks(obs_dim, n_actions, cfg, rng) for rng in rngs]
    q_networks = [q for q, _ in networks]
    total_steps = gradient_steps_of(cfg, rounds * n_tti, n_envs)
    step_theta = FusedStep(q_networks, [t for _, t in networks], cfg, total_steps)   # fewer dispatches, one for all
    memory = StackedMemory(len(seeds), cfg.memory_size, obs_dim)
    decay_steps = int(cfg.exploration_fraction * cfg.episodes * n_tti)
    selectors = [Selector(sc, scheme, cfg, seed, envs[0].obs_spec) for seed in seeds]

    histories: list[list[EpisodeLog]] = [[] for _ in seeds]
    step = 0            # transitions stored, per member
    tti = 0             # vector steps taken (all envs at once)
    t0 = time.perf_counter()
    obs = [env.reset(seed=int(rng.integers(2**31)))[0] for env, rng in zip(envs, rngs)]
    for _ in range(rounds):
        losses: list[list[float]] = [[] for _ in seeds]
        done = False
        epsilon = cfg.epsilon_start
        while not done:
            # epsilon-greedy action selection, one stacked forward pass for every member's batch.
            epsilon = linear_schedule(cfg.epsilon_start, cfg.epsilon_end, decay_steps, step)
            draws = [(rng.random(n_envs) < epsilon, rng.integers(n_actions, size=n_envs)) for rng in rngs]
            greedy = None
            if not all(explore.all() for explore, _ in draws):
                with torch.no_grad():
                    greedy = step_theta.greedy_actions(torch.from_numpy(np.stack(obs)))
            stepped = []
            for k in members:
                explore, actions = draws[k]
                if greedy is not None:
                    actions = np.where(explore, actions, greedy[k])
                # The BS observes S_{i+1} and R_i of every episode.
                stepped.append((actions, *envs[k].step(actions)))
            actions, next_obs, rewards, terminated, truncated, info = zip(*stepped)
            memory.add_batch(np.stack(obs), np.stack(actions),
                             (np.stack(rewards) * cfg.reward_scale).astype(np.float32), np.stack(next_obs),
                             np.stack(terminated).astype(np.float32))
            step += n_envs
            tti += 1
            done = bool(terminated[0].all() or truncated[0].all())  # one episode length: every batch ends together

            if step > cfg.learning_starts and tti % cfg.train_frequency == 0:
                for step_losses in step_theta.take_steps(memory, rngs, cfg.gradient_steps):
                    for k, loss in zip(members, step_losses):
                        losses[k].append(loss)
            obs = list(next_obs)

        # Bookkeeping; theta^- = theta every N^theta episodes; the autoreset step (NEXT_STEP) starts the next round.
        before = len(histories[0])
        last = []
        for k in members:
            loss = float(np.mean(losses[k])) if losses[k] else math.nan
            logs = [EpisodeLog(before + j + 1, float(m), float(epsilon), loss) for j, m in enumerate(info[k]["mse"])]
            histories[k] += logs
            last.append(logs[-1])
            if on_episode is not None:
                for log in logs:
                    on_episode(k, log)
        if not cfg.target_every_steps and len(histories[0]) // cfg.target_every > before // cfg.target_every:
            step_theta.sync_target()
        score_members(selectors, len(histories[0]), q_networks, step_theta)
        if stop is not None and stop(last, q_networks):
            break
        obs = [env.step(np.zeros(n_envs, np.int64))[0] for env in envs]
    if cfg.weight_average:      # the greedy policy is theta_bar's: the networks end on it
        step_theta.theta.copy_(step_theta.theta_bar)
    seconds = (time.perf_counter() - t0) / len(seeds)
    backend = step_backend() or requested_step_backend()
    return [selectors[k].finish(TrainResult(q_networks[k], cfg, envs[k].obs_spec, histories[k], seconds, step,
                                            step_backend=backend))
            for k in members]


# ---- the greedy generator ----------------------------------------------------------------------------------

class DqnGenerator:
    """A_i = argmax_A Q(S_i, A; theta): the trained policy as a :class:`~gsrc_mav.model.generators.CommandGenerator`."""

    def __init__(self, q_network: QNetwork, obs_spec: ObservationSpec, actions: np.ndarray,
                 target: TargetTrajectory):
        self.q_network = q_network.eval()
        self.obs_spec = obs_spec
        self.actions = actions
        self.target = target

    def reset(self) -> None:
        pass

    def action(self, i: int, t_gen: float, p_prev: np.ndarray) -> int:
        return single_action(self.q_network, self.obs_spec.encode(p_prev, t_gen, self.target.g(i)))

    def command(self, i, t_gen, p_prev):
        return self.actions[self.action(i, t_gen, p_prev)]

    def commands(self, i, t_gen, p_prev, targets=None):
        """m_i of every run (the array engine): one batched forward pass, every row equal to :meth:`command`
        (:func:`greedy_rows`)."""
        g_next = self.target.g(i) if targets is None else targets[:, i]
        obs = self.obs_spec.encode_batch(p_prev, t_gen, g_next)
        with torch.no_grad():
            q = self.q_network(torch.from_numpy(obs))
        return self.actions[greedy_rows(q.numpy(), obs, lambda r: self.q_network)]


def single_action(q_network: QNetwork, obs: np.ndarray) -> int:
    """argmax_A Q(obs, A) by one unbatched forward pass (:meth:`DqnGenerator.action`'s arithmetic)."""
    with torch.no_grad():
        return int(q_network(torch.from_numpy(np.ascontiguousarray(obs))).argmax())


def greedy_rows(q: np.ndarray, obs: np.ndarray, network_of: Callable[[int], QNetwork]) -> np.ndarray:
    """The argmax of each row of batched Q-values ``q`` (overwritten). A batched matrix product rounds differently
    from the single one :meth:`DqnGenerator.action` runs, so a row whose two best Q-values lie within that rounding
    is decided by that single pass of ``network_of(row)`` on ``obs[row]``: every row is what ``action`` picks."""
    best = q.argmax(axis=1)
    if q.shape[1] > 1:
        rows = np.arange(len(q))
        tol = 1e-5 * (np.abs(q).max(axis=1) + 1.0)     # measured: the two products differ by < 6e-7 of it
        top = q[rows, best]
        q[rows, best] = -np.inf
        for r in np.flatnonzero(top - q.max(axis=1) <= tol).tolist():
            best[r] = single_action(network_of(r), obs[r])
    return best


class StackedGreedy:
    """The greedy policies of the K members of a :class:`FusedStep` (:meth:`FusedStep.greedy_networks`'s) as one
    generator over K blocks of ``runs`` runs (member k's the k-th), with one stacked forward pass per TTI."""

    def __init__(self, step: FusedStep, q_networks: Sequence[QNetwork], obs_spec: ObservationSpec,
                 actions: np.ndarray, target: TargetTrajectory, runs: int):
        self.step, self.q_networks, self.runs = step, q_networks, runs
        self.obs_spec, self.actions, self.target = obs_spec, actions, target

    def reset(self) -> None:
        pass

    def commands(self, i, t_gen, p_prev, targets=None):
        g_next = self.target.g(i) if targets is None else targets[:, i]
        obs = self.obs_spec.encode_batch(p_prev, t_gen, g_next)
        k = len(self.q_networks)
        with torch.no_grad():
            q = self.step.greedy_q_values(torch.from_numpy(obs).view(k, self.runs, -1)).reshape(k * self.runs, -1)
        return self.actions[greedy_rows(q.numpy(), obs, lambda r: self.q_networks[r // self.runs])]


# ---- checkpoints: weights-only state dict + a JSON of everything needed to trust it ----------------------

class CheckpointError(ScenarioError):
    """A checkpoint that cannot be used here; the CLI reports it on one line (exit 2)."""

    def __init__(self, message: str):
        super().__init__("checkpoint", message)


def policy_digest(sc: Scenario, cfg_or_observation: DqnConfig | str) -> str:
    """sc.digest() of what a policy depends on: not the table of other schemes (the policy's own scheme is checked
    on its own, :func:`load_checkpoint`), and not the trajectory for a relative-state policy trained on random ones
    (it serves any)."""
    cfg = cfg_or_observation
    trajectory_free = isinstance(cfg, DqnConfig) and cfg.trajectories == "random"
    sc = dataclasses.replace(sc, schemes=dict(BUILTIN_SCHEMES))
    return (dataclasses.replace(sc, trajectory=Trajectory()) if trajectory_free else sc).digest()


def json_path(weights: str | Path) -> Path:
    p = Path(weights)
    return p.with_suffix(".json") if p.suffix == ".pt" else p.with_name(p.name + ".json")


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def scenario_differences(a: dict[str, Any], b: dict[str, Any], limit: int = 3) -> str:
    fa, fb = _flatten(a), _flatten(b)
    keys = [k for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k) and not k.startswith(("name", "emulation"))]
    shown = ", ".join(f"{k}: {fa.get(k)!r} -> {fb.get(k)!r}" for k in keys[:limit])
    return shown + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def save_checkpoint(path: str | Path, result: TrainResult, sc: Scenario, scheme_name: str, seed: int,
                    command: str = "") -> tuple[Path, Path]:
    """Write ``path`` (weights-only state dict) and its JSON (hyper-parameters, scenario digest, provenance)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Each tensor on its own storage: the vectorised trainer's parameters are views of one flat buffer.
    torch.save({k: v.clone() for k, v in result.q_network.state_dict().items()}, path)
    tail = result.history[-min(20, len(result.history)):]
    meta = {
        "format": FORMAT,
        "scheme": scheme_name,
        "scheme_spec": dataclasses.asdict(sc.scheme(scheme_name)),
        "seed": seed,
        "preset": preset_of(result.config),
        "hyperparameters": result.config.to_dict(),
        "observation": result.obs_spec.to_dict(),
        "actions": {"vx": list(sc.actions.vx), "vy": list(sc.actions.vy), "vz": list(sc.actions.vz)},
        "n_actions": int(len(action_table(sc))),
        "scenario_digest": policy_digest(sc, result.config),
        "scenario": sc.to_dict(),
        "command": command,
        "training_seconds": round(result.seconds, 2),
        "training_steps": result.steps,
        "step_backend": result.step_backend,
        "final_training_mse": float(np.mean([h.mse for h in tail])) if tail else math.nan,
        "history_mse": [round(h.mse, 4) for h in result.history],
    }
    if result.config.select_every:
        meta["selection"] = {"validation_seed": validation_seed(seed), "runs": result.config.select_runs,
                             "selected_episode": result.selected_episode,
                             "scores": [[e, round(m, 4)] for e, m in result.selection]}
    jpath = json_path(path)
    jpath.write_text(json.dumps(meta, indent=1) + "\n")
    return path, jpath


@dataclass
class LoadedPolicy:
    q_network: QNetwork
    obs_spec: ObservationSpec
    meta: dict[str, Any]


def load_checkpoint(path: str | Path, sc: Scenario, allow_scenario_mismatch: bool = False,
                    scheme: SchemeSpec | None = None) -> LoadedPolicy:
    """Load weights + JSON; any mismatch with ``sc`` (action space always; scenario digest and, given, the link and
    queue of ``scheme`` unless allowed) or any damage raises :class:`CheckpointError` with one clear line."""
    path = Path(path)
    jpath = json_path(path)
    if not path.is_file():
        raise CheckpointError(f"no such file: {path}")
    try:
        meta = json.loads(jpath.read_text())
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError
        cfg = DqnConfig.from_dict(meta["hyperparameters"])
        obs_spec = ObservationSpec.from_dict(meta["observation"])
        actions = meta["actions"]
    except FileNotFoundError:
        raise CheckpointError(f"{jpath} is missing: a checkpoint is the weights file plus its JSON") from None
    except (ValueError, KeyError, TypeError, ScenarioError, OSError):
        raise CheckpointError(f"{jpath} is not a {FORMAT} checkpoint description (damaged or another format)") \
            from None
    here = {"vx": list(sc.actions.vx), "vy": list(sc.actions.vy), "vz": list(sc.actions.vz)}
    if [list(map(float, actions[k])) for k in ("vx", "vy", "vz")] != [here[k] for k in ("vx", "vy", "vz")]:
        n_ckpt = math.prod(len(actions[k]) for k in ("vx", "vy", "vz"))
        raise CheckpointError(f"{path} was trained on a different action space ({n_ckpt} actions, V^X = "
                              f"{actions['vx']}) than this scenario's ({len(action_table(sc))} actions, V^X = "
                              f"{here['vx']}); retrain with gsrc-mav train")
    digest = policy_digest(sc, cfg)
    if meta.get("scenario_digest") != digest and not allow_scenario_mismatch:
        diff = scenario_differences(meta.get("scenario", {}), sc.to_dict())
        raise CheckpointError(f"{path} was trained on another scenario (digest {meta.get('scenario_digest')} != "
                              f"{digest}; {diff or 'differs'}): train one for it with gsrc-mav train and pass "
                              f"--checkpoint FILE, or pass --allow-scenario-mismatch to use it anyway")
    trained_on = meta.get("scheme_spec")
    if scheme is not None and trained_on != dataclasses.asdict(scheme) and not allow_scenario_mismatch:
        raise CheckpointError(f"{path} was trained for {trained_on} but runs on {dataclasses.asdict(scheme)}: train "
                              f"one for it, or pass --allow-scenario-mismatch to use it anyway")
    net = QNetwork(obs_spec.dim, len(action_table(sc)), cfg.hidden, cfg.layer_norm)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        net.load_state_dict(state)
    except Exception as e:  # torch raises many types for a damaged file; all mean the same to the user
        raise CheckpointError(f"{path} holds no usable weights for a {obs_spec.dim}-input network of hidden sizes "
                              f"{list(cfg.hidden)} ({type(e).__name__})") from None
    return LoadedPolicy(net, obs_spec, meta)


def scheme_name_of(sc: Scenario, scheme: SchemeSpec) -> str | None:
    """The paper's name of a dqn scheme (deeppro or gsrc), for the shipped checkpoints."""
    for name, s in PAPER_SCHEMES.items():
        if s == scheme:
            return name
    return None


def shipped_checkpoint(sc: Scenario, scheme: SchemeSpec, allow_scenario_mismatch: bool = False) -> Path:
    """The shipped policy for ``scheme`` on ``sc``: ``{scheme}-{trajectory.kind}.pt`` (trained on this very
    trajectory, on the state its JSON records: the paper's for ``paper``, the relative one for ``paper-fit``) where it
    matches ``sc``, else ``{scheme}-relative.pt`` (relative state, trained on random trajectories, so it serves any
    trajectory of an otherwise identical scenario). A built-in scenario other than
    ``paper`` ships its own under its name first (``paper-fit-gsrc-line.pt``). The first mismatch is raised."""
    name = scheme_name_of(sc, scheme)
    what = name or f"{scheme.generator} x {scheme.link} x {scheme.queue}"
    prefixes = ([f"{sc.name}-"] if sc.name != "paper" else []) + [""]
    candidates = [CHECKPOINT_DIR / f"{pre}{name}-{k}.pt" for pre in prefixes
                  for k in (sc.trajectory.kind, "relative")] if name else []
    first_error: CheckpointError | None = None
    for path in candidates:
        if path.is_file():
            try:
                load_checkpoint(path, sc, allow_scenario_mismatch, scheme)
                return path
            except CheckpointError as e:
                first_error = first_error or e
    if first_error is not None:
        raise first_error
    shipped = sorted(p.stem for p in CHECKPOINT_DIR.glob("*.pt"))
    raise CheckpointError(f"no shipped checkpoint for {what} on trajectory {sc.trajectory.kind!r} (shipped: "
                          f"{', '.join(shipped)}); train one with gsrc-mav train and pass --checkpoint FILE")


def factory(sc: Scenario, target: TargetTrajectory, scheme: SchemeSpec | None = None, checkpoint: str | None = None,
            allow_scenario_mismatch: bool = False, **_: Any) -> DqnGenerator:
    """``make_generator("dqn", sc, target, scheme=..., checkpoint=...)``: the greedy policy of a checkpoint."""
    torch.set_num_threads(1)
    if checkpoint is None:
        if scheme is None:
            raise CheckpointError("a dqn generator needs a scheme or a checkpoint")
        checkpoint = str(shipped_checkpoint(sc, scheme, allow_scenario_mismatch))
    policy = load_checkpoint(checkpoint, sc, allow_scenario_mismatch, scheme)
    return DqnGenerator(policy.q_network, policy.obs_spec, action_table(sc), target)


def generator_from_result(result: TrainResult, sc: Scenario, target: TargetTrajectory) -> DqnGenerator:
    return DqnGenerator(result.q_network, result.obs_spec, action_table(sc), target)

