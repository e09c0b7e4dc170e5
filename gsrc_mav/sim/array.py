"""The array engine: the event engine's equations written a second time, as arrays over Monte Carlo runs.

:class:`ArrayEpisodes` steps R runs of one scheme (generator x link x queue) together, one TTI at a time, as
:class:`~gsrc_mav.sim.simulator.Episode` steps one. Inside a TTI the runs advance in lockstep, one event per run
per pass: each run's next event is the earliest of its in-flight commands' next repetition or arrival (oldest
command first on a tie, as the event loop's scheduling order has it), and the UAV is flown to it exactly as
:meth:`~gsrc_mav.model.kinematics.Uav.advance` flies it, budgets spent on the way (and VA-QOM's re-ranking at
each) included. Arrivals later than the TTI wait in their command's slot for the next pass that reaches them, so
(K_max - 1) T_rep + t_CC > T spills into the next TTI as it does in the event engine.

Same seed, same numbers (docs/design.md §3): the draws are addressed by (run stream, command, repetition), the
floating-point operations that feed the UAV's state are the event engine's, in its order, and where the two
engines' libraries round differently (numpy's SIMD transcendental functions against ``math``'s; a batched
Q-network forward against a single one) the values that decide anything are taken from the scalar functions, or
recomputed with them where a decision lies within rounding of a tie. The per-run MSE, transmissions, losses and
start-of-execution AoI equal the event engine's (tests/test_array_engine.py checks it run by run).

Two backends run these equations on the same state arrays: numpy passes in lockstep over the runs (always
available), and the TTI compiled with Numba (:mod:`gsrc_mav.sim.array_numba`, the default where Numba imports), each
run's events in order; ``gsrc-mav bench sim`` measures them against the event engine.

A fleet's vehicle (docs/design.md §3, "A fleet") is a batch of its own: its streams, its trajectory, and under
round-robin TTIs that carry no command for it (``ttis``), where it only flies and its queue re-ranks.

A scheme's generator runs as arrays when it offers ``commands(i, t_gen, p_prev, targets)`` (the built-in
planned, feedback and dqn generators do; one that sets ``uses_queue`` also gets ``queue``, the displacement each
run's receiver queue still holds, as the event engine passes it to ``command``); any other generator, or a channel
that is not the scenario's :class:`~gsrc_mav.model.channel.A2GChannel`, runs on the event engine instead
(:func:`simulate_runs` says so).
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..model.channel import SPEED_OF_LIGHT, A2GChannel
from ..model.draws import stream_keys, transmission_draws
from ..model.fleet import served, vehicle_target
from ..model.generators import make_generator
from ..model.queues import TIME_EPS, queued_displacement, semantic_information, voi
from ..model.scenario import Scenario, SchemeSpec
from ..model.trajectories import TargetTrajectory, build_trajectory
from .simulator import queue_argument

ENGINES = ("auto", "array", "event")
# The receiver queues the array engine runs; a scheme with another (e.g. "hold") runs in the event engine.
ARRAY_QUEUES = ("latest", "vaqom")
# Runs per batch: the draws, the queue and the track of one batch stay within tens of MB (issue 10: 10 000 runs
# in one call under 2 GB).
DEFAULT_CHUNK = 1000
# Fields of a queued command in the packed queue array.
_GEN, _REM, _STARTED, _VEL, _PGEN, _FIELDS = 0, 1, 2, slice(3, 6), slice(6, 9), 9


@dataclass
class ArrayResults:
    """Per-run outcomes of one batch, the fields of :class:`~gsrc_mav.sim.simulator.EpisodeResult` as arrays."""

    mse: np.ndarray             # (R,) Eq. 9
    commands: np.ndarray        # (R,) commands generated
    transmissions: np.ndarray   # (R,) repetitions sent
    lost: np.ndarray            # (R,) commands never decoded
    aoi_at_start: list[np.ndarray] = field(repr=False)  # per run, AoI of each command when it began executing
    # (R, N_TTI * N_M): ||p(t) - g(t)||^2 at Eq. 9's samples in sample_times' order (record_errors); else None.
    errors: np.ndarray | None = field(default=None, repr=False)

    def runs(self) -> list[RunResult]:
        return [RunResult(float(self.mse[r]), int(self.commands[r]), int(self.transmissions[r]),
                          int(self.lost[r]), self.aoi_at_start[r].tolist()) for r in range(len(self.mse))]


@dataclass
class RunResult:
    """One run's outcome as :func:`~gsrc_mav.model.metrics.summarise` reads it (the event engine's
    ``EpisodeResult`` without the track)."""

    mse: float
    commands: int
    transmissions: int
    lost: int
    aoi_at_start: list[float]


class ArrayEpisodes:
    """R runs of one scheme, stepped together one TTI at a time: the batch twin of ``Episode``.

    ``ArrayEpisodes(sc, scheme, streams, targets=None, channel=None, backend="auto", record_errors=False,
    ttis=None)``

    - ``streams``: uint64 array (R,), run r's draw stream (``stream_keys(seed, runs)`` gives the simulator's).
    - ``targets``: ``None`` (the scenario's trajectory), one :class:`TargetTrajectory` shared by all runs, or
      per-run waypoints, an array (R, N_TTI + 1, 3) (e.g. a fresh ``random`` trajectory per run for training).
    - ``.runs`` R; ``.i`` TTIs completed (the same for every run); ``.done``; ``.n_tti``; ``.tti``.
    - ``.positions``: (R, 3), p_i of every run, as the ideal uplink reports it (a copy).
    - ``.waypoints``: (R, N_TTI + 1, 3) view of every run's g_0..g_N (shared rows when the target is shared).
    - ``.run_tti(velocities)``: velocities (R, 3) (or (3,) for all) are m_i, generated at t_{i-1}; runs TTI i and
      returns p_i, (R, 3). In a TTI that ``ttis`` gives no command, nothing is sent (velocities may be None).
    - ``.run_episodes(velocities)``: every TTI at once for commands known in advance (an open-loop generator),
      velocities (N_TTI, R or 1, 3).
    - ``.finish()``: flies every run to N_TTI T and scores it: :class:`ArrayResults`.
    - ``backend``: ``numba`` (the TTI compiled, :mod:`gsrc_mav.sim.array_numba`), ``numpy`` (lockstep passes over
      the runs), or ``auto`` (numba where it imports). Both hold the same state and give the same numbers.
    - ``record_errors``: also keep each run's squared error at every Eq. 9 sample (``ArrayResults.errors``), the
      event engine's ``squared_errors`` of its track; off, nothing is stored.
    - ``ttis``: bool (N_TTI + 1,), indexed by i, the TTIs that carry a command (``fleet.served``: a fleet's
      round-robin); None, every TTI. ``.sends(i)`` reads it.
    """

    def __init__(self, sc: Scenario, scheme: SchemeSpec, streams, targets=None, channel: A2GChannel | None = None,
                 backend: str = "auto", record_errors: bool = False, ttis=None):
        self.sc = sc
        self.backend = _backend(backend)
        self.scheme = scheme
        self.streams = np.asarray(streams, dtype=np.uint64).reshape(-1)
        R = self.runs = len(self.streams)
        if R < 1:
            raise ValueError("ArrayEpisodes needs at least one run")
        if sc.link.trace is not None:
            raise ValueError("link.trace is replayed by the event engine only")
        if targets is None:
            targets = build_trajectory(sc)
        if isinstance(targets, TargetTrajectory):
            self._shared_target: TargetTrajectory | None = targets
            wp = np.broadcast_to(targets.waypoints, (R, *targets.waypoints.shape))
        else:
            wp = np.asarray(targets, dtype=float)
            if wp.ndim != 3 or wp.shape[0] != R or wp.shape[2] != 3 or wp.shape[1] < 2:
                raise ValueError(f"targets: expected waypoints of shape ({R}, N_TTI + 1, 3), got {wp.shape}")
            self._shared_target = None
        self.waypoints = wp
        self.tti = sc.timing.tti
        self.n_tti = wp.shape[1] - 1
        ttis = np.arange(self.n_tti + 1) >= 1 if ttis is None else np.asarray(ttis, bool)
        if ttis.shape != (self.n_tti + 1,):
            raise ValueError(f"ttis: expected {self.n_tti + 1} flags (TTIs 0..N_TTI), got shape {ttis.shape}")
        self._ttis = ttis
        # The compiled TTI reads the schedule as newest[i], the latest TTI <= i that carries a command (i itself
        # where TTI i does): whether a slot it reuses held a command, and whose p(t_gen) may wait for a breakpoint.
        self._newest = np.maximum.accumulate(np.where(ttis, np.arange(self.n_tti + 1), 0))
        self.channel = channel if channel is not None else A2GChannel(sc.channel)
        self.k_max = sc.k_max_of(scheme)
        self.t_rep = sc.link.t_rep
        self.vaqom = scheme.queue == "vaqom"
        if scheme.queue not in ARRAY_QUEUES:
            raise ValueError(f"the array engine runs the latest and vaqom queues, not {scheme.queue!r}")
        # TUCF's command always runs for T (queues.QUEUES); VA-QOM's budget is the scenario's reading.
        budget = sc.queue.budget if self.vaqom else True
        self._budget = self.tti if budget else math.inf
        q = self._q = sc.queue.q_max if self.vaqom else 1
        self.i = 0
        # Eq. 9 accumulates as the UAV flies: each straight piece of the track adds its samples' squared errors.
        self._h = self.tti / sc.timing.n_m
        self._sq_sum = np.zeros(R)
        self._n_samples = np.zeros(R)
        # Each sample's own squared error where recorded (NaN until scored: a sample missed would show); (0, 0)
        # keeps the compiled TTI's one signature when not.
        self._errors = np.full((R, self.n_tti * sc.timing.n_m) if record_errors else (0, 0), math.nan)
        self._t0 = 0.0
        self._g0 = self._u = None

        # The UAV: time, position, and the last breakpoint of its piecewise-linear track.
        self.t = np.zeros(R)
        self.p = np.array(wp[:, 0, :], dtype=float)
        self._bp_t = self.t.copy()
        self._bp_p = self.p.copy()
        self._aoi_rows: list[np.ndarray] = []
        self._aoi_vals: list[np.ndarray] = []

        # The receiver queue: q_n[r] entries ranked in columns 0..q_n-1 (head first) of one packed array, so a
        # re-rank or a spent head moves every field with one gather; one spare column takes an arrival before the
        # trim to Q_max.
        self.q = np.zeros((R, q + 1, _FIELDS))
        self.q_n = np.zeros(R, np.int64)

        # Commands in flight, in a ring of W slots (command i in slot i % W): W covers the longest a command can
        # stay in flight, (K_max - 1) T_rep + the largest decodable t_CC.
        tt = self.channel.transmission_time
        t_cc_max = 8.0 * tt.n_cc_bytes / (tt.bandwidth_hz * math.log2(1.0 + self.channel.decoder.gamma_th))
        span = ((self.k_max - 1) * self.t_rep + t_cc_max) / self.tti
        W = self._w = int(min(self.n_tti + 1, math.floor(span) + 2 if math.isfinite(span) else self.n_tti + 1))
        self.c_live = np.zeros(W, bool)
        self.c_i = np.zeros(W, np.int64)
        self.c_gen = np.zeros(W)
        self.c_vel = np.zeros((R, W, 3))
        self.c_pgen = np.zeros((R, W, 3))
        self.c_sent = np.zeros((R, W), np.int64)
        self.c_arrival = np.full((R, W), math.inf)     # t_i^A so far
        self.c_next = np.full((R, W), math.inf)        # time of the slot's next event
        self.c_is_send = np.zeros((R, W), bool)        # that event is a repetition (else the arrival)
        self._pending = np.zeros(R, bool)              # p(t_gen) of the newest command waits for the next breakpoint
        self._pend_t = np.zeros(R)
        self._pend_p = np.zeros((R, 3))

        self._aoi_buf = np.zeros((R, self.n_tti))      # the compiled TTI's record of aoi_at_start
        self._aoi_n = np.zeros(R, np.int64)
        self.transmissions = np.zeros(R, np.int64)
        self.lost = np.zeros(R, np.int64)
        self.u_los, self.fading = transmission_draws(self.streams, self.n_tti, self.k_max)
        self._rows = np.arange(R)

        ch = self.channel
        self._bs = np.asarray(ch.bs, float)
        self._excess = (ch.excess_loss(True), ch.excess_loss(False))

    # ---- the stepping API ----------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.i >= self.n_tti

    @property
    def positions(self) -> np.ndarray:
        return self.p.copy()

    def queued_displacement(self) -> np.ndarray:
        """Episode.queued_displacement of every run, (R, 3), from the packed queue (either backend's: both hold
        the same state between TTIs)."""
        width = int(self.q_n.max())
        return queued_displacement(self.q[:, :width, _VEL], self.q[:, :width, _REM], self.q_n)

    def sends(self, i: int) -> bool:
        """Whether TTI i carries a command (``ttis``)."""
        return bool(self._ttis[i])

    def run_tti(self, velocities) -> np.ndarray:
        """TTI i = self.i + 1 for every run: m_i = ``velocities`` generated at t_{i-1}; returns p_i, (R, 3)."""
        if self.done:
            raise RuntimeError("run_tti() after the last TTI")
        R = self.runs
        i = self.i + 1
        sends = self.sends(i)
        vel = np.broadcast_to(np.asarray(velocities, dtype=float), (R, 3)) if sends else np.zeros((R, 3))
        t0 = (i - 1) * self.tti
        t1 = i * self.tti
        if self.backend == "numba":
            self._run_tti_compiled(i, t0, t1, np.ascontiguousarray(vel))
            self.i = i
            return self.p.copy()
        everyone = self._rows
        self._advance(everyone, np.full(R, t0))
        self._set_target_piece(i, t0)
        if self.vaqom:
            self._note_head(self._rerank(everyone, self.t))
        if sends:
            self._new_command(i, t0, vel)
        else:
            self._no_command(i)

        W = self._w
        order = np.array([(i - W + 1 + j) % W for j in range(W)])   # slots oldest first: scheduling order
        live = everyone
        while live.size:
            nxt = self.c_next[live][:, order] if W > 1 else self.c_next[live]
            j = nxt.argmin(axis=1)
            te = nxt[np.arange(len(live)), j]
            has = te < t1
            if not has.all():
                live, j, te = live[has], j[has], te[has]
                if live.size == 0:
                    break
            self._advance(live, te)
            slots = order[j]
            send = self.c_is_send[live, slots]
            if send.any():
                self._send(live[send], slots[send], te[send])
            if not send.all():
                arrive = ~send
                self._arrive(live[arrive], slots[arrive], te[arrive])
        self._advance(everyone, np.full(R, t1))
        self.i = i
        return self.p.copy()

    def _kernel_args(self) -> tuple:
        return (self.vaqom, self.tti, self._q, self._budget, self.k_max, self.t_rep, self._newest)

    def _state_args(self) -> tuple:
        ch = self.channel
        return (self.t, self.p, self.q, self.q_n, self._bp_t, self._pending, self._pend_t, self._pend_p,
                self.c_i, self.c_gen, self.c_vel, self.c_pgen, self.c_sent, self.c_arrival, self.c_next,
                self.c_is_send, self.u_los, self.fading, self.transmissions, self.lost,
                self._h, self._sq_sum, self._n_samples, self._errors, self._aoi_buf, self._aoi_n,
                self._bs, ch.los_probability.a, ch.los_probability.b, ch.path_loss.carrier_hz, ch.path_loss.alpha,
                ch._p_over_n, self._excess[0], self._excess[1], ch.decoder.gamma_th,
                8.0 * ch.transmission_time.n_cc_bytes, ch.transmission_time.bandwidth_hz)

    def _run_tti_compiled(self, i: int, t0: float, t1: float, vel: np.ndarray) -> None:
        from . import array_numba

        self.c_live[i % self._w] = self.sends(i)
        self._set_target_piece(i, t0)
        array_numba.run_block(i, vel[None], np.ascontiguousarray(self._g0)[None],
                              np.ascontiguousarray(self._u)[None], *self._kernel_args(), *self._state_args())

    def run_episodes(self, velocities) -> None:
        """Every remaining TTI at once, for commands known in advance (an open-loop generator): velocities
        (N_TTI, R, 3), (N_TTI, 1, 3) or (N_TTI, 3). Compiled, each run's episode runs start to end in cache."""
        vel = np.asarray(velocities, dtype=float)
        if vel.ndim == 2:
            vel = vel[:, None, :]
        if self.i != 0 or vel.shape[0] != self.n_tti or vel.shape[1] not in (1, self.runs):
            raise ValueError(f"run_episodes: expected velocities ({self.n_tti}, {self.runs} or 1, 3) from TTI 1")
        if self.backend != "numba":
            for i in range(1, self.n_tti + 1):
                self.run_tti(vel[i - 1])
            return
        from . import array_numba

        wp = self.waypoints if self._shared_target is None else self._shared_target.waypoints[None]
        g0 = np.ascontiguousarray(wp[:, :-1].transpose(1, 0, 2))
        u = np.ascontiguousarray(((wp[:, 1:] - wp[:, :-1]) / self.tti).transpose(1, 0, 2))
        array_numba.run_block(1, np.ascontiguousarray(vel), g0, u, *self._kernel_args(), *self._state_args())
        for i in range(max(1, self.n_tti - self._w + 1), self.n_tti + 1):    # the commands the slots hold now
            self.c_live[i % self._w] = self.sends(i)
        self.i = self.n_tti

    def finish(self) -> ArrayResults:
        """Close every run at t = N_TTI T and score it (Eq. 9)."""
        t_end = self.n_tti * self.tti
        self._advance(self._rows, np.full(self.runs, t_end))
        expected = self.i * self.sc.timing.n_m
        if not np.all(self._n_samples == expected):
            raise AssertionError(f"Eq. 9 counted {self._n_samples.min():g}..{self._n_samples.max():g} samples, not "
                                 f"{expected}")
        lost = self.lost + np.isinf(self.c_arrival[:, self.c_live]).sum(axis=1)
        if self.backend == "numba":
            aoi = [self._aoi_buf[r, :n].copy() for r, n in enumerate(self._aoi_n.tolist())]
        elif self._aoi_rows:
            rows = np.concatenate(self._aoi_rows)
            vals = np.concatenate(self._aoi_vals)
            order = np.argsort(rows, kind="stable")
            counts = np.bincount(rows, minlength=self.runs)
            aoi = np.split(vals[order], np.cumsum(counts)[:-1])
        else:
            aoi = [np.zeros(0) for _ in range(self.runs)]
        commands = int(self._ttis[1:self.i + 1].sum())
        return ArrayResults(self._sq_sum / max(expected, 1), np.full(self.runs, commands), self.transmissions.copy(),
                            lost, aoi, self._errors if self._errors.shape[1] else None)

    # ---- commands and the link (Alg. 3) --------------------------------------------------------------------
    def _new_command(self, i: int, t0: float, vel: np.ndarray) -> None:
        s = i % self._w
        if self.c_live[s]:
            self.lost += np.isinf(self.c_arrival[:, s])
        self.c_live[s] = True
        self.c_i[s] = i
        self.c_gen[s] = t0
        self.c_vel[:, s] = vel
        # p(t_gen) as the track reads it (Track.position_at): the breakpoint at t_gen, or, where the last one fell
        # within TIME_EPS before it, the interpolation towards the next breakpoint, known after the next move.
        self.c_pgen[:, s] = self._bp_p
        self._pending = self._bp_t < t0
        if self._pending.any():
            self._pend_t = self._bp_t.copy()
            self._pend_p = self._bp_p.copy()
        self._pend_slot = s
        self.c_sent[:, s] = 0
        self.c_arrival[:, s] = math.inf
        self.c_next[:, s] = t0
        self.c_is_send[:, s] = True

    def _no_command(self, i: int) -> None:
        """TTI i carries no command: its slot's previous command (i - W, long settled) is scored and freed."""
        s = i % self._w
        if self.c_live[s]:
            self.lost += np.isinf(self.c_arrival[:, s])
        self.c_live[s] = False
        self.c_next[:, s] = math.inf
        self.c_is_send[:, s] = False

    def _send(self, rows: np.ndarray, slots: np.ndarray, t: np.ndarray) -> None:
        """The next repetition of each row's command, at ``t`` with the UAV where it is now."""
        k = self.c_sent[rows, slots]
        i = self.c_i[slots]
        decoded, t_cc = self._transmit(self.p[rows], self.u_los[rows, i - 1, k], self.fading[rows, i - 1, k])
        t_arr = np.where(decoded, t + t_cc, math.inf)
        arrival = np.minimum(self.c_arrival[rows, slots], t_arr)
        k = k + 1
        self.c_sent[rows, slots] = k
        self.c_arrival[rows, slots] = arrival
        self.transmissions[rows] += 1
        t_next = self.c_gen[slots] + k * self.t_rep        # RepetitionState.next_send_time
        again = (k < self.k_max) & (t_next < arrival)
        self.c_next[rows, slots] = np.where(again, t_next, arrival)
        self.c_is_send[rows, slots] = again

    def _transmit(self, p: np.ndarray, u_los: np.ndarray, fading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A2GChannel.transmit over rows (Eqs. 1-5). The LoS decision may use numpy's functions (a threshold on
        a continuous draw); the SNR and t_CC, which move the UAV's state, use the scalar ones, bit for bit."""
        ch = self.channel
        dx = p[:, 0] - self._bs[0]
        dy = p[:, 1] - self._bs[1]
        dz = p[:, 2] - self._bs[2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = np.where(d > 0.0, np.degrees(np.arcsin(np.clip(dz / d, -1.0, 1.0))), 90.0)
        lp = ch.los_probability
        los = u_los < 1.0 / (1.0 + lp.a * np.exp(-lp.b * (theta - lp.a)))
        fs = ch.path_loss
        base = 4.0 * math.pi * np.maximum(d, 1e-3) * fs.carrier_hz / SPEED_OF_LIGHT
        alpha = fs.alpha
        path_loss = np.array([b ** alpha for b in base.tolist()])
        snr = ch._p_over_n * fading / (path_loss * np.where(los, *self._excess))
        decoded = snr > ch.decoder.gamma_th
        t_cc = np.full(len(p), math.inf)
        if decoded.any():
            tt = ch.transmission_time
            log2 = math.log2
            t_cc[decoded] = 8.0 * tt.n_cc_bytes / (tt.bandwidth_hz * np.array(
                [log2(x) for x in (1.0 + snr[decoded]).tolist()]))
        return decoded, t_cc

    def _arrive(self, rows: np.ndarray, slots: np.ndarray, t: np.ndarray) -> None:
        """The earliest decoded copy of each row's command enters the receiver queue."""
        self.c_next[rows, slots] = math.inf
        self.c_is_send[rows, slots] = False
        if self.vaqom:
            col = self.q_n[rows]
            self.q_n[rows] = col + 1
        else:   # TUCF: the new command replaces the executing one
            col = 0
            self.q_n[rows] = 1
        e = self.q[rows, col]
        e[:, _GEN] = self.c_gen[slots]
        e[:, _REM] = self._budget
        e[:, _STARTED] = 0.0
        e[:, _VEL] = self.c_vel[rows, slots]
        e[:, _PGEN] = self.c_pgen[rows, slots]
        self.q[rows, col] = e
        if self.vaqom:
            self._rerank(rows, t)
        self._note_head(rows)

    # ---- the UAV (kinematics.Uav) ----------------------------------------------------------------------------
    def _advance(self, rows: np.ndarray, t_target: np.ndarray) -> None:
        """Fly runs ``rows`` to ``t_target`` (those already there stay); a head spent on the way leaves the queue
        there and the queue re-ranks, and the run flies on with the next head."""
        short = self.t[rows] < t_target - TIME_EPS
        go, tt = rows[short], t_target[short]
        while go.size:
            t = self.t[go]
            head = self.q[go, 0]
            rem = head[:, _REM]
            has = self.q_n[go] > 0
            t_stop = np.where(has, np.minimum(tt, t + rem), tt)
            dt = t_stop - t
            moving = has & (dt > 0)
            v = head[:, _VEL] * moving[:, None]          # hovering rows add 0.0: p unchanged, bit for bit
            p = self.p[go]
            self._score(go, t, p, t_stop, v)
            p = p + v * dt[:, None]
            self.p[go] = p
            rem = np.where(moving, rem - dt, rem)         # an infinite budget stays infinite
            self.q[go, 0, _REM] = rem
            self.t[go] = t_stop
            self._bp_t[go] = t_stop
            self._bp_p[go] = p
            if self._pending.any():
                self._resolve_pgen(go)
            # Uav._spent: within TIME_EPS, or below the clock's resolution at t_stop (far from t = 0).
            spent = (moving & (rem <= TIME_EPS)) | (has & (t_stop + rem <= t_stop))
            if spent.any():
                sr = go[spent]
                self.q[sr, :-1] = self.q[sr, 1:]
                self.q_n[sr] -= 1
                if self.vaqom:
                    self._rerank(sr, t_stop[spent])
                self._note_head(sr)
                more = t_stop < tt - TIME_EPS
                go, tt = go[more], tt[more]
            else:
                break
        # Within TIME_EPS of the target the UAV is taken to be there without moving (Uav.advance).
        t = self.t[rows]
        jump = t_target > t
        if jump.any():
            jr = rows[jump]
            self._score(jr, t[jump], self.p[jr], t_target[jump], np.zeros((len(jr), 3)))
            self.t[jr] = t_target[jump]

    def _set_target_piece(self, i: int, t0: float) -> None:
        """g(t) = g_{i-1} + u (t - t0) on TTI i, u = (g_i - g_{i-1}) / T."""
        wp = self.waypoints if self._shared_target is None else self._shared_target.waypoints[None]
        self._t0 = t0
        self._g0 = wp[:, i - 1]
        self._u = (wp[:, i] - wp[:, i - 1]) / self.tti

    def _score(self, rows: np.ndarray, ta: np.ndarray, pa: np.ndarray, tb: np.ndarray, v: np.ndarray) -> None:
        """Add the Eq. 9 samples t0 + j T / N_M in (ta, tb] of runs ``rows``, flown straight at ``v`` from
        ``pa``: with the error e(t) = e_a + (v - u)(t - t_a), in closed form over the samples the piece holds."""
        h, t0 = self._h, self._t0
        ja = np.floor((ta - t0) / h + 1e-7)
        n = np.maximum(np.floor((tb - t0) / h + 1e-7) - ja, 0.0)
        if not np.any(n > 0):
            return
        c = t0 + ja * h - ta                     # the first sample lies at t_a + c + h
        m1 = n * (n + 1) / 2
        s1 = n * c + h * m1
        s2 = n * c * c + 2 * c * h * m1 + h * h * n * (n + 1) * (2 * n + 1) / 6
        g0, u = (self._g0, self._u) if self._shared_target is not None else (self._g0[rows], self._u[rows])
        e = pa - (g0 + u * (ta - t0)[:, None])
        w = v - u
        self._sq_sum[rows] += (n * np.einsum("rj,rj->r", e, e) + 2 * s1 * np.einsum("rj,rj->r", e, w)
                               + s2 * np.einsum("rj,rj->r", w, w))
        self._n_samples[rows] += n
        if self._errors.shape[1]:
            self._record(rows, ja, n, c, e, w)

    def _record(self, rows, ja, n, c, e, w) -> None:
        """Each sample's squared error of the pieces :meth:`_score` summed: sample ja + k of a row (k = 1..n, at
        t_a + c + k h) is sample_times' index round(t0 / h) + ja + k - 1."""
        h = self._h
        n = n.astype(np.int64)
        piece = np.repeat(np.arange(len(rows)), n)
        k = np.arange(len(piece)) - np.repeat(np.cumsum(n) - n, n) + 1
        col = round(self._t0 / h) + ja.astype(np.int64)[piece] + k - 1
        inside = (col >= 0) & (col < self._errors.shape[1])    # the samples array_numba._score keeps too
        piece, k, col = piece[inside], k[inside], col[inside]
        d = e[piece] + w[piece] * (c[piece] + k * h)[:, None]
        self._errors[rows[piece], col] = np.einsum("rj,rj->r", d, d)

    def _resolve_pgen(self, moved: np.ndarray) -> None:
        rows = moved[self._pending[moved]]
        if rows.size == 0:
            return
        s = self._pend_slot
        ta, pa = self._pend_t[rows], self._pend_p[rows]
        w = (self.c_gen[s] - ta) / (self.t[rows] - ta)
        self.c_pgen[rows, s] = pa + w[:, None] * (self.p[rows] - pa)
        self._pending[rows] = False

    def _note_head(self, rows: np.ndarray) -> None:
        """The AoI a head has when it first begins executing (Uav._note_head)."""
        head = self.q[rows, 0]
        new = (self.q_n[rows] > 0) & (head[:, _STARTED] == 0.0)
        if new.any():
            r = rows[new]
            self.q[r, 0, _STARTED] = 1.0
            self._aoi_rows.append(r)
            self._aoi_vals.append(self.t[r] - head[new, _GEN])

    # ---- VA-QOM (Alg. 4) -----------------------------------------------------------------------------------
    def _rerank(self, rows: np.ndarray, t: np.ndarray) -> np.ndarray:
        """VaqomQueue.rerank over rows at times ``t``: AoI (17), l* (18), g_hat (19), i^E (15), p_hat (20-21),
        VoI (16), SI (22); sort by SI descending, ties by smaller AoI; trim to Q_max. A queue of one has nothing
        to rank. Returns the rows ranked (whose head may have changed)."""
        n_q = self.q_n[rows]
        some = n_q > 1
        if not some.all():
            rows, t, n_q = rows[some], t[some], n_q[some]
            if rows.size == 0:
                return rows
        width = int(n_q.max())
        T = self.tti
        ar = np.arange(len(rows))
        q = self.q[rows, :width]
        valid = np.arange(width)[None, :] < n_q[:, None]
        gen = q[..., _GEN]
        vel = q[..., _VEL]
        aoi = t[:, None] - gen
        fresh_idx = np.where(valid, aoi, math.inf).argmin(axis=1)
        g_hat = q[ar, fresh_idx, _PGEN] + T * vel[ar, fresh_idx]
        horizon = (np.floor(t / T + 1e-9) + 1.0) * T - t
        p_hat = self.p[rows][:, None, :] + vel * horizon[:, None, None]
        d = p_hat - g_hat[:, None, :]
        v = -np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
        fresh = aoi < T - TIME_EPS
        si = np.where(valid, np.where(fresh, 1.0, np.exp(v)), -1.0)
        # numpy's exp and this sqrt round differently from math.exp and np.linalg.norm by an ulp; where two ranked
        # neighbours lie that close (and are not the same numbers), the row is ranked with the scalar functions.
        tol = 4e-15 * (1.0 + np.abs(np.where(valid, v, 0.0)).max(axis=1))
        if width == 2:      # the common case, without a sort: every row holds exactly two
            s0, s1 = si[:, 0], si[:, 1]
            swap = (s1 > s0) | ((s1 == s0) & (aoi[:, 1] < aoi[:, 0]))
            close = np.abs(s0 - s1) <= tol * np.maximum(np.maximum(s0, s1), 1e-300)
            if close.any():
                close &= ~np.all(d[:, 0] == d[:, 1], axis=1)
                for r in np.flatnonzero(close).tolist():
                    swap[r] = self._rank_scalar(valid[r], aoi[r], p_hat[r], g_hat[r])[0] == 1
            if swap.any():
                sw = rows[swap]
                self.q[sw, :2] = self.q[sw, 1::-1]
        else:
            order = np.lexsort((aoi, -si), axis=1)
            s_sorted = np.take_along_axis(si, order, axis=1)
            both = s_sorted[:, 1:] >= 0.0
            close = both & (s_sorted[:, :-1] - s_sorted[:, 1:]
                            <= tol[:, None] * np.maximum(s_sorted[:, :-1], 1e-300))
            if close.any():
                d_sorted = d[ar[:, None], order]
                same = np.all(d_sorted[:, 1:] == d_sorted[:, :-1], axis=2)
                for r in np.flatnonzero((close & ~same).any(axis=1)).tolist():
                    order[r] = self._rank_scalar(valid[r], aoi[r], p_hat[r], g_hat[r])
            moved = np.any(order != np.arange(width), axis=1)
            if moved.any():
                self.q[rows[moved], :width] = q[ar[moved][:, None], order[moved]]
        # Trim beyond Q_max (the lowest SI leaves).
        self.q_n[rows] = np.minimum(n_q, self._q)
        return rows

    def _rank_scalar(self, valid, aoi, p_hat, g_hat) -> np.ndarray:
        T = self.tti
        idx = np.flatnonzero(valid).tolist()
        keys = {l: (-semantic_information(float(aoi[l]), voi(p_hat[l], g_hat), T), float(aoi[l])) for l in idx}
        ranked = sorted(idx, key=keys.__getitem__)
        return np.array(ranked + [l for l in range(len(valid)) if l not in keys])

BACKENDS = ("auto", "numba", "numpy")


@functools.cache
def numba_missing() -> str | None:
    """Why the compiled TTI cannot run here, or None where it can. Numba is a dependency, but a platform without
    its wheel (or a Python newer than it supports) installs or imports without it."""
    try:
        from . import array_numba  # noqa: F401
    except ImportError as e:
        return f"the compiled TTI does not import ({e})"
    return None


def numba_available() -> bool:
    return numba_missing() is None


def backend_choice() -> tuple[str, str]:
    """(backend ``auto`` runs, why): the compiled TTI unless GSRC_MAV_NUMPY is set or Numba does not import."""
    import os

    if os.environ.get("GSRC_MAV_NUMPY"):
        return "numpy", "GSRC_MAV_NUMPY is set"
    missing = numba_missing()
    if missing:
        return "numpy", missing
    import numba

    return "numba", f"the TTI compiled by Numba {numba.__version__}"


@functools.cache
def _notice_fallback(why: str) -> None:
    """Once per process: the numpy passes run where the compiled TTI was expected."""
    print(f"gsrc-mav: {why}; the array engine runs its numpy passes (the same numbers, slower)", file=sys.stderr)


def _backend(name: str) -> str:
    """``auto``: the compiled TTI where Numba imports (and GSRC_MAV_NUMPY is not set), else numpy passes."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known: {', '.join(BACKENDS)}")
    if name == "auto":
        chosen, why = backend_choice()
        if chosen == "numpy" and numba_missing():
            _notice_fallback(why)
        return chosen
    if name == "numba" and not numba_available():
        raise ValueError(f"backend numba: {numba_missing()}; pip install 'numba>=0.60'")
    return name


# ---- Monte Carlo over the engine ---------------------------------------------------------------------------

def array_generator(generator) -> bool:
    """Whether a generator can run over arrays of runs (it offers ``commands(i, t_gen, p_prev, targets)``)."""
    return callable(getattr(generator, "commands", None))


def run_array(sc: Scenario, scheme: SchemeSpec, streams, generator, targets=None,
              channel: A2GChannel | None = None, backend: str = "auto", record_errors: bool = False,
              ttis=None) -> ArrayResults:
    """One batch: every run of ``streams`` through ``scheme``, ``generator.commands`` producing m_i of all runs
    at every TTI start (``ttis``: only those of the TTIs that carry one); ``record_errors``: with each run's
    squared error at Eq. 9's samples (``.errors``)."""
    eps = ArrayEpisodes(sc, scheme, streams, targets, channel, backend, record_errors, ttis)
    wp = None if eps._shared_target is not None else eps.waypoints
    generator.reset()
    if getattr(generator, "uses_position", True) is False:
        # Open loop (TUCF's planned commands): m_1..m_N do not wait for the UAV's reports.
        eps.run_episodes(np.stack([np.broadcast_to(generator.commands(i, (i - 1) * eps.tti, eps.p, wp),
                                                   (len(eps.p) if wp is not None else 1, 3))
                                   for i in range(1, eps.n_tti + 1)]))
    while not eps.done:
        i = eps.i + 1
        eps.run_tti(generator.commands(i, (i - 1) * eps.tti, eps.p, wp, **queue_argument(generator, eps))
                    if eps.sends(i) else None)
    return eps.finish()


def run_array_batches(sc: Scenario, scheme: SchemeSpec, streams, generator, targets=None,
                      channel: A2GChannel | None = None, backend: str = "auto", record_errors: bool = False,
                      chunk: int = DEFAULT_CHUNK, ttis=None) -> Iterator[ArrayResults]:
    """:func:`run_array` over ``streams`` in batches of ``chunk`` runs (the memory bound of one batch), in order."""
    step = max(1, chunk)
    for lo in range(0, len(streams), step):
        yield run_array(sc, scheme, streams[lo:lo + step], generator, targets, channel, backend, record_errors,
                        ttis)


def choose_engine(engine: str, generator, channel, queue: str | None = None,
                  trace: str | None = None) -> tuple[str, str]:
    """(engine to run, why): ``auto`` takes the array engine where it applies (``queue``: the scheme's; ``trace``:
    the scenario's link.trace)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if engine == "event":
        return "event", "asked for"
    if trace is not None:
        return "event", "link.trace is replayed by the event engine only"
    if queue is not None and queue not in ARRAY_QUEUES:
        return "event", f"the {queue!r} queue is not one the array engine runs ({', '.join(ARRAY_QUEUES)})"
    if not array_generator(generator):
        return "event", f"generator {type(generator).__name__} has no batched commands()"
    if channel is not None and type(channel) is not A2GChannel:
        return "event", f"channel {type(channel).__name__} is not the scenario's A2G channel"
    return "array", "applies"


def simulate_runs(sc: Scenario, scheme_name: str, runs: int, seed: int, engine: str = "auto", *,
                  generator_kwargs: dict | None = None, progress: Callable[[int], None] | None = None,
                  channel=None, chunk: int = DEFAULT_CHUNK, backend: str = "auto",
                  on_fallback: Callable[[str], None] | None = None, vehicle: int = 0) -> Sequence:
    """Monte Carlo of one named scheme, as :func:`~gsrc_mav.sim.simulator.run_scheme`: run r on stream
    ``stream_key(seed, r)``. ``engine``: ``auto`` (array where it applies, else event; ``on_fallback(reason)``
    hears why), ``array`` or ``event``. Returns per-run results with ``mse``, ``commands``, ``transmissions``,
    ``lost`` and ``aoi_at_start`` (the event engine's also carry the track). ``backend`` picks the array
    engine's compiled TTI (``numba``) or its numpy passes (``numpy``); ``auto`` the first that imports.
    ``vehicle``: that vehicle of the scenario's fleet (its draws, trajectory and TTIs; model/fleet.py)."""
    from .simulator import run_scheme

    scheme = sc.scheme(scheme_name)
    target = vehicle_target(sc, build_trajectory(sc), vehicle)
    generator = make_generator(scheme.generator, sc, target, scheme=scheme, **(generator_kwargs or {}))
    chosen, why = choose_engine(engine, generator, channel, scheme.queue, sc.link.trace)
    if chosen == "event":
        if engine == "array":
            raise ValueError(f"the array engine cannot run scheme {scheme_name!r}: {why}")
        if engine == "auto" and on_fallback is not None:
            on_fallback(f"{scheme_name}: event engine ({why})")
        return run_scheme(sc, scheme_name, runs, seed, generator_kwargs=generator_kwargs, progress=progress,
                          channel=channel, vehicle=vehicle)
    out: list[RunResult] = []
    for batch in run_array_batches(sc, scheme, stream_keys(seed, runs, vehicle), generator, target, channel,
                                   backend, chunk=chunk, ttis=served(sc, vehicle, target.n_tti)):
        out.extend(batch.runs())
        if progress is not None:
            progress(len(out))
    return out


def simulate_fleet(sc: Scenario, scheme_name: str, runs: int, seed: int, engine: str = "auto", *,
                   progress: Callable[[int], None] | None = None,
                   on_fallback: Callable[[str], None] | None = None, **kwargs) -> list[Sequence]:
    """:func:`simulate_runs` of every vehicle of the scenario's fleet, each its own generator: ``[vehicle][run]``.
    ``progress`` hears the runs done over all vehicles; ``on_fallback`` once, for vehicle 0."""
    out = []
    for v in range(sc.fleet.vehicles):
        step = None if progress is None else (lambda n, v=v: progress(v * runs + n))
        out.append(simulate_runs(sc, scheme_name, runs, seed, engine, progress=step,
                                 on_fallback=on_fallback if v == 0 else None, vehicle=v, **kwargs))
    return out


__all__ = ["ArrayEpisodes", "ArrayResults", "RunResult", "run_array", "run_array_batches", "simulate_runs",
           "simulate_fleet", "choose_engine", "array_generator", "ENGINES", "DEFAULT_CHUNK"]
