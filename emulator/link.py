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
from gsrc_mav.mavlink.position import PositionTracker
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.draws import CommandDraws, StreamDraws, stream_key
from gsrc_mav.model.repetition import ProactiveTransmission, RepetitionState

RELEASE_SAMPLES = 1 << 17     # release errors kept for the percentiles (1 MiB of float64, held from the start)


class FloatRing:
    """The newest ``size`` floats, in a float64 array allocated once: the memory is the same after a minute as after
    hours (a deque of Python floats costs 32 B a value and grows until full, ~44 min at 50 commands/s)."""

    def __init__(self, size: int):
        # Written now, so that its pages are resident from the start: np.zeros' pages, untouched, would come in
        # one per 512 values, an RSS that grows until the ring is full (1 MiB: 44 min at 50 releases/s).
        self._a = np.full(size, 0.0)
        self.size = size
        self.n = 0                    # values ever appended

    def append(self, x: float) -> None:
        self._a[self.n % self.size] = x
        self.n += 1

    def __len__(self) -> int:
        return min(self.n, self.size)

    def values(self) -> np.ndarray:
        """The values held, oldest first."""
        if self.n <= self.size:
            return self._a[:self.n].copy()
        k = self.n % self.size
        return np.concatenate((self._a[k:], self._a[:k]))

    def __iter__(self):
        return iter(self.values().tolist())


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
    reported: list[bool] = field(default_factory=list)   # per repetition: the report in force at t_send had come
    wall_scheduled: float | None = None   # wall(t_i^A) once a repetition is decoded
    wall_due: float | None = None         # when it was free to go: wall_scheduled, or later if held behind a frame
    wall_released: float | None = None    # that its side sent earlier (each direction keeps its order)
    wall_decided: float | None = None     # lost: the wall time of the draw that made it final
    arrived: bool = False                 # its arrival t_i^A has fired: it may leave once its turn comes
    process: ProactiveTransmission | None = field(default=None, repr=False)   # its Alg. 3
    final: bool = False
    send_error: str | None = None          # the vehicle side refused the release (the command never left)
    vehicle_unreachable: bool = False      # released while the vehicle side reported port-unreachable (a gap)
    sysid: int | None = None               # its vehicle's system id, in a fleet (N > 1) only

    @property
    def t_gen(self) -> float:
        return self.state.t_gen

    @property
    def delivered(self) -> bool:
        return self.wall_released is not None

    def record(self, clock: SharedClock) -> dict:
        """One line of the per-command trace."""
        reps = []
        last = rounded = None
        for r, pos, reported in zip(self.state.sent, self.positions, self.reported):
            # round() is correctly rounded, about half a µs a coordinate; to the µm, below a float32 report's
            # rounding (~30 µm at 300 m), so the trace shows where the channel was drawn to that rounding.
            if pos is not last:
                last, rounded = pos, tuple(round(c, 6) for c in pos)
            tr = r.transmission
            reps.append({"k": r.k, "t_send": r.t_send, "p": list(rounded), "p_reported": reported,
                         "los": tr.los, "snr_db": tr.snr_db, "decoded": tr.decoded,
                         "t_cc": tr.t_cc if tr.decoded else None})
        err_wall = (self.wall_released - self.wall_due) if self.delivered else None
        held = (self.wall_due - self.wall_scheduled) if self.delivered else None
        return {
            "n": self.n, "i": self.i, "msgid": self.msgid, "t_gen": self.t_gen,
            "wall_received": self.wall_received, "transmissions": self.state.transmissions,
            "repetitions": reps,
            "t_arrival": self.state.t_arrival if self.state.delivered else None,
            "delivered": self.delivered,
            "final": self.final,
            "wall_scheduled": self.wall_scheduled,
            "wall_release": self.wall_released,
            "held_for_order_us": held * 1e6 if held is not None else None,
            "release_error_wall_us": err_wall * 1e6 if err_wall is not None else None,
            "release_error_us": err_wall / clock.time_scale * 1e6 if err_wall is not None else None,
            "send_error": self.send_error,
            "vehicle_unreachable": self.vehicle_unreachable,
            **({} if self.sysid is None else {"sysid": self.sysid}),
        }


class CcLink:
    """The C&C frames in flight, each one's Alg. 3 a process (:class:`~gsrc_mav.model.repetition.
    ProactiveTransmission`), and the link itself one process of the scheduling contract (:mod:`gsrc_mav.scheduling`)
    over them: ``next_deadline()`` is the earliest emulated time any command is due (a repetition to draw, an
    arrival), ``fire(t)`` acts for that command. A heap keeps them in time order, so a thousand commands in flight
    cost O(log n) per event, not a scan. Tests drive it with a :class:`~gsrc_mav.scheduling.Scheduler`; the proxy,
    whose only process it is, drives it in line on the shared clock (emulator/proxy.py ``_release_due``).

    ``submit`` takes a frame in. A command whose arrival has fired is ``arrived``: it leaves in its side's order
    (:class:`~emulator.forward.OrderedOut`) and is confirmed with ``released``; a lost command finishes when its last
    repetition fails. At most ``max_inflight`` commands are in flight: a frame arriving when the link is full is
    dropped and counted (tail drop, as a router queue does).
    """

    def __init__(self, channel: A2GChannel, k_max: int, t_rep: float, tti: float, seed: int,
                 positions: PositionTracker, clock: SharedClock | None = None, max_inflight: int = 1024,
                 on_final: Callable[[CcCommand], None] | None = None, run: int = 0, sysid: int | None = None):
        self.channel = channel
        self.k_max = k_max
        self.t_rep = t_rep
        self.tti = tti
        self.seed = seed
        # Run 0 of the seed's fleet vehicle ``run`` (0-based), as the simulator numbers them: `up --seed S` is the
        # twin of `simulate --seed S` run 0, a fleet's vehicle v of that run's vehicle v (model/draws.py).
        self.draws = StreamDraws(stream_key(seed, 0, run))
        self.sysid = sysid                    # the vehicle's system id in a fleet's trace lines (None: one vehicle)
        self._last_i, self._copy = None, 0    # frames sharing a command index get their own draws (copy 1, 2, ...)
        self.positions = positions
        self.clock = clock
        self.max_inflight = max_inflight
        self.on_final = on_final
        self.loss = None      # a loss process beside the channel, loss(t_send) -> lost (emulator/tracelink.py)
        self._heap: list[tuple[float, int, CcCommand]] = []    # (emulated deadline, tie, command), one per command
        # The releases alone (wall, tie, cmd), stale ones dropped when seen: only a release needs the proxy to be
        # awake and polling at its time; a repetition drawn some µs late changes nothing that is measured.
        self._releases: list[tuple[float, int, CcCommand]] = []
        self._tie = itertools.count()
        self._ahead: tuple[int, float, float] | None = None    # draw_ahead's answer for the head it was asked of
        self._current: CcCommand | None = None     # the command being fired (its process's callbacks name it)
        self.inflight: dict[int, CcCommand] = {}
        self.received = 0
        self.delivered = 0
        self.lost = 0
        self.queue_drops = 0
        self.transmissions = 0
        self.repetitions_beyond_first = 0     # RADIO_STATUS.fixed
        self.draws_before_report = 0          # drawn before the stamped report in force at t_send had come
        # seconds, actual - due: the latest RELEASE_SAMPLES, so a long run's memory stays bounded
        self.release_errors_wall = FloatRing(RELEASE_SAMPLES)
        self.send_failed = 0                  # releases the vehicle side could not take: not channel losses
        self.radio_lost = 0                   # released by Alg. 3, then lost in the radio (docs/radio.md)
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
        state = RepetitionState(t_gen, self.k_max, self.t_rep, loss=self.loss)
        draws = self.draws.command(i, self._copy)
        cmd = CcCommand(n=n, i=i, msgid=msgid, data=bytes(data), wall_received=wall_now, state=state, draws=draws,
                        sysid=self.sysid)
        cmd.process = ProactiveTransmission(state, self.channel, draws, self._position, self._arrive,
                                            self._transmitted, self._lost)
        self.inflight[n] = cmd
        heapq.heappush(self._heap, (t_gen, next(self._tie), cmd))
        return cmd

    # ---- the scheduling contract (emulated seconds) ------------------------------------------------
    def next_deadline(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def fire(self, t: float) -> None:
        """The earliest command acts at ``t``: its next repetition is drawn, or it arrives."""
        _, _, cmd = heapq.heappop(self._heap)
        if cmd.final:
            return
        self._current = cmd
        proc = cmd.process
        proc.fire(t)
        d = proc.next_deadline()
        if d is not None and not cmd.final:
            heapq.heappush(self._heap, (d, next(self._tie), cmd))

    def next_release(self) -> float | None:
        """Wall time of the next release still to come (not of a draw); one that has arrived but waits behind an
        earlier frame is not: its turn comes with that frame's."""
        r = self._releases
        while r and (r[0][2].arrived or r[0][2].final or r[0][0] != r[0][2].wall_scheduled):
            heapq.heappop(r)
        return r[0][0] if r else None

    def draw_ahead(self) -> tuple[int, float, float] | None:
        """If the next event is a repetition's draw: (its heap tie, t_{i,k}, the arrival it would have if drawn
        now, inf if not decoded), so the proxy can tell how long it may wait for the position report of t_{i,k}
        (emulator/proxy.py). A read: nothing is drawn, nothing changes."""
        if not self._heap:
            return None
        t, tie, cmd = self._heap[0]
        if self._ahead is not None and self._ahead[0] == tie:
            return self._ahead       # asked on every pass of the proxy's loop while it waits: drawn once
        st = cmd.state
        if cmd.final or len(st.sent) >= st.k_max or t >= st.t_arrival:
            return None
        tr = self.channel.transmit(self.positions.at(t, self.clock), *cmd.draws.repetition(len(st.sent) + 1))
        self._ahead = (tie, t, t + tr.t_cc if tr.decoded else math.inf)
        return self._ahead

    # ---- the processes' callbacks ------------------------------------------------------------------
    def _position(self, t: float):
        return self.positions.at(t, self.clock)

    def _transmitted(self, rep, pos) -> None:
        """A repetition went through the channel (Alg. 3): count it; a decoded one may bring the release forward."""
        cmd = self._current
        cmd.positions.append(pos)
        reported = self.positions.covers(rep.t_send)
        cmd.reported.append(reported)
        if not reported:
            self.draws_before_report += 1
        self.transmissions += 1
        if rep.k > 1:
            self.repetitions_beyond_first += 1
        clock = self.clock
        self.recent_snr.append((clock.wall(rep.t_send), rep.transmission.snr_db))
        st = cmd.state
        if st.delivered:
            w = clock.wall(st.t_arrival)
            if cmd.wall_scheduled is None or w < cmd.wall_scheduled:
                cmd.wall_scheduled = w
                heapq.heappush(self._releases, (w, next(self._tie), cmd))

    def _arrive(self, t: float) -> None:
        self._current.arrived = True

    def _lost(self) -> None:
        cmd = self._current
        self.lost += 1
        cmd.wall_decided = self.clock.wall(cmd.state.sent[-1].t_send)
        self._finish(cmd)

    def released(self, cmd: CcCommand, wall_actual: float, wall_due: float | None = None) -> None:
        """Confirm that ``cmd``'s bytes went to the vehicle at ``wall_actual``; ``wall_due`` is when it was free to
        go (its scheduled time unless it waited behind an earlier frame of its side): the release error is from it."""
        cmd.wall_released = wall_actual
        cmd.wall_due = cmd.wall_scheduled if wall_due is None else wall_due
        self.delivered += 1
        self.release_errors_wall.append(wall_actual - cmd.wall_due)
        self._finish(cmd)

    def send_failed_at(self, cmd: CcCommand, error: str, wall: float | None = None) -> None:
        """The release of ``cmd`` could not be sent (no peer yet, the vehicle's port closed): final, not lost."""
        cmd.send_error = error
        cmd.wall_decided = wall
        self.send_failed += 1
        self._finish(cmd)

    def lost_on_radio(self, cmd: CcCommand, cause: str, wall: float) -> None:
        """Alg. 3 released ``cmd`` into the radio, which lost it (``cause``: a full air queue, the air): final,
        counted apart from the channel's losses of Alg. 3."""
        cmd.send_error = f"radio: {cause}"
        cmd.wall_decided = wall
        self.radio_lost += 1
        self._finish(cmd)

    def _finish(self, cmd: CcCommand) -> None:
        cmd.final = True
        self.inflight.pop(cmd.n, None)
        if self.on_final is not None:
            self.on_final(cmd)

    # ---- reporting --------------------------------------------------------------------------------
    def held(self) -> dict[str, dict[str, int]]:
        """The size and bound of each structure that grows with the traffic (the summary's ``held``)."""
        return {"inflight": {"size": len(self.inflight), "bound": self.max_inflight},
                "recent_snr": {"size": len(self.recent_snr), "bound": self.recent_snr.maxlen},
                "release_errors": {"size": len(self.release_errors_wall), "bound": self.release_errors_wall.size}}

    def pending(self) -> list[CcCommand]:
        return sorted(self.inflight.values(), key=lambda c: c.n)

    def mean_recent_snr_db(self, wall_now: float, window: float = 1.0) -> float | None:
        recent = [s for w, s in self.recent_snr if w > wall_now - window and math.isfinite(s)]
        return float(np.mean(recent)) if recent else None



def frame_stream_key(seed: int, side: int, run: int = 0) -> int:
    """The draws of the non-C&C frames of one side (``emulation.frames: all``) of vehicle ``run`` (0-based), apart
    from the C&C's stream (run ``run`` of ``seed``): SeedSequence(seed, spawn_key=(run, 1 + side))."""
    return int(np.random.SeedSequence(seed, spawn_key=(run, 1 + side)).generate_state(1, np.uint64)[0])


class FrameChannel:
    """``emulation.frames: all``: a non-C&C frame crosses the channel once (no repetition: Alg. 3 is for C&C).

    It is lost unless decoded (Eq. 5) and otherwise delayed by its own transmission time, Eq. 4 with its length L
    for N_CC: t = 8 L / (B log2(1 + SNR)) = t_CC L / N_CC. Frame n (1-based, per side) draws at address (n, k = 1)
    of its side's stream (:func:`frame_stream_key`), at the UAV's position when the frame reached the proxy.
    """

    def __init__(self, channel: A2GChannel, seed: int, side: int, positions: PositionTracker, time_scale: float,
                 run: int = 0):
        self.channel = channel
        self.draws = StreamDraws(frame_stream_key(seed, side, run))
        self.positions = positions
        self.time_scale = time_scale
        self.n_cc_bytes = channel.cfg.n_cc_bytes
        self.n = 0
        self.lost = 0

    def arrival(self, n_bytes: int, wall: float, clock: SharedClock | None) -> float | None:
        """Wall arrival time of a frame of ``n_bytes`` received at ``wall``; None when the channel lost it."""
        self.n += 1
        t = clock.emulated(wall) if clock is not None else None
        tr = self.channel.transmit(self.positions.at(t, clock), *self.draws.command(self.n).repetition(1))
        if not tr.decoded:
            self.lost += 1
            return None
        scale = clock.time_scale if clock is not None else self.time_scale
        return wall + tr.t_cc * n_bytes / self.n_cc_bytes * scale
