"""Alg. 2's hyper-parameters, one field per input with a default and a help line; no torch, so that
``gsrc-mav train --help`` prints them at once. The algorithm that reads them is :mod:`gsrc_mav.rl.dqn` (the reference
trainer) or :mod:`gsrc_mav.rl.train` (the vectorised one)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any

from ..model.scenario import ScenarioError


def hp(default: Any, help: str):
    """A hyper-parameter: a default and a help line (printed by ``gsrc-mav train --help``)."""
    return field(default=default, metadata={"help": help})


LOSSES = ("mse", "huber")
# The training loops: Alg. 2 one episode at a time (gsrc_mav.rl.dqn.train), or num_envs episodes side by side on the
# hand-written fused step, several seeds in one program (gsrc_mav.rl.train.train_stacked).
TRAINERS = ("reference", "vectorised")
LR_SCHEDULES = ("constant", "linear")
# The Q-network's output layer: one output per action (the paper's), or V plus one advantage per value of each
# action axis (gsrc_mav.rl.dqn.branched_head).
HEADS = ("joint", "branched")
REWARDS = ("distance", "squared")
# The DQN's state S_i of each kind and its size (gsrc_mav.rl.env.ObservationSpec encodes them), and the trajectory
# of each training episode.
OBSERVATIONS = {"paper": 4, "relative": 7, "relative-plan": 10, "relative-queue": 10, "relative-last": 10}
# The states that hold what the UAV's receiver queue still holds (the engines pass it to the generators that ask).
QUEUE_OBSERVATIONS = ("relative-queue",)
TRAJECTORY_MODES = ("fixed", "random")
# Model selection scores on master seed VALIDATION_SEED_BASE + training seed, runs 0..select_runs-1. Evaluation
# (Section V, simulate) uses small master seeds (0 by default), so these streams are other SeedSequences: disjoint
# from every evaluation stream (tests/test_dqn_robust.py checks seed 0's runs 0..999).
VALIDATION_SEED_BASE = 2**32
# Candidate trainings of one seed (members M > 1): member j of seed s trains on seed M s + j (M = 1: s itself; the
# members of seeds 1-5 at M = 2 are the trainings of seeds 2-11), each kept network is scored again on held-out
# draws, master seed HELD_OUT_SEED_BASE + s (disjoint from every evaluation seed and from every member's validation
# seed VALIDATION_SEED_BASE + member seed), and the best is the seed's policy.
MAX_MEMBERS = 64
HELD_OUT_SEED_BASE = 2**33


@dataclass(frozen=True)
class DqnConfig:
    """Alg. 2's inputs. ``paper`` in a help line means the paper gives the value; ``ours`` means it does not."""

    episodes: int = hp(400, "N^I, training episodes of N_TTI TTIs each (ours)")
    hidden: tuple[int, ...] = hp((128, 128), "Q-network hidden layer widths, ReLU (ours)")
    memory_size: int = hp(50_000, "replay memory M, transitions kept (ours)")
    batch_size: int = hp(64, "transitions sampled from M per gradient step (ours)")
    learning_starts: int = hp(1_000, "transitions stored before the first gradient step (ours)")
    train_frequency: int = hp(1, "TTIs between gradient steps; Alg. 2 trains every TTI (paper: 1)")
    trainer: str = hp("reference", "training loop: reference (Alg. 2, one episode at a time, autograd) or vectorised "
                                   "(num_envs episodes side by side, the fused step; ours)")
    num_envs: int = hp(1, "episodes played side by side, one batched forward pass per TTI (trainer vectorised; "
                          "ours; 1 = Alg. 2's one episode at a time)")
    gradient_steps: int = hp(1, "gradient steps every train_frequency TTIs, whatever num_envs: the ratio of "
                                "gradient steps to transitions is gradient_steps / (num_envs * train_frequency) "
                                "(ours; Alg. 2: 1)")
    target_every: int = hp(5, "N^theta, episodes between copies theta^- = theta (ours)")
    gamma: float = hp(0.1, "gamma, discount factor of P2 (paper: 0.1)")
    learning_rate: float = hp(1e-4, "lambda_RMS, RMSprop learning rate, Eq. 13 (paper: 1e-4)")
    epsilon_start: float = hp(1.0, "epsilon at the first TTI (paper: 1)")
    epsilon_end: float = hp(0.02, "epsilon after the decay (ours)")
    exploration_fraction: float = hp(0.5, "fraction of the episodes over which epsilon decays linearly (ours)")
    guide: float = hp(0.0, "share of the epsilon-greedy exploratory actions that are the closed-loop command "
                           "(the feedback generator's, on the grid) instead of a uniform draw (trainer vectorised; "
                           "ours; 0: uniform, Alg. 2)")
    reward: str = hp("distance", "what the DQN learns from: distance (R_i = -||p_i - g_i||, Eq. 11) or squared "
                                 "(-||p_i - g_i||^2, each TTI's term of the MSE that is scored; ours)")
    reward_scale: float = hp(0.2, "Q is learned on R_i times this (per metre; ours: 1 / (v_max T)); the greedy "
                                  "policy does not depend on it")
    observation: str = hp("paper", "state S_i: paper (x, y, z, t), relative (adds g_i - p_{i-1}, beyond the paper), "
                                   "relative-plan (adds g_i - g_{i-1} too, TUCF's planned command times T) or "
                                   "relative-queue (adds the displacement the UAV's queue still holds at t_{i-1}, "
                                   "from Alg. 3's ACKs) or relative-last (adds m_{i-1} T, the command the BS sent "
                                   "last)")
    trajectories: str = hp("fixed", "fixed: the scenario's trajectory every episode; random: a fresh random one "
                                    "every episode (for the relative state)")
    # Deviations from Alg. 2 (each off by default; docs/deeppro.md measures them).
    double_dqn: bool = hp(False, "Double DQN target: theta picks argmax_A Q(S_{i+1}, A), theta^- values it "
                                 "(van Hasselt et al. 2016; ours; Alg. 2: max over theta^-)")
    loss: str = hp("mse", "TD loss: mse (Eq. 12) or huber (quadratic within huber_delta, linear beyond; ours)")
    huber_delta: float = hp(1.0, "delta of the Huber loss, in units of the scaled reward (ours)")
    max_grad_norm: float = hp(0.0, "clip the gradient's L2 norm to this before RMSprop (ours; 0: no clip, Alg. 2)")
    lr_schedule: str = hp("constant", "lambda_RMS over training: constant (Eq. 13) or linear (to 0 at the last "
                                      "gradient step; ours)")
    target_every_steps: int = hp(0, "theta^- = theta every this many gradient steps instead of every target_every "
                                    "episodes (ours; 0: episodes, Alg. 2)")
    select_every: int = hp(0, "model selection: score the greedy policy this many times, evenly over training, on "
                              "validation draws and keep the best-scored network (ours; 0: keep the last, Alg. 2)")
    select_runs: int = hp(100, "Monte Carlo runs of each validation scoring (master seed VALIDATION_SEED_BASE + "
                               "the training seed, never an evaluation seed; ours)")
    layer_norm: bool = hp(False, "LayerNorm without affine parameters after each hidden Linear, before its ReLU "
                                 "(Ba et al. 2016; as PQN; ours; Alg. 2: none)")
    weight_average: float = hp(0.0, "tau of an exponential moving average of theta after every gradient step, "
                                    "theta_bar += tau (theta - theta_bar); the greedy policy (scored, kept, "
                                    "shipped) is theta_bar's, the behaviour policy theta's (Polyak averaging; "
                                    "trained by the vectorised trainer; ours; 0: off, Alg. 2)")
    head: str = hp("joint", "output layer: joint (one Q-value per action of V^X x V^Y x V^Z, Alg. 2) or branched "
                            "(Q(S, A) = V(S) + sum over the axes of A_d(S, a_d) - mean A_d: one advantage per "
                            "value of each axis, 1 + 11 + 11 + 1 outputs where joint has 121; ours)")
    members: int = hp(1, "candidate trainings per seed (trainer vectorised): member j of seed s on seed "
                         "members * s + j, each with its own selection; their kept networks scored again on "
                         "held-out draws (master seed 2^33 + s, select_runs runs) and the best kept (ours; 1: the "
                         "seed's own training, Alg. 2)")

    def learned_rewards(self, rewards):
        """Eq. 11's R_i (an array or a float) as the Q-network learns it: scaled, and squared where ``reward`` is
        squared (the sign kept: a penalty)."""
        r = rewards * self.reward_scale
        return r if self.reward == "distance" else -(r * r)

    def __post_init__(self):
        positive = ("episodes", "memory_size", "batch_size", "train_frequency", "target_every", "num_envs",
                    "gradient_steps")
        for name in positive:
            if getattr(self, name) < 1:
                raise ScenarioError(f"dqn.{name}", f"must be >= 1, got {getattr(self, name)!r}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ScenarioError("dqn.hidden", f"widths must be >= 1, got {self.hidden!r}")
        for name in ("gamma", "epsilon_start", "epsilon_end", "exploration_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScenarioError(f"dqn.{name}", f"must lie in [0, 1], got {getattr(self, name)!r}")
        if self.learning_rate <= 0 or self.reward_scale <= 0:
            raise ScenarioError("dqn.learning_rate", "learning_rate and reward_scale must be > 0")
        if self.learning_starts < 0:
            raise ScenarioError("dqn.learning_starts", "must be >= 0")
        if self.loss not in LOSSES:
            raise ScenarioError("dqn.loss", f"{self.loss!r} is not one of {', '.join(LOSSES)}")
        if not 0.0 <= self.guide <= 1.0:
            raise ScenarioError("dqn.guide", f"must lie in [0, 1] (0: off), got {self.guide!r}")
        if self.reward not in REWARDS:
            raise ScenarioError("dqn.reward", f"{self.reward!r} is not one of {', '.join(REWARDS)}")
        if self.head not in HEADS:
            raise ScenarioError("dqn.head", f"{self.head!r} is not one of {', '.join(HEADS)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ScenarioError("dqn.lr_schedule", f"{self.lr_schedule!r} is not one of {', '.join(LR_SCHEDULES)}")
        if not self.huber_delta > 0:
            raise ScenarioError("dqn.huber_delta", f"must be > 0, got {self.huber_delta!r}")
        if not self.max_grad_norm >= 0:
            raise ScenarioError("dqn.max_grad_norm", f"must be >= 0 (0: no clip), got {self.max_grad_norm!r}")
        for name in ("target_every_steps", "select_every"):
            if getattr(self, name) < 0:
                raise ScenarioError(f"dqn.{name}", f"must be >= 0 (0: off), got {getattr(self, name)!r}")
        if not 0.0 <= self.weight_average < 1.0:
            raise ScenarioError("dqn.weight_average", f"must lie in [0, 1) (0: off), got {self.weight_average!r}")
        if not 1 <= self.members <= MAX_MEMBERS:
            raise ScenarioError("dqn.members", f"must lie in [1, {MAX_MEMBERS}], got {self.members!r}")
        if self.members > 1 and (self.trainer != "vectorised" or not self.select_every):
            raise ScenarioError("dqn.members", "members > 1 needs trainer vectorised and select_every > 0 (each "
                                               "member's kept network is the one its selection scored)")
        if self.select_runs < 1:
            raise ScenarioError("dqn.select_runs", f"must be >= 1, got {self.select_runs!r}")
        for name in ("double_dqn", "layer_norm"):
            if not isinstance(getattr(self, name), bool):
                raise ScenarioError(f"dqn.{name}", f"must be true or false, got {getattr(self, name)!r}")
        if self.trainer not in TRAINERS:
            raise ScenarioError("dqn.trainer", f"{self.trainer!r} is not one of {', '.join(TRAINERS)}")
        if self.trainer == "reference" and (self.num_envs > 1 or self.weight_average):
            raise ScenarioError("dqn.trainer", f"reference plays one episode at a time without a weight average "
                                               f"(num_envs = {self.num_envs}, weight_average = {self.weight_average}):"
                                               " trainer vectorised runs those")
        if self.observation not in OBSERVATIONS:
            raise ScenarioError("dqn.observation", f"{self.observation!r} is not one of {', '.join(OBSERVATIONS)}")
        if self.trajectories not in TRAJECTORY_MODES:
            raise ScenarioError("dqn.trajectories",
                                f"{self.trajectories!r} is not one of {', '.join(TRAJECTORY_MODES)}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DqnConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ScenarioError("dqn", f"unknown hyper-parameter(s): {', '.join(sorted(unknown))}")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(int(h) for h in d["hidden"])
        return cls(**d)


# What train_vectorised changes against the defaults (ours, measured by `gsrc-mav bench train`): 32 episodes side
# by side; per TTI of all 32 (32 transitions) 8 gradient steps of 256 transitions, so a quarter of a gradient
# step per transition where Alg. 2 takes one, replaying the same 64 samples per transition; and RMSprop's lambda
# doubled to 2e-4 for the 4x batch (the square-root scaling rule of adaptive optimisers): at the paper's 1e-4 this
# ratio learned about half as fast per episode (greedy 197-379 m^2 after 768-896 episodes on paper/line/deeppro
# against 108 with 2e-4).
VECTORISED = {"trainer": "vectorised", "num_envs": 32, "gradient_steps": 8, "batch_size": 256, "learning_rate": 2e-4}


def vectorised(episodes: int, num_envs: int | None = None, **overrides: Any) -> DqnConfig:
    """:data:`VECTORISED` for a budget of ``episodes``: ``num_envs`` (default VECTORISED's, at most the budget)
    episodes side by side, gradient steps per TTI scaled with it so that the ratio to transitions stays
    VECTORISED's."""
    n = min(VECTORISED["num_envs"] if num_envs is None else num_envs, episodes)
    steps = max(1, round(VECTORISED["gradient_steps"] * n / VECTORISED["num_envs"]))
    return DqnConfig(episodes=episodes, **{**VECTORISED, "num_envs": n, "gradient_steps": steps, **overrides})


# ---- named presets: what ``gsrc-mav train --preset`` and Section V train with ------------------------------

# The robust trainer's changes against VECTORISED, each measured in docs/deeppro.md (examples/ablation.py): the
# Huber loss, a 64-wide network with a batch of 128 (about a third of the arithmetic per gradient step), RMSprop's
# lambda 1e-3 (at 5e-4 the 500 episodes leave the policy unconverged; a linear decay to 0 did worse), epsilon over
# the first 20 % of the episodes, LayerNorm before each hidden ReLU (without it, seeds ended above TUCF at two of the
# three ablation points, for both schemes; with it, none, at about 1.15x the compute), and the greedy policy scored
# 20 times on 100 validation runs with the best kept (a seed's last network diverges at times; 10 scorings of 50
# runs kept worse ones). The Double DQN target did no better at this size, for one more forward pass per step: it
# is a field (double_dqn), not part of the preset; so are half the gradient steps and half the width (cheaper,
# worse at K_max = 4).
ROBUST: dict[str, Any] = {
    "loss": "huber", "hidden": (64, 64), "batch_size": 128, "learning_rate": 1e-3, "exploration_fraction": 0.2,
    "layer_norm": True, "select_every": 20, "select_runs": 100,
}
ROBUST_EPISODES = 500    # the robust preset's own budget: it trains min(episodes, ROBUST_EPISODES) episodes
# robust-long: robust with 800 episodes at most. Measured in docs/deeppro.md ("More episodes"): better
# than 500 at every ablation point, for 1.6x robust's gradient steps, which the compiled steps (dqn.descend_steps)
# pay for (docs/reproduction.md). 1000 episodes were better still at the ablation points, but Section V then took
# 11 min, and the calibration moved paper-fit where no paper-state DQN seed beats TUCF on the random trajectory
# ("1000 episodes").
PRESET_EPISODES: dict[str, int] = {"robust": ROBUST_EPISODES, "robust-long": 800, "robust-long-relative": 640,
                                   "robust-long-relative-plan": 640, "robust-long-relative-queue": 640,
                                   "robust-long-relative-branched": 640, "robust-long-relative-last": 640}

# robust-long-relative, the default: robust-long on the relative state (S_i and g_i - p_{i-1}, beyond the paper's
# S_i), the same trajectory every episode, at most 640 episodes. Measured in docs/deeppro.md ("What the actions
# allow"): every seed below TUCF at the three ablation points, the spread 1.05-3.6x; on the paper's state
# (robust-long) seeds at fit-random end 2-10x above what their own action grid reaches, some above TUCF, and the
# spread is 1.8-8.1x. 640 episodes instead of robust-long's 800 ("Fewer episodes on the relative state"): through
# Section V 0.72x the core-s per training, the MSEs 1.03x (geometric mean over the 32 DQN points), no seed above
# TUCF. At the ablation points five seeds do not order 500, 640 and 800 episodes (the means cross), and 800
# episodes at 6 gradient steps per TTI spread 12.5x at B100k.
# robust-long-relative-plan: the same with the planned command g_i - g_{i-1} in the state too (the BS knows the
# waypoints): over GSRC's queue the planned commands reach less than the closed loop where the trajectory turns
# (examples/action_grid.py at paper-fit random: 33.17 against 65.74 m^2), and the state lets a policy pick either.
# robust-long-relative-queue: the relative state with the displacement the UAV's receiver queue will still produce
# at t_{i-1}, sum of velocity x remaining budget over the queued commands (Alg. 3's ACKs tell the BS which commands
# reached the queue and when): at paper-fit t_CC is 0.75-5.9 T, so the UAV is still executing m_{i-1} when m_i is
# generated (docs/deeppro.md, "GSRC against what the BS knows").
# robust-long-relative-branched: robust-long-relative with the branched head (Q = V + one advantage per value of
# each action axis, less its mean; DqnConfig.head): each of the 1 + 11 + 11 + 1 outputs learns from every
# transition whose action has its axis value, where each of the 121 joint outputs learns from its one action's.
# Measured in docs/deeppro.md ("The branched head"): at the hard points the seeds' mean MSE about halves, on both
# CPU paths.
# robust-long-relative-last: the branched preset with m_{i-1} T in the state (the command the BS sent last; the
# observation relative-last) and gamma LAST_GAMMA instead of the paper's 0.1. At paper-fit a command reaches the UAV
# 0.75-5.9 T after it is generated, so R_i and S_{i+1} of the relative state hardly depend on A_i: the effect of A_i
# shows in S_{i+1} only through m_i, and in the rewards only k TTIs on, weighed gamma^k. Measured in docs/deeppro.md
# ("The command in flight").
LAST_GAMMA = 0.9
RELATIVE_OF: dict[str, tuple[str, dict[str, Any]]] = {
    "robust-long-relative": ("robust-long", {"observation": "relative"}),
    "robust-long-relative-plan": ("robust-long", {"observation": "relative-plan"}),
    "robust-long-relative-queue": ("robust-long", {"observation": "relative-queue"}),
    "robust-long-relative-branched": ("robust-long", {"observation": "relative", "head": "branched"}),
    "robust-long-relative-last": ("robust-long", {"observation": "relative-last", "head": "branched",
                                                  "gamma": LAST_GAMMA}),
}

PRESETS: tuple[str, ...] = ("paper", "vectorised", "robust", "robust-long", *RELATIVE_OF)
DEFAULT_PRESET = "robust-long-relative-last"


def preset(name: str, episodes: int, **overrides: Any) -> DqnConfig:
    """The named trainer for a budget of ``episodes``: ``paper`` (Alg. 2 as the paper gives it, one episode at a
    time: :class:`DqnConfig`'s defaults), ``vectorised`` (:func:`vectorised`), ``robust`` (VECTORISED with
    :data:`ROBUST` on top, at most :data:`ROBUST_EPISODES` episodes), ``robust-long`` (the same, at most
    ``PRESET_EPISODES["robust-long"]``) or ``robust-long-relative`` (robust-long with ``observation`` relative, at
    most ``PRESET_EPISODES["robust-long-relative"]``).
    ``overrides`` replace any field."""
    if name in RELATIVE_OF:
        base, fields_ = RELATIVE_OF[name]
        return preset(base, min(episodes, PRESET_EPISODES[name]), **{**fields_, **overrides})
    if name == "paper":
        return DqnConfig(episodes=episodes, **overrides)
    if name == "vectorised":
        return vectorised(episodes, overrides.pop("num_envs", None), **overrides)
    if name in PRESET_EPISODES:     # robust and robust-long: ROBUST on top, capped at the preset's budget
        n = min(episodes, PRESET_EPISODES[name])
        return vectorised(n, overrides.pop("num_envs", ROBUST.get("num_envs")), **{**ROBUST, **overrides})
    raise ScenarioError("dqn.preset", f"unknown trainer preset {name!r}; known: {', '.join(PRESETS)}")


def preset_of(cfg: DqnConfig) -> str | None:
    """The name of the preset that gives ``cfg`` for its episodes (checkpoints record it), None if none does."""
    for name in PRESETS:
        try:
            if preset(name, cfg.episodes, num_envs=cfg.num_envs) == cfg:
                return name
        except ScenarioError:
            continue
    return None
