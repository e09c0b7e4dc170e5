"""DeepPro's environment vectorised: ``num_envs`` episodes stepped together, with Gymnasium's ``VectorEnv`` API.

``gymnasium.make_vec("gsrc_mav/Waypoint-v0", num_envs=N)`` builds a :class:`WaypointVectorEnv` (the registration's
``vector_entry_point``), as Gymnasium's ``CartPoleVectorEnv`` twins ``CartPoleEnv``. Sub-env j is the scalar
:class:`~gsrc_mav.rl.env.WaypointEnv` seeded with ``seed + j``: it has its own ``np_random`` and takes its
episode's target (``trajectories="random"``) and draw-stream key from it in the scalar env's order, so this env and
``gymnasium.vector.SyncVectorEnv`` of N scalar envs give the same observations and rewards for the same seed and
actions (a test). All sub-envs share the episode length N_TTI, so they end, and autoreset, together.

The N episodes of one round are one batch: the array engine's ``ArrayEpisodes`` where it runs the scheme's link and
queue, else :class:`EventBatch`, N event-engine :class:`~gsrc_mav.sim.simulator.Episode` objects behind the same
``run_tti(velocities (N, 3)) -> positions (N, 3)`` / ``queued_displacement()`` / ``finish()`` API.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector.utils import batch_space
from gymnasium.vector.vector_env import AutoresetMode

from ..model.channel import A2GChannel
from ..model.generators import make_generator
from ..model.scenario import Scenario, SchemeSpec, load_scenario
from ..model.trajectories import TargetTrajectory
from ..sim.array import ARRAY_QUEUES, ENGINES, ArrayEpisodes, ArrayResults
from ..sim.simulator import Episode
from .env import WaypointEnv, nearest_actions, random_target

AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)


class EventBatch:
    """N event-engine episodes behind the array engine's batch API (``ArrayEpisodes``), one ``Episode`` per row:
    the env's engine for a link or queue the array engine does not run."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec, streams, targets, channel: A2GChannel | None = None):
        streams = np.asarray(streams, dtype=np.uint64).reshape(-1)
        if isinstance(targets, TargetTrajectory):
            targets = [targets] * len(streams)
        else:
            targets = [TargetTrajectory(np.asarray(w, float), sc.timing.tti) for w in targets]
        channel = channel if channel is not None else A2GChannel(sc.channel)
        self.episodes = [Episode(sc, scheme, int(s), t, channel) for s, t in zip(streams, targets)]

    def run_tti(self, velocities: np.ndarray) -> np.ndarray:
        return np.stack([ep.run_tti(v) for ep, v in zip(self.episodes, velocities)])

    def queued_displacement(self) -> np.ndarray:
        return np.stack([ep.queued_displacement() for ep in self.episodes])

    def finish(self) -> ArrayResults:
        results = [ep.finish() for ep in self.episodes]
        return ArrayResults(np.array([r.mse for r in results]), np.array([r.commands for r in results]),
                            np.array([r.transmissions for r in results]), np.array([r.lost for r in results]),
                            [np.array(r.aoi_at_start) for r in results])


def batch_class(sc: Scenario, scheme: SchemeSpec, engine: str = "auto"):
    """``ArrayEpisodes`` where the array engine runs the scheme's queue (``engine="auto"`` or ``"array"``), else
    :class:`EventBatch`."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if engine == "event":
        return EventBatch
    if scheme.queue in ARRAY_QUEUES:
        return ArrayEpisodes
    if engine == "array":
        raise ValueError(f"the array engine does not run the {scheme.queue!r} queue")
    return EventBatch


def distance(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """||p - g|| per row, with the same dot product as np.linalg.norm of one vector (the scalar env's reward):
    norm(axis=1) sums the squares in another order and differs in the last bit."""
    d = p - g
    return np.sqrt((d[:, None, :] @ d[:, :, None]).ravel())


class WaypointVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of :class:`~gsrc_mav.rl.env.WaypointEnv` as one batch, one TTI per ``step``."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, sc: Scenario | None = None, scheme: SchemeSpec | str = "deeppro",
                 observation: str = "paper", trajectories: str = "fixed", engine: str = "auto",
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode {mode.value} is not supported; use NextStep or SameStep")
        sc = load_scenario("paper") if sc is None else sc
        # The scalar env defines the task (spaces, actions, fixed target); one instance serves every row.
        single = WaypointEnv(sc, scheme, observation, trajectories)
        self.sc, self.scheme, self.obs_spec = sc, single.scheme, single.obs_spec
        self.trajectories, self.actions = trajectories, single.actions
        self.feedback = make_generator("feedback", sc, single.fixed_target)
        self.fixed_target, self.channel = single.fixed_target, single.channel
        self.batch_type = batch_class(sc, self.scheme, engine)
        self.num_envs = int(num_envs)
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.n_tti, self.tti = self.fixed_target.n_tti, sc.timing.tti
        self.rngs: list[np.random.Generator] | None = None
        self.batch = None
        self.waypoints = np.empty((0, self.n_tti + 1, 3))   # g_0..g_N of every row, this round
        self.positions = np.empty((0, 3))                    # p_i of every row
        self.i = 0
        self._autoreset = False

    # ---- episodes ----------------------------------------------------------------------------------------
    def _new_round(self) -> np.ndarray:
        """Every row draws its episode from its own np_random, in WaypointEnv.reset's order: target, stream."""
        if self.trajectories == "random":
            targets = waypoints = np.stack([random_target(self.sc, rng).waypoints for rng in self.rngs])
        else:
            targets, waypoints = self.fixed_target, self.fixed_target.waypoints
        streams = np.array([rng.integers(0, 2**64, dtype=np.uint64) for rng in self.rngs], np.uint64)
        self.batch = self.batch_type(self.sc, self.scheme, streams, targets, self.channel)
        self.waypoints = np.broadcast_to(waypoints, (self.num_envs, self.n_tti + 1, 3))
        self.positions = self.waypoints[:, 0].copy()
        self.last = np.zeros((self.num_envs, 3))    # m_0 T of every row: nothing sent yet
        self.i = 0
        return self._obs()

    def _obs(self) -> np.ndarray:
        i = min(self.i + 1, self.n_tti)  # after the last TTI, g_N itself
        return self.obs_spec.encode_batch(self.positions, self.i * self.tti, self.waypoints[:, i],
                                          self.waypoints[:, i - 1],
                                          self.batch.queued_displacement() if self.obs_spec.uses_queue else None,
                                          self.last)

    def closed_loop_actions(self) -> np.ndarray:
        """The ``feedback`` generator's command m_i = (g_i - p_{i-1}) / T of every row, as the action of the grid
        nearest to it on each axis (ties to the lower value): what the BS's closed loop would send now."""
        i = min(self.i + 1, self.n_tti)
        return nearest_actions(self.sc, self.feedback.commands(i, self.i * self.tti, self.positions, self.waypoints))

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + j for j in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seeds[0])
        if self.rngs is None or seed is not None:
            old = self.rngs
            # A row given no seed keeps its generator (as a scalar env does), or gets a fresh random one.
            self.rngs = [seeding.np_random(s)[0] if s is not None or old is None else old[j]
                         for j, s in enumerate(seeds)]
        self._autoreset = False
        return self._new_round(), {}

    def step(self, actions):
        actions = np.asarray(actions)
        if self.batch is None:
            raise RuntimeError("step() called before reset()")
        if actions.shape != (self.num_envs,) or not np.issubdtype(actions.dtype, np.integer) \
                or actions.min() < 0 or actions.max() >= len(self.actions):
            raise ValueError(f"actions must be {self.num_envs} integers in [0, {len(self.actions)}), got {actions!r}")
        zeros = np.zeros(self.num_envs, bool)
        if self._autoreset:  # NEXT_STEP: the step after the end resets (the actions are ignored)
            self._autoreset = False
            return self._new_round(), np.zeros(self.num_envs), zeros, zeros.copy(), {}
        self.positions = self.batch.run_tti(self.actions[actions])
        self.last = self.actions[actions] * self.tti
        self.i += 1
        reward = -distance(self.positions, self.waypoints[:, self.i])  # Eq. 11
        obs, info = self._obs(), {}
        terminated = np.full(self.num_envs, self.i >= self.n_tti)
        if self.i >= self.n_tti:
            result = self.batch.finish()
            mask = np.ones(self.num_envs, bool)
            # The scalar env's info at the end, batched as SyncVectorEnv batches it (key, then its _key mask).
            for key in ("mse", "transmissions", "lost"):
                info[key], info["_" + key] = np.asarray(getattr(result, key)), mask
            if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
                final_obs = np.empty(self.num_envs, dtype=object)  # one array per row, as SyncVectorEnv
                for j in range(self.num_envs):
                    final_obs[j] = obs[j]
                info = {"final_obs": final_obs, "_final_obs": mask, "final_info": info, "_final_info": mask}
                obs = self._new_round()
            else:
                self._autoreset = True
        return obs, reward, terminated, zeros, info
