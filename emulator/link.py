"""The emulated downlink for C&C frames: Alg. 3's proactive repetition over the A2G channel, on the shared clock.

This is the proxy's model-facing core and knows nothing of sockets: time comes in as an argument (wall seconds), so
tests drive it with a fake clock. It reuses the simulator's parts unchanged: :class:`~gsrc_mav.model.repetition.
RepetitionState` decides which repetitions go out and when, :class:`~gsrc_mav.model.channel.A2GChannel` draws each one's
outcome at the UAV's position at its send time, and the frame is released once, at the earliest decoded arrival.

Per C&C frame (docs/design.md §2, §4): t_gen = time_boot_ms on the shared clock; repetition k is drawn at
t_{i,k} = t_gen + (k-1) T_rep while t_{i,k} < t_i^A; the original bytes are released at wall(t_i^A) if any
repetition was decoded, never otherwise. Exactly one copy reaches the vehicle (signed frames would reject a replay).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gsrc_mav.mavlink.clock import SharedClock
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import CommandDraws, StreamDraws, stream_key
from gsrc_mav.model.repetition import RepetitionState

# Event kinds on the heap; at equal wall times a send is drawn before a release (Alg. 3 compares t_{i,k} < t^A).
_SEND = 0
_RELEASE = 1
RELEASE_SAMPLES = 1 << 17     # release errors kept for the percentiles (~4 MiB as Python floats)


class PositionTracker:
    """The UAV's latest reported position, extrapolated with its reported velocity: p + v (t - t_report).

    Positions are in the paper frame. Before any telemetry the UAV is at the scenario's p_0 and still. ``at`` works
    on Python floats: per component the same IEEE operations as numpy's on 3-vectors, without an array per draw.
    """

    def __init__(self, p0):
        self.p = np.asarray(p0, dtype=float)
        self.v = np.zeros(3)
        self._p = tuple(float(c) for c in self.p)
        self._v = (0.0, 0.0, 0.0)
        self._t_report = 0.0      # emulated time of the report (needs the clock; set on the first ``at``)
        self._clock: SharedClock | None = None
        self.wall_report: float | None = None
        self.reports = 0

    def update(self, position, velocity, wall: float) -> None:
        self.p = np.asarray(position, dtype=float)
        self.v = np.asarray(velocity, dtype=float)
        self._p = tuple(float(c) for c in self.p)
        self._v = tuple(float(c) for c in self.v)
        self._clock = None
        self.wall_report = wall
        self.reports += 1

    def at(self, t: float, clock: SharedClock) -> tuple[float, float, float]:
        """Position at emulated time t (extrapolated from the last report; p_0 before any)."""
        if self.wall_report is None:
            return self._p
        if self._clock is not clock:
            self._clock = clock
            self._t_report = clock.emulated(self.wall_report)
        dt = t - self._t_report
        p, v = self._p, self._v
        return (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt)


@dataclass
class CcCommand:
    """One C&C frame in the link: its bytes, its Alg. 3 state, and what happened to it."""

    n: int                       # order of reception, 0-based
    i: int                       # command index, round(t_gen / T) + 1 (addresses this command's draws)
    msgid: int
    data: bytes                  # the original frame, released unchanged
    wall_received: float
    state: RepetitionState
    draws: CommandDraws
    positions: list[tuple[float, float, float]] = field(default_factory=list)
    wall_scheduled: float | None = None   # wall(t_i^A) once a repetition is decoded
    wall_released: float | None = None
    final: bool = False
    send_error: str | None = None          # the vehicle side refused the release (the command never left)
    vehicle_unreachable: bool = False      # released while the vehicle side reported port-unreachable (a gap)

    @property
    def t_gen(self) -> float:
        return self.state.t_gen

    @property
    def delivered(self) -> bool:
        return self.wall_released is not None

    def record(self, clock: SharedClock) -> dict:
        """One line of the per-command trace."""
        reps = [{"k": r.k, "t_send": r.t_send, "p": [round(c, 4) for c in pos], "los": r.transmission.los,
                 "snr_db": r.transmission.snr_db, "decoded": r.transmission.decoded,
                 "t_cc": r.transmission.t_cc if r.transmission.decoded else None}
                for r, pos in zip(self.state.sent, self.positions)]
        err_wall = (self.wall_released - self.wall_scheduled) if self.delivered else None
        return {
            "n": self.n, "i": self.i, "msgid": self.msgid, "t_gen": self.t_gen,
            "wall_received": self.wall_received, "transmissions": self.state.transmissions,
            "repetitions": reps,
            "t_arrival": self.state.t_arrival if self.state.delivered else None,
            "delivered": self.delivered,
            "final": self.final,
            "wall_scheduled": self.wall_scheduled,
            "wall_release": self.wall_released,
            "release_error_wall_us": err_wall * 1e6 if err_wall is not None else None,
            "release_error_us": err_wall / clock.time_scale * 1e6 if err_wall is not None else None,
            "send_error": self.send_error,
            "vehicle_unreachable": self.vehicle_unreachable,
        }


class CcLink:
    """A time-ordered heap of repetition draws and releases for the C&C frames in flight.

    ``submit`` takes a frame in; ``next_deadline`` says when the caller must next call ``due``; ``due(now)`` draws
    the repetitions whose send time has come and returns the commands whose arrival time has come, to be sent and
    then confirmed with ``released``. Lost commands finish inside ``due``. At most ``max_inflight`` commands are in
    flight: a frame arriving when the link is full is dropped and counted (tail drop, as a router queue does).
    """

    def __init__(self, channel: A2GChannel, k_max: int, t_rep: float, tti: float, seed: int,
                 positions: PositionTracker, clock: SharedClock | None = None, max_inflight: int = 1024,
                 on_final: Callable[[CcCommand], None] | None = None):
        self.channel = channel
        self.k_max = k_max
        self.t_rep = t_rep
        self.tti = tti
        self.seed = seed
        # Run 0 of the seed, as the simulator numbers runs: `up --seed S` is the twin of `simulate --seed S` run 0.
        self.draws = StreamDraws(stream_key(seed, 0))
        self._last_i, self._copy = None, 0    # frames sharing a command index get their own draws (copy 1, 2, ...)
        self.positions = positions
        self.clock = clock
        self.max_inflight = max_inflight
        self.on_final = on_final
        self._heap: list[tuple[float, int, int, int, CcCommand]] = []
        # The releases alone (wall, tie, cmd), stale ones dropped when seen: only a release needs the proxy to be
        # awake and polling at its time; a repetition drawn some µs late changes nothing that is measured.
        self._releases: list[tuple[float, int, CcCommand]] = []
        self._tie = itertools.count()
        self.inflight: dict[int, CcCommand] = {}
        self.received = 0
        self.delivered = 0
        self.lost = 0
        self.queue_drops = 0
        self.transmissions = 0
        self.repetitions_beyond_first = 0     # RADIO_STATUS.fixed
        # seconds, actual - scheduled: the latest RELEASE_SAMPLES, so a long run's memory stays bounded
        self.release_errors_wall: deque[float] = deque(maxlen=RELEASE_SAMPLES)
        self.send_failed = 0                  # releases the vehicle side could not take: not channel losses
        self.recent_snr: deque[tuple[float, float]] = deque(maxlen=4096)  # (wall, snr_db) for RADIO_STATUS

    # ---- input ------------------------------------------------------------------------------------
    def submit(self, data: bytes, msgid: int, time_boot_ms: int, wall_now: float) -> CcCommand | None:
        """Take one C&C frame in; its generation time is time_boot_ms on the shared clock."""
        if self.clock is None:
            raise RuntimeError("the shared clock is not set")   # the proxy sets it before the first submit
        if len(self.inflight) >= self.max_inflight:
            self.queue_drops += 1
            return None
        # A command cannot be generated after it is received: time_boot_ms is whole milliseconds, so clamp.
        t_gen = min(self.clock.from_boot_ms(time_boot_ms), self.clock.emulated(wall_now))
        n = self.received
        self.received += 1
        i = int(round(t_gen / self.tti)) + 1
        self._copy = self._copy + 1 if i == self._last_i else 0
        self._last_i = i
        cmd = CcCommand(n=n, i=i, msgid=msgid, data=bytes(data),
                        wall_received=wall_now, state=RepetitionState(t_gen, self.k_max, self.t_rep),
                        draws=self.draws.command(i, self._copy))
        self.inflight[n] = cmd
        self._push(self.clock.wall(t_gen), _SEND, cmd)
        return cmd

    def _push(self, wall: float, kind: int, cmd: CcCommand) -> None:
        heapq.heappush(self._heap, (wall, kind, next(self._tie), cmd.n, cmd))

    # ---- time -------------------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def next_release(self) -> float | None:
        """Wall time of the next release still to come (not of a draw)."""
        r = self._releases
        while r and (r[0][2].final or r[0][0] != r[0][2].wall_scheduled):
            heapq.heappop(r)
        return r[0][0] if r else None

    def due(self, wall_now: float) -> list[CcCommand]:
        """Draw every repetition due by ``wall_now``; return the commands due for release, earliest first."""
        out: list[CcCommand] = []
        heap = self._heap
        while heap and heap[0][0] <= wall_now:
            wall, kind, _, _, cmd = heapq.heappop(heap)
            if cmd.final:
                continue
            if kind == _SEND:
                self._draw(cmd, wall)
            elif wall == cmd.wall_scheduled:      # a stale release (an earlier arrival replaced it) is skipped
                out.append(cmd)
        return out

    def _draw(self, cmd: CcCommand, wall: float) -> None:
        """Send the next repetition of ``cmd`` through the channel at the UAV's position then (Alg. 3)."""
        st = cmd.state
        t = st.next_send_time()
        if t is not None:
            pos = self.positions.at(t, self.clock)
            rep = st.transmit(t, pos, self.channel, cmd.draws)
            cmd.positions.append(pos)
            self.transmissions += 1
            if rep.k > 1:
                self.repetitions_beyond_first += 1
            self.recent_snr.append((wall, rep.transmission.snr_db))
            if st.delivered:
                w = self.clock.wall(st.t_arrival)
                if cmd.wall_scheduled is None or w < cmd.wall_scheduled:
                    cmd.wall_scheduled = w
                    self._push(w, _RELEASE, cmd)
                    heapq.heappush(self._releases, (w, next(self._tie), cmd))
            t = st.next_send_time()
            if t is not None:
                self._push(self.clock.wall(t), _SEND, cmd)
                return
        if not st.delivered:
            self.lost += 1
            self._finish(cmd)

    def released(self, cmd: CcCommand, wall_actual: float) -> None:
        """Confirm that ``cmd``'s bytes went to the vehicle at ``wall_actual``."""
        cmd.wall_released = wall_actual
        self.delivered += 1
        self.release_errors_wall.append(wall_actual - cmd.wall_scheduled)
        self._finish(cmd)

    def send_failed_at(self, cmd: CcCommand, error: str) -> None:
        """The release of ``cmd`` could not be sent (no peer yet, the vehicle's port closed): final, not lost."""
        cmd.send_error = error
        self.send_failed += 1
        self._finish(cmd)

    def _finish(self, cmd: CcCommand) -> None:
        cmd.final = True
        self.inflight.pop(cmd.n, None)
        if self.on_final is not None:
            self.on_final(cmd)

    # ---- reporting --------------------------------------------------------------------------------
    def pending(self) -> list[CcCommand]:
        return sorted(self.inflight.values(), key=lambda c: c.n)

    def mean_recent_snr_db(self, wall_now: float, window: float = 1.0) -> float | None:
        recent = [s for w, s in self.recent_snr if w > wall_now - window and math.isfinite(s)]
        return float(np.mean(recent)) if recent else None


def percentiles_us(errors_s: list[float], scale: float = 1.0) -> dict:
    """p50 / p99 / max of release errors (seconds in), in microseconds divided by ``scale``."""
    if not errors_s:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(errors_s) * 1e6 / scale
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}
