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

A scheme's generator runs as arrays when it offers ``commands(i, t_gen, p_prev, targets)`` (the built-in
planned, feedback and dqn generators do); any other generator, or a channel that is not the scenario's
:class:`~gsrc_mav.model.channel.A2GChannel`, runs on the event engine instead (:func:`simulate_runs` says so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..model.channel import SPEED_OF_LIGHT, A2GChannel
from ..model.draws import stream_keys, transmission_draws
from ..model.generators import make_generator
from ..model.metrics import sample_times
from ..model.queues import TIME_EPS, semantic_information, voi
from ..model.scenario import Scenario, SchemeSpec
from ..model.trajectories import TargetTrajectory, build_trajectory

ENGINES = ("auto", "array", "event")
# Runs per batch: the draws, the queue and the track of one batch stay within tens of MB (issue 10: 10 000 runs
# in one call under 2 GB).
DEFAULT_CHUNK = 1000
_ULP = 2.0 ** -52


@dataclass
class ArrayResults:
    """Per-run outcomes of one batch, the fields of :class:`~gsrc_mav.sim.simulator.EpisodeResult` as arrays."""

    mse: np.ndarray             # (R,) Eq. 9
    commands: np.ndarray        # (R,) commands generated
    transmissions: np.ndarray   # (R,) repetitions sent
    lost: np.ndarray            # (R,) commands never decoded
    aoi_at_start: list[np.ndarray] = field(repr=False)  # per run, AoI of each command when it began executing

    def runs(self) -> list["RunResult"]:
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

    ``ArrayEpisodes(sc, scheme, streams, targets=None, channel=None)``

    - ``streams``: uint64 array (R,), run r's draw stream (``stream_keys(seed, runs)`` gives the simulator's).
    - ``targets``: ``None`` (the scenario's trajectory), one :class:`TargetTrajectory` shared by all runs, or
      per-run waypoints, an array (R, N_TTI + 1, 3) (e.g. a fresh ``random`` trajectory per run for training).
    - ``.runs`` R; ``.i`` TTIs completed (the same for every run); ``.done``; ``.n_tti``; ``.tti``.
    - ``.positions``: (R, 3), p_i of every run, as the ideal uplink reports it (a copy).
    - ``.waypoints``: (R, N_TTI + 1, 3) view of every run's g_0..g_N (shared rows when the target is shared).
    - ``.run_tti(velocities)``: velocities (R, 3) (or (3,) for all) are m_i, generated at t_{i-1}; runs TTI i and
      returns p_i, (R, 3).
    - ``.finish()``: flies every run to N_TTI T and scores it: :class:`ArrayResults`.
    """

    def __init__(self, sc: Scenario, scheme: SchemeSpec, streams, targets=None, channel: A2GChannel | None = None):
        self.sc = sc
        self.scheme = scheme
        self.streams = np.asarray(streams, dtype=np.uint64).reshape(-1)
        R = self.runs = len(self.streams)
        if R < 1:
            raise ValueError("ArrayEpisodes needs at least one run")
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
        self.channel = channel if channel is not None else A2GChannel(sc.channel)
        self.k_max = sc.k_max_of(scheme)
        self.t_rep = sc.link.t_rep
        self.vaqom = scheme.queue == "vaqom"
        if scheme.queue not in ("latest", "vaqom"):
            raise ValueError(f"the array engine runs the latest and vaqom queues, not {scheme.queue!r}")
        # TUCF's command always runs for T (queues.QUEUES); VA-QOM's budget is the scenario's reading.
        budget = sc.queue.budget if self.vaqom else True
        self._budget = self.tti if budget else math.inf
        q = self._q = sc.queue.q_max if self.vaqom else 1
        self.i = 0

        # The UAV: time, position, and the last breakpoint of its piecewise-linear track.
        self.t = np.zeros(R)
        self.p = np.array(wp[:, 0, :], dtype=float)
        self._track_t: list[np.ndarray] = [self.t]
        self._track_p: list[np.ndarray] = [self.p]
        self._bp_t = self.t
        self._bp_p = self.p
        self._aoi_rows: list[np.ndarray] = []
        self._aoi_vals: list[np.ndarray] = []

        # The receiver queue, ranked, head in column 0; one spare column takes an arrival before the trim.
        self.q_valid = np.zeros((R, q + 1), bool)
        self.q_gen = np.zeros((R, q + 1))
        self.q_vel = np.zeros((R, q + 1, 3))
        self.q_pgen = np.zeros((R, q + 1, 3))      # p(t_gen) of Eq. 19
        self.q_rem = np.zeros((R, q + 1))
        self.q_started = np.zeros((R, q + 1), bool)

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

    def run_tti(self, velocities) -> np.ndarray:
        """TTI i = self.i + 1 for every run: m_i = ``velocities`` generated at t_{i-1}; returns p_i, (R, 3)."""
        if self.done:
            raise RuntimeError("run_tti() after the last TTI")
        R = self.runs
        vel = np.broadcast_to(np.asarray(velocities, dtype=float), (R, 3))
        i = self.i + 1
        t0 = (i - 1) * self.tti
        t1 = i * self.tti
        everyone = self._rows
        self._advance(np.maximum(self.t, t0))
        if self.vaqom:
            self._rerank(everyone, self.t)
        self._note_head(everyone)
        self._new_command(i, t0, vel)

        W = self._w
        order = np.array([(i - W + 1 + j) % W for j in range(W)])   # slots oldest first: scheduling order
        while True:
            nxt = self.c_next[:, order]
            j = nxt.argmin(axis=1)
            te = nxt[everyone, j]
            act = te < t1
            if not act.any():
                break
            self._advance(np.where(act, te, self.t))
            rows = np.flatnonzero(act)
            slots = order[j[rows]]
            send = self.c_is_send[rows, slots]
            if send.any():
                self._send(rows[send], slots[send], te[rows[send]])
            if not send.all():
                arrive = ~send
                self._arrive(rows[arrive], slots[arrive], te[rows[arrive]])
        self._advance(np.maximum(self.t, t1))
        self.i = i
        return self.p.copy()

    def finish(self) -> ArrayResults:
        """Close every run at t = N_TTI T and score it (Eq. 9)."""
        t_end = self.n_tti * self.tti
        self._advance(np.maximum(self.t, t_end))
        lost = self.lost + np.isinf(self.c_arrival[:, self.c_live]).sum(axis=1)
        if self._aoi_rows:
            rows = np.concatenate(self._aoi_rows)
            vals = np.concatenate(self._aoi_vals)
            order = np.argsort(rows, kind="stable")
            counts = np.bincount(rows, minlength=self.runs)
            aoi = np.split(vals[order], np.cumsum(counts)[:-1])
        else:
            aoi = [np.zeros(0) for _ in range(self.runs)]
        return ArrayResults(self._mse(), np.full(self.runs, self.i), self.transmissions.copy(), lost, aoi)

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
        col = self._q if self.vaqom else 0
        self.q_valid[rows, col] = True
        self.q_gen[rows, col] = self.c_gen[slots]
        self.q_vel[rows, col] = self.c_vel[rows, slots]
        self.q_pgen[rows, col] = self.c_pgen[rows, slots]
        self.q_rem[rows, col] = self._budget
        self.q_started[rows, col] = False
        if self.vaqom:
            self._rerank(rows, t)
        self._note_head(rows)

    # ---- the UAV (kinematics.Uav) ----------------------------------------------------------------------------
    def _advance(self, t_target: np.ndarray) -> None:
        """Fly every run to ``t_target`` (rows already there stay); a head spent on the way leaves the queue."""
        while True:
            act = self.t < t_target - TIME_EPS
            if not act.any():
                break
            head = self.q_valid[:, 0] & act
            rem = self.q_rem[:, 0]
            t_stop = np.where(head, np.minimum(t_target, self.t + rem), t_target)
            dt = t_stop - self.t
            moving = head & (dt > 0)
            self.p = np.where(moving[:, None], self.p + self.q_vel[:, 0] * dt[:, None], self.p)
            self.q_rem[:, 0] = np.where(moving & np.isfinite(rem), rem - dt, rem)
            self.t = np.where(act, t_stop, self.t)
            self._bp_t, self._bp_p = self.t, self.p
            self._track_t.append(self.t)
            self._track_p.append(self.p)
            if self._pending.any():
                self._resolve_pgen(act & self._pending)
            spent = head & (self.q_rem[:, 0] <= TIME_EPS)
            if spent.any():
                rows = np.flatnonzero(spent)
                self._pop_head(rows)
                if self.vaqom:
                    self._rerank(rows, self.t[rows])
                self._note_head(rows)
        self.t = np.maximum(self.t, t_target)

    def _resolve_pgen(self, rows_mask: np.ndarray) -> None:
        rows = np.flatnonzero(rows_mask)
        if rows.size == 0:
            return
        s = self._pend_slot
        ta, pa = self._pend_t[rows], self._pend_p[rows]
        w = (self.c_gen[s] - ta) / (self.t[rows] - ta)
        self.c_pgen[rows, s] = pa + w[:, None] * (self.p[rows] - pa)
        self._pending = self._pending & ~rows_mask

    def _note_head(self, rows: np.ndarray) -> None:
        """The AoI a head has when it first begins executing (Uav._note_head)."""
        new = self.q_valid[rows, 0] & ~self.q_started[rows, 0]
        if new.any():
            r = rows[new]
            self.q_started[r, 0] = True
            self._aoi_rows.append(r)
            self._aoi_vals.append(self.t[r] - self.q_gen[r, 0])

    def _pop_head(self, rows: np.ndarray) -> None:
        for a in (self.q_valid, self.q_gen, self.q_vel, self.q_pgen, self.q_rem, self.q_started):
            a[rows, :-1] = a[rows, 1:]
        self.q_valid[rows, -1] = False

    # ---- VA-QOM (Alg. 4) -----------------------------------------------------------------------------------
    def _rerank(self, rows: np.ndarray, t: np.ndarray) -> None:
        """VaqomQueue.rerank over rows at times ``t``: AoI (17), l* (18), g_hat (19), i^E (15), p_hat (20-21),
        VoI (16), SI (22); sort by SI descending, ties by smaller AoI; trim to Q_max."""
        valid = self.q_valid[rows]
        some = valid.any(axis=1)
        if not some.all():
            rows, t, valid = rows[some], t[some], valid[some]
        if rows.size == 0:
            return
        T = self.tti
        n = len(rows)
        ar = np.arange(n)
        gen = self.q_gen[rows]
        vel = self.q_vel[rows]
        aoi = t[:, None] - gen
        fresh_idx = np.where(valid, aoi, math.inf).argmin(axis=1)
        g_hat = self.q_pgen[rows, fresh_idx] + T * vel[ar, fresh_idx]
        horizon = (np.floor(t / T + 1e-9) + 1.0) * T - t
        p_now = self.p[rows]
        p_hat = p_now[:, None, :] + vel * horizon[:, None, None]
        d = p_hat - g_hat[:, None, :]
        v = -np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
        fresh = aoi < T - TIME_EPS
        si = np.where(valid, np.where(fresh, 1.0, np.exp(v)), -1.0)
        order = np.lexsort((aoi, -si), axis=1)
        # numpy's exp and the sqrt order round differently from math.exp and np.linalg.norm by an ulp; where two
        # ranked neighbours lie that close (and are not the same numbers), rank the row with the scalar functions.
        s_sorted = np.take_along_axis(si, order, axis=1)
        d_sorted = np.take_along_axis(d, order[..., None], axis=1)
        both = (s_sorted[:, 1:] >= 0.0) & (s_sorted[:, :-1] >= 0.0)
        tol = 4e-15 * (1.0 + np.abs(v).max(axis=1, initial=0.0, where=valid))
        close = both & (s_sorted[:, :-1] - s_sorted[:, 1:] <= tol[:, None] * np.maximum(s_sorted[:, :-1], 1e-300))
        same = np.all(d_sorted[:, 1:] == d_sorted[:, :-1], axis=2)
        for r in np.flatnonzero((close & ~same).any(axis=1)):
            order[r] = self._rank_scalar(valid[r], aoi[r], p_hat[r], g_hat[r])
        cols = order
        for a in (self.q_valid, self.q_gen, self.q_rem, self.q_started):
            a[rows] = np.take_along_axis(a[rows], cols, axis=1)
        for a in (self.q_vel, self.q_pgen):
            a[rows] = np.take_along_axis(a[rows], cols[..., None], axis=1)
        # Trim beyond Q_max (the lowest SI leaves).
        self.q_valid[rows, self._q:] = False

    def _rank_scalar(self, valid, aoi, p_hat, g_hat) -> np.ndarray:
        T = self.tti
        idx = np.flatnonzero(valid).tolist()
        keys = {l: (-semantic_information(float(aoi[l]), voi(p_hat[l], g_hat), T), float(aoi[l])) for l in idx}
        ranked = sorted(idx, key=keys.__getitem__)
        return np.array(ranked + [l for l in range(len(valid)) if l not in keys])

    # ---- the metric (Eq. 9) ---------------------------------------------------------------------------------
    def _mse(self) -> np.ndarray:
        """Eq. 9 on each run's piecewise-linear track, interpolated as metrics.interpolate_track does."""
        R = self.runs
        tt = np.stack(self._track_t, axis=1)                 # (R, C), non-decreasing along each row
        pp = np.stack(self._track_p, axis=1)                 # (R, C, 3)
        C = tt.shape[1]
        s = sample_times(self.tti, self.n_tti, self.sc.timing.n_m)
        # One searchsorted for all rows: row r's times offset by r * span, a power of two above the episode.
        span = 2.0 ** math.ceil(math.log2(max(self.n_tti * self.tti, s[-1]) * 2 + 1e-300))
        off = np.arange(R)[:, None] * span
        k = np.searchsorted((tt + off).ravel(), (s[None, :] + off).ravel(), side="right").reshape(R, -1)
        k = k - 1 - np.arange(R)[:, None] * C
        k = np.clip(k, 0, C - 1)
        k1 = np.minimum(k + 1, C - 1)
        rr = np.arange(R)[:, None]
        t0, t1 = tt[rr, k], tt[rr, k1]
        p0, p1 = pp[rr, k], pp[rr, k1]
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(t1 > t0, (s[None, :] - t0) / (t1 - t0), 0.0)
        w = np.clip(w, 0.0, 1.0)
        pos = p0 + (p1 - p0) * w[..., None]
        if self._shared_target is not None:
            g = self._shared_target.at(s)[None]
        else:
            g = _waypoints_at(self.waypoints, self.tti, s)
        err = pos - g
        return np.einsum("rsj,rsj->rs", err, err).mean(axis=1)


def _waypoints_at(wp: np.ndarray, tti: float, t: np.ndarray) -> np.ndarray:
    """TargetTrajectory.at for per-run waypoints (R, N + 1, 3) at shared times t: (R, len(t), 3)."""
    n = wp.shape[1] - 1
    s = np.clip(np.asarray(t, dtype=float) / tti, 0.0, n)
    k = np.minimum(np.floor(s).astype(int), n - 1)
    w = (s - k)[None, :, None]
    return wp[:, k] * (1 - w) + wp[:, k + 1] * w


# ---- Monte Carlo over the engine ---------------------------------------------------------------------------

def array_generator(generator) -> bool:
    """Whether a generator can run over arrays of runs (it offers ``commands(i, t_gen, p_prev, targets)``)."""
    return callable(getattr(generator, "commands", None))


def run_array(sc: Scenario, scheme: SchemeSpec, streams, generator, targets=None,
              channel: A2GChannel | None = None) -> ArrayResults:
    """One batch: every run of ``streams`` through ``scheme``, ``generator.commands`` producing m_i of all runs
    at every TTI start."""
    eps = ArrayEpisodes(sc, scheme, streams, targets, channel)
    wp = None if eps._shared_target is not None else eps.waypoints
    generator.reset()
    while not eps.done:
        i = eps.i + 1
        eps.run_tti(generator.commands(i, (i - 1) * eps.tti, eps.p, wp))
    return eps.finish()


def choose_engine(engine: str, generator, channel) -> tuple[str, str]:
    """(engine to run, why): ``auto`` takes the array engine where it applies."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if engine == "event":
        return "event", "asked for"
    if not array_generator(generator):
        return "event", f"generator {type(generator).__name__} has no batched commands()"
    if channel is not None and type(channel) is not A2GChannel:
        return "event", f"channel {type(channel).__name__} is not the scenario's A2G channel"
    return "array", "applies"


def simulate_runs(sc: Scenario, scheme_name: str, runs: int, seed: int, engine: str = "auto", *,
                  generator_kwargs: dict | None = None, progress: Callable[[int], None] | None = None,
                  channel=None, chunk: int = DEFAULT_CHUNK,
                  on_fallback: Callable[[str], None] | None = None) -> Sequence:
    """Monte Carlo of one named scheme, as :func:`~gsrc_mav.sim.simulator.run_scheme`: run r on stream
    ``stream_key(seed, r)``. ``engine``: ``auto`` (array where it applies, else event; ``on_fallback(reason)``
    hears why), ``array`` or ``event``. Returns per-run results with ``mse``, ``commands``, ``transmissions``,
    ``lost`` and ``aoi_at_start`` (the event engine's also carry the track)."""
    from .simulator import run_scheme

    scheme = sc.scheme(scheme_name)
    target = build_trajectory(sc)
    generator = make_generator(scheme.generator, sc, target, scheme=scheme, **(generator_kwargs or {}))
    chosen, why = choose_engine(engine, generator, channel)
    if chosen == "event":
        if engine == "array":
            raise ValueError(f"the array engine cannot run scheme {scheme_name!r}: {why}")
        if engine == "auto" and on_fallback is not None:
            on_fallback(f"{scheme_name}: event engine ({why})")
        return run_scheme(sc, scheme_name, runs, seed, generator_kwargs=generator_kwargs, progress=progress,
                          channel=channel)
    keys = stream_keys(seed, runs)
    out: list[RunResult] = []
    for lo in range(0, runs, max(1, chunk)):
        batch = run_array(sc, scheme, keys[lo:lo + chunk], generator, target, channel)
        out.extend(batch.runs())
        if progress is not None:
            progress(len(out))
    return out


__all__ = ["ArrayEpisodes", "ArrayResults", "RunResult", "run_array", "simulate_runs", "choose_engine",
           "array_generator", "ENGINES", "DEFAULT_CHUNK"]
