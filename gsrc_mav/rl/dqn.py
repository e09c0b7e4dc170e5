"""DeepPro's C&C generator: the DQN of Alg. 2, in one module to read beside the paper (CleanRL's layout).

The hyper-parameters are :class:`~gsrc_mav.rl.config.DqnConfig`, in ``config.py`` beside this module so that
``gsrc-mav train --help`` lists them without importing torch (the paper gives epsilon_start = 1, gamma = 0.1 and
RMSprop's lambda = 1e-4; every other size is ours and says so). Here, top to bottom: the Q-network, the epsilon
schedule, the replay memory, the TD target and gradient step of Eqs. 12-13, and the training loop of Alg. 2 (the
``reference`` trainer). Randomness comes from one ``numpy.random.Generator`` built from the seed; torch's
initialisation draws from a torch generator seeded from it, so the same seed trains the same weights.

Beside it: ``train.py`` (the ``vectorised`` trainer: many episodes side by side, several seeds in one program, on
``fused.py``'s hand-written steps and ``backend.py``'s compiled or eager arithmetic), ``selection.py`` (model
selection on validation draws), ``policy.py`` (the greedy generators) and ``checkpoint.py`` (the checkpoint format).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..model.scenario import Scenario, ScenarioError, SchemeSpec
from .config import DqnConfig
from .env import ObservationSpec, WaypointEnv, action_branches
from .selection import Selector

# ---- the Q-network ---------------------------------------------------------------------------------------

class QNetwork(nn.Module):
    """Q(S, .; theta): one value per action of V^X x V^Y x V^Z. With ``layer_norm``, each hidden pre-activation is
    normalised over its units before the ReLU, without affine parameters: theta stays the Linear layers' weights
    and biases alone (FusedStep's flat buffer, the checkpoints' tensors), and the following Linear already scales
    and shifts what the normalisation emits (PQN's placement; Bjorck et al. normalise to bound the features)."""

    LN_EPS = 1e-5   # torch.nn.LayerNorm's default, which FusedStep uses too

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...], layer_norm: bool = False,
                 branches: tuple[int, ...] | None = None):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            norm = [nn.LayerNorm(h, eps=self.LN_EPS, elementwise_affine=False)] if layer_norm else []
            layers += [nn.Linear(width, h), *norm, nn.ReLU()]
            width = h
        # The branched head (DqnConfig.head): the last Linear emits V and each axis's advantages, and the fixed
        # matrix `head` maps them to the 121 Q-values; not a parameter, not in the state dict.
        head = None if branches is None else branched_head(n_actions, branches)
        layers.append(nn.Linear(width, n_actions if head is None else head.shape[1]))
        self.network = nn.Sequential(*layers)
        self.register_buffer("head", head, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = self.network(x)
        return u if self.head is None else u @ self.head.T


def branched_head(n_actions: int, branches: tuple[int, ...]) -> torch.Tensor:
    """The matrix M (actions x units) of the branched head, Q(S, .) = M u(S): u = (V, A_1(1..n_1), ..., A_D(..)),
    one advantage per value of each action axis (V^X, V^Y, V^Z), and row A = (a_1, ..., a_D) of M sums V and
    each axis's advantage of a_d less that axis's mean advantage (Q(S, A) = V(S) + sum_d (A_d(S, a_d) -
    mean_a A_d(S, a)); the means make V identifiable). Actions are numbered as action_table lists them, the last
    axis fastest."""
    if math.prod(branches) != n_actions or any(b < 1 for b in branches):
        raise ValueError(f"a branched head needs axes whose values multiply to the {n_actions} actions, "
                         f"got {list(branches)}")
    m = torch.zeros(n_actions, 1 + sum(branches))
    m[:, 0] = 1.0
    for a, index in enumerate(itertools.product(*(range(b) for b in branches))):
        at = 1
        for b, i in zip(branches, index):
            m[a, at:at + b] -= 1.0 / b
            m[a, at + i] += 1.0
            at += b
    return m


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """epsilon at step t: linear from ``start`` to ``end`` over ``duration`` steps, then ``end``."""
    slope = (end - start) / max(duration, 1)
    return max(slope * t + start, end) if end <= start else min(slope * t + start, end)


# ---- the replay memory -----------------------------------------------------------------------------------

class ReplayMemory:
    """M: a ring buffer of (S_i, A_i, R_i, S_{i+1}, done), sampled uniformly."""

    def __init__(self, capacity: int, obs_dim: int):
        self.capacity, self.obs_dim = capacity, obs_dim
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.size = 0
        self._pos = 0

    def add(self, obs, action: int, reward: float, next_obs, done: bool) -> None:
        k = self._pos
        self.obs[k], self.actions[k], self.rewards[k], self.next_obs[k], self.dones[k] = (
            obs, action, reward, next_obs, float(done))
        self._pos = (k + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_batch(self, obs, actions, rewards, next_obs, dones) -> None:
        """Rows of transitions at once, stored as ``add`` would store them one by one."""
        n = len(actions)
        k = max(0, n - self.capacity)  # rows that a later row of this same batch overwrites
        idx = (self._pos + np.arange(k, n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx] = (
            obs[k:], actions[k:], rewards[k:], next_obs[k:], dones[k:])
        self._pos = int((self._pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, rng: np.random.Generator):
        """A batch of ``n`` drawn uniformly with ``rng``: (S, A, R, S', done) as tensors, each of ``n`` rows."""
        idx = rng.integers(0, self.size, size=n)
        return tuple(torch.from_numpy(a[idx]) for a in (self.obs, self.actions, self.rewards, self.next_obs,
                                                         self.dones))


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
    # The gradient steps' arithmetic, each from the step it ran from: autograd (the reference trainer), or the
    # vectorised trainer's compiled or eager (backend.StepBackend.record).
    step_backends: list[dict] = dataclasses.field(default_factory=lambda: [{"backend": "autograd", "from_step": 0}])
    # With members > 1: the seed the kept member trained on, and every member's seed, held-out score, best validation
    # score and kept episode (gsrc_mav.rl.selection.best_members).
    member_seed: int | None = None
    members: list[dict] = dataclasses.field(default_factory=list)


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


def new_network(obs_dim: int, n_actions: int, cfg: DqnConfig, branches: tuple[int, ...] | None = None) -> QNetwork:
    """Q(S, .; theta) as ``cfg`` shapes it; a branched head needs the action grid's values per axis
    (``branches``, action_branches)."""
    if cfg.head == "branched" and branches is None:
        raise ValueError("a branched head needs the action grid's values per axis")
    return QNetwork(obs_dim, n_actions, cfg.hidden, cfg.layer_norm, branches if cfg.head == "branched" else None)


def init_networks(obs_dim: int, n_actions: int, cfg: DqnConfig, rng: np.random.Generator,
                  branches: tuple[int, ...] | None = None):
    """Initialisation of theta and theta^- = theta."""
    q_network = new_network(obs_dim, n_actions, cfg, branches)
    _init_network(q_network, _seed_torch(rng))
    target_network = new_network(obs_dim, n_actions, cfg, branches)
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
    """Alg. 2 on the scenario's link and queue of ``scheme``, one episode at a time (``cfg.trainer`` reference);
    ``stop(log, q_network)`` may end training early (benchmarks). A configuration of the vectorised trainer is a
    one-line error: :func:`gsrc_mav.rl.train.train_policy` runs the trainer a configuration names."""
    if cfg.trainer != "reference":
        raise ScenarioError("dqn.trainer", f"{cfg.trainer!r}: this is Alg. 2's reference loop; "
                                           "gsrc_mav.rl.train.train_policy runs the trainer the configuration names")
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    env = WaypointEnv(sc, scheme, cfg.observation, cfg.trajectories)
    n_actions = env.action_space.n
    obs_dim = env.obs_spec.dim

    # Initialisation of replay memory M, theta and theta^-.
    q_network, target_network = init_networks(obs_dim, n_actions, cfg, rng, action_branches(env.sc))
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
            memory.add(obs, action, cfg.learned_rewards(reward), next_obs, done)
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


