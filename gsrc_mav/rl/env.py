"""DeepPro's environment (Section IV-A) with Gymnasium's API, over one :class:`~gsrc_mav.sim.simulator.Episode`.

One episode is N_TTI TTIs. At TTI i the agent sees S_i, picks A_i from V^X x V^Y x V^Z (121 actions in the
paper), the scheme's link and queue carry m_i = A_i to the UAV, and the reward is R_i = -||p_i - g_i|| (Eq. 11).
The BS sees only what the paper lets it see: its own clock, the UAV's reported position (ideal uplink) and the
target waypoints, never the channel state (the POMDP of Section IV-A).

Observations (:class:`ObservationSpec`):

- ``paper``: S_i = (x_{i-1}, y_{i-1}, z_{i-1}, t_{i-1}), normalised: positions relative to p_0 over the farthest
  the UAV can fly in an episode (v_max N_TTI T), time over the episode length.
- ``relative`` (beyond the paper): S_i plus the next target waypoint relative to the UAV, (g_i - p_{i-1}) over
  v_max T. The BS knows g_i (paper §II-A), so this is no extra information, but it lets one policy serve any
  trajectory; trained on a fresh random trajectory every episode (``trajectories="random"``).
- ``relative-plan``: ``relative`` plus TUCF's planned command g_i - g_{i-1} over v_max T.
- ``relative-queue``: ``relative`` plus the displacement the UAV's receiver queue will still produce from t_{i-1}
  on with the commands already in it, sum over the queued commands of velocity x remaining budget, over v_max T
  (:func:`~gsrc_mav.model.queues.queued_displacement`). Alg. 3's ACKs tell the BS which commands reached the queue
  and when; with the ideal uplink's positions it can follow the queue. The engines hand it to the generators that
  ask (``uses_queue``): the socket BS does not receive the ACKs' timing (the proxy repeats), so it refuses them.

Randomness comes only from the env's own ``np_random`` (seeded by ``reset(seed=...)``), as in Gymnasium: each
episode takes one draw-stream key from it.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ..model.channel import A2GChannel
from ..model.queues import make_queue
from ..model.scenario import Scenario, SchemeSpec, load_scenario
from ..model.trajectories import TargetTrajectory, build_trajectory
from ..sim.simulator import Episode
from .config import OBSERVATIONS, QUEUE_OBSERVATIONS, TRAJECTORY_MODES


def action_table(sc: Scenario) -> np.ndarray:
    """All of V^X x V^Y x V^Z as rows (v_x, v_y, v_z); action a is row a (121 rows in the paper)."""
    a = sc.actions
    return np.array(list(itertools.product(a.vx, a.vy, a.vz)), dtype=float)


def nearest_actions(sc: Scenario, velocities: np.ndarray) -> np.ndarray:
    """The action (row of :func:`action_table`) nearest to each velocity (R, 3) on every axis on its own: V^a's
    value nearest to the velocity's, ties to the first in V^a's order (the lower, for the ascending sets)."""
    v = np.atleast_2d(np.asarray(velocities, float))
    index = np.zeros(len(v), np.int64)
    for axis, values in enumerate((sc.actions.vx, sc.actions.vy, sc.actions.vz)):
        values = np.asarray(values, float)
        index = index * len(values) + np.abs(v[:, axis, None] - values[None, :]).argmin(axis=1)
    return index


def action_branches(sc: Scenario) -> tuple[int, int, int]:
    """Values per axis of V^X x V^Y x V^Z, in action_table's order (the branched head's axes)."""
    a = sc.actions
    return len(a.vx), len(a.vy), len(a.vz)


@dataclass(frozen=True)
class ObservationSpec:
    """How S_i is encoded; stored in every checkpoint so a policy sees the same numbers it was trained on."""

    kind: str                       # one of OBSERVATIONS: "paper", "relative", "relative-plan", "relative-queue"
    center: tuple[float, float, float]
    pos_scale: float                # metres per unit of x, y, z
    t_scale: float                  # seconds per unit of t
    rel_scale: float                # metres per unit of g_i - p_{i-1} (relative only)

    @classmethod
    def from_scenario(cls, sc: Scenario, kind: str = "paper") -> ObservationSpec:
        if kind not in OBSERVATIONS:
            raise ValueError(f"unknown observation {kind!r}; known: {', '.join(OBSERVATIONS)}")
        step = sc.timing.tti * max(abs(v) for v in (*sc.actions.vx, *sc.actions.vy, *sc.actions.vz, 1e-9))
        return cls(kind, tuple(float(c) for c in sc.trajectory.p0), step * sc.timing.n_tti,
                   sc.timing.tti * sc.timing.n_tti, step)

    @property
    def dim(self) -> int:
        return OBSERVATIONS[self.kind]

    @property
    def uses_last(self) -> bool:
        """Whether S_i holds m_{i-1} T, the displacement of the command the BS sent last (the caller passes it:
        ``last``)."""
        return self.kind == "relative-last"

    @property
    def uses_queue(self) -> bool:
        """Whether S_i holds the queued displacement (the engines then pass it: ``queued``)."""
        return self.kind in QUEUE_OBSERVATIONS

    def _queued(self, queued: np.ndarray | None) -> np.ndarray:
        if queued is None:
            raise ValueError(f"observation {self.kind}: S_i needs the queued displacement (queued=...)")
        return np.asarray(queued, float) / self.rel_scale

    def encode(self, p_prev: np.ndarray, t_prev: float, g_next: np.ndarray,
               g_prev: np.ndarray | None = None, queued: np.ndarray | None = None,
               last: np.ndarray | None = None) -> np.ndarray:
        """S_i from p_{i-1}, t_{i-1}, g_i (relative kinds), g_{i-1} (relative-plan) and the displacement the
        queue still holds at t_{i-1} (relative-queue: :func:`~gsrc_mav.model.queues.queued_displacement`)."""
        pos = (np.asarray(p_prev, float) - self.center) / self.pos_scale
        parts = [pos, [t_prev / self.t_scale]]
        if self.kind != "paper":
            parts.append((np.asarray(g_next, float) - p_prev) / self.rel_scale)
        if self.kind == "relative-plan":
            parts.append((np.asarray(g_next, float) - g_prev) / self.rel_scale)
        if self.uses_queue:
            parts.append(self._queued(queued))
        if self.uses_last:
            parts.append(np.zeros(3) if last is None else np.asarray(last, float) / self.rel_scale)
        return np.concatenate(parts).astype(np.float32)

    def encode_batch(self, p_prev: np.ndarray, t_prev: float, g_next: np.ndarray,
                     g_prev: np.ndarray | None = None, queued: np.ndarray | None = None,
                     last: np.ndarray | None = None) -> np.ndarray:
        """:meth:`encode` of many runs at one time: p_prev (R, 3), g_next and g_prev (R, 3) or (3,), queued
        (R, 3); rows equal encode's."""
        p = np.asarray(p_prev, float)
        parts = [(p - self.center) / self.pos_scale, np.full((len(p), 1), t_prev / self.t_scale)]
        g = np.broadcast_to(np.asarray(g_next, float), p.shape)
        if self.kind != "paper":
            parts.append((g - p) / self.rel_scale)
        if self.kind == "relative-plan":
            parts.append((g - np.broadcast_to(np.asarray(g_prev, float), p.shape)) / self.rel_scale)
        if self.uses_queue:
            parts.append(self._queued(queued))
        if self.uses_last:
            parts.append(np.zeros(p.shape) if last is None
                         else np.broadcast_to(np.asarray(last, float), p.shape) / self.rel_scale)
        return np.concatenate(parts, axis=1).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObservationSpec:
        return cls(str(d["kind"]), tuple(float(c) for c in d["center"]), float(d["pos_scale"]),
                   float(d["t_scale"]), float(d["rel_scale"]))


def queue_state_error(sc: Scenario, scheme: SchemeSpec) -> str | None:
    """Why a relative-queue state cannot be built for ``scheme`` on ``sc``, or None: a budget-free queue's
    command holds no bounded displacement (velocity x an infinite budget)."""
    if make_queue(scheme.queue, sc.timing.tti, sc.queue.q_max, sc.queue.budget).budget:
        return None
    return (f"observation relative-queue needs a queue with an execution budget; the {scheme.queue!r} queue here "
            f"has none (queue.budget false), so a queued command's remaining displacement is unbounded")


def random_target(sc: Scenario, rng: np.random.Generator) -> TargetTrajectory:
    """A fresh ``random`` trajectory of the scenario (same p_0, disk and velocity sets), seed drawn from ``rng``."""
    tr = dataclasses.replace(sc.trajectory, kind="random", seed=int(rng.integers(2**31)))
    return build_trajectory(dataclasses.replace(sc, trajectory=tr))


def observation_bound(sc: Scenario, spec: ObservationSpec, target: TargetTrajectory, trajectories: str) -> np.ndarray:
    """|S_i| per component, from the scenario: the UAV starts at g_0 and flies at most max|V^a| per axis a for
    N_TTI T; a random target is a walk from p_0 at most max|V^a| T per step (trajectories.random_walk)."""
    n, tti = sc.timing.n_tti, sc.timing.tti
    v_max = np.array([max(abs(v) for v in vs) for vs in (sc.actions.vx, sc.actions.vy, sc.actions.vz)])
    centre = np.asarray(spec.center)
    if trajectories == "random":
        start = np.asarray(sc.trajectory.p0, float)
        g_off = np.abs(start - centre) + v_max * n * tti * np.array([1.0, 1.0, 0.0])
    else:
        start = target.g(0)
        g_off = np.abs(target.waypoints - centre).max(axis=0)
    uav_off = np.abs(start - centre) + v_max * n * tti   # |p_i - centre| for every i
    parts = [uav_off / spec.pos_scale, [1.0]]           # t_{i-1} / (N_TTI T) lies in [0, 1]
    if spec.kind != "paper":
        parts.append((g_off + uav_off) / spec.rel_scale)
    if spec.kind == "relative-plan":     # g_i - g_{i-1}: one step of the trajectory, at most max|V^a| T per axis
        parts.append(v_max * tti / spec.rel_scale)
    if spec.uses_last:      # m_{i-1} T: at most max|V^a| T per axis
        parts.append(v_max * tti / spec.rel_scale)
    if spec.uses_queue:     # at most Q_max commands queued (TUCF's 1), each with at most T of its budget left
        parts.append(max(sc.queue.q_max, 1) * v_max * tti / spec.rel_scale)
    # Headroom for the rounding of the float kinematics; the bound is otherwise exact at the far corner.
    return (np.concatenate(parts) * (1 + 1e-6) + 1e-6).astype(np.float32)


class WaypointEnv(gym.Env):
    """The waypoint-transmission task of one scheme (its link and queue) as a Gymnasium environment."""

    metadata = {"render_modes": []}

    def __init__(self, sc: Scenario | None = None, scheme: SchemeSpec | str = "deeppro", observation: str = "paper",
                 trajectories: str = "fixed"):
        if trajectories not in TRAJECTORY_MODES:
            raise ValueError(f"unknown trajectories {trajectories!r}; known: {', '.join(TRAJECTORY_MODES)}")
        sc = load_scenario("paper") if sc is None else sc  # gym.make("gsrc_mav/Waypoint-v0"): the paper's task
        self.sc = sc
        self.scheme = sc.scheme(scheme) if isinstance(scheme, str) else scheme
        self.obs_spec = ObservationSpec.from_scenario(sc, observation)
        if self.obs_spec.uses_queue and (why := queue_state_error(sc, self.scheme)):
            raise ValueError(why)
        self.trajectories = trajectories
        self.actions = action_table(sc)
        self.channel = A2GChannel(sc.channel)
        self.fixed_target = build_trajectory(sc)
        self.target = self.fixed_target
        self.action_space = gym.spaces.Discrete(len(self.actions))
        high = observation_bound(sc, self.obs_spec, self.fixed_target, trajectories)
        low = -high
        low[3] = 0.0  # t_{i-1} >= 0
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.episode: Episode | None = None
        self.last = np.zeros(3)

    def _obs(self) -> np.ndarray:
        ep = self.episode
        i = min(ep.i + 1, ep.n_tti)  # after the last TTI the next waypoint is g_N itself
        return self.obs_spec.encode(ep.position, ep.i * ep.tti, self.target.g(i), self.target.g(max(i - 1, 0)),
                                    ep.queued_displacement() if self.obs_spec.uses_queue else None, self.last)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.target = random_target(self.sc, self.np_random) if self.trajectories == "random" else self.fixed_target
        # The episode's channel draws: one stream key from the env's own generator (docs/design.md §3, draws).
        stream = int(self.np_random.integers(0, 2**64, dtype=np.uint64))
        self.episode = Episode(self.sc, self.scheme, stream, self.target, self.channel)
        self.last = np.zeros(3)     # m_0 T: nothing sent yet
        return self._obs(), {}

    def step(self, action):
        ep = self.episode
        if ep is None or ep.done:
            raise RuntimeError("step() called before reset() or after the episode ended")
        p = ep.run_tti(self.actions[int(action)])
        self.last = self.actions[int(action)] * ep.tti
        reward = -float(np.linalg.norm(p - self.target.g(ep.i)))  # Eq. 11
        terminated = ep.done
        info: dict[str, Any] = {}
        if terminated:
            result = ep.finish()
            info = {"mse": result.mse, "transmissions": result.transmissions, "lost": result.lost}
        return self._obs(), reward, terminated, False, info


# gym.make gives the scalar env; gym.make_vec(..., num_envs=N) the batched twin (rl/vector_env.py).
gym.register(id="gsrc_mav/Waypoint-v0", entry_point="gsrc_mav.rl.env:WaypointEnv",
             vector_entry_point="gsrc_mav.rl.vector_env:WaypointVectorEnv")
