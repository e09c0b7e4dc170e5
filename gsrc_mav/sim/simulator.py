"""A discrete-event simulator of one episode, driving the model parts with simulated time.

The driver is :class:`~gsrc_mav.scheduling.Scheduler`, the one the socket processes run on the wall clock; it
knows nothing of channels or MAVLink. An :class:`Episode` composes one scheme (generator x link x queue) from the
scenario and exposes the paper's loop one TTI at a time (:meth:`Episode.run_tti`), so the DQN environment can step
it and :func:`run_episode` can drive it with any :class:`~gsrc_mav.model.generators.CommandGenerator`. Its
processes are the commands' :class:`~gsrc_mav.model.repetition.ProactiveTransmission` (sends, then the delivery),
in command order, which is the order they fire at equal times. The UAV's own deadline, a spent budget, is passed
inside the ``advance`` of whichever event follows it, on the same floats as if it were fired (kinematics.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..model.channel import A2GChannel
from ..model.draws import CommandDraws, StreamDraws, stream_key
from ..model.fleet import served, vehicle_target
from ..model.generators import CommandGenerator, make_generator
from ..model.kinematics import Uav
from ..model.linktrace import scenario_trace_loss, trace_rng
from ..model.metrics import mse
from ..model.queues import Command, make_queue, queued_displacement
from ..model.repetition import ProactiveTransmission, RepetitionState
from ..model.scenario import Scenario, SchemeSpec
from ..model.trajectories import TargetTrajectory, build_trajectory
from ..scheduling import Scheduler


@dataclass
class CommandRecord:
    """One command's link history, for traces and statistics."""

    command: Command
    link: RepetitionState
    draws: CommandDraws

    @property
    def delivered(self) -> bool:
        return self.link.delivered


@dataclass
class EpisodeResult:
    mse: float
    commands: int
    transmissions: int
    lost: int
    aoi_at_start: list[float]
    track_times: np.ndarray
    track_points: np.ndarray
    records: list[CommandRecord] = field(repr=False, default_factory=list)


class Episode:
    """The paper's process for one scheme: BS -> proactive link -> UAV queue, stepped one TTI at a time."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec, stream: StreamDraws | int,
                 target: TargetTrajectory | None = None, channel: A2GChannel | None = None, trace_start: float = 0.0):
        self.sc = sc
        self.scheme = scheme
        self.draws = stream if isinstance(stream, StreamDraws) else StreamDraws(stream)
        self.target = target if target is not None else build_trajectory(sc)
        self.channel = channel if channel is not None else A2GChannel(sc.channel)
        self.tti = sc.timing.tti
        self.n_tti = self.target.n_tti
        self.k_max = sc.k_max_of(scheme)
        self.t_rep = sc.link.t_rep
        self.uav = Uav(self.target.g(0), make_queue(scheme.queue, self.tti, sc.queue.q_max, sc.queue.budget))
        self.scheduler = Scheduler()     # the UAV is not in it: nothing in the simulator acts at a spend
        self.records: list[CommandRecord] = []
        self.i = 0  # TTIs completed
        # A replayed link (link.trace): t = 0 of the episode is trace time ``trace_start``; its chain and draws are
        # the episode's own (docs/linktrace.md, "In the simulator").
        self.trace_loss = None
        if sc.link.trace is not None:
            loss, rng = scenario_trace_loss(sc), trace_rng(self.draws.stream)
            self.trace_loss = lambda t: loss.lost(trace_start + t, rng)

    # ---- the paper's loop, one TTI at a time ---------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        """p_{i}: the UAV's position at the end of the last completed TTI, as the ideal uplink reports it."""
        return self.uav.p

    @property
    def done(self) -> bool:
        return self.i >= self.n_tti

    def queued_displacement(self) -> np.ndarray:
        """What the UAV's receiver queue will still fly from now on with the commands in it (velocity x remaining
        budget, summed; queues.queued_displacement): what Alg. 3's ACKs let the BS follow, read between TTIs."""
        entries = self.uav.queue.entries
        return queued_displacement(np.array([e.command.velocity for e in entries]).reshape(-1, 3),
                                   np.array([e.remaining for e in entries], float), len(entries))

    def run_tti(self, velocity) -> np.ndarray:
        """TTI i = self.i + 1: generate m_i with ``velocity`` at t_{i-1}, run to t_i, return p_i. ``velocity``
        None: the BS sends this UAV nothing in TTI i (a fleet's round-robin gave the TTI to another vehicle)."""
        i = self.i + 1
        t0 = (i - 1) * self.tti
        self.scheduler.run_until(t0)
        self.uav.tti_start(t0)
        if velocity is not None:
            self._send(i, t0, velocity)
        t1 = i * self.tti
        self.scheduler.run_until(t1)
        self.uav.advance(t1)
        self.i = i
        return self.uav.p

    def _send(self, i: int, t0: float, velocity) -> None:
        """m_i into Alg. 3's proactive transmission."""
        cmd = Command(i, t0, np.asarray(velocity, dtype=float))
        rec = CommandRecord(cmd, RepetitionState(t0, self.k_max, self.t_rep, loss=self.trace_loss),
                            self.draws.command(i))
        self.records.append(rec)
        # Only the earliest decoded copy enters the queue; later copies of m_i are dropped (Alg. 3).
        self.scheduler.add(ProactiveTransmission(rec.link, self.channel, rec.draws, self._uav_position,
                                                 lambda t: self.uav.receive(cmd, t)), transient=True)

    def _uav_position(self, t: float) -> np.ndarray:
        """Where the UAV is at a send time ``t``: the channel is drawn there (docs/design.md §3)."""
        self.uav.advance(t)
        return self.uav.p

    def finish(self) -> EpisodeResult:
        """Close the episode at t = N_TTI T and score it."""
        t_end = self.n_tti * self.tti
        self.uav.advance(t_end)
        times, points = self.uav.track.arrays()
        return EpisodeResult(
            mse=mse(times, points, self.target, self.sc.timing.n_m),
            commands=len(self.records),
            transmissions=sum(r.link.transmissions for r in self.records),
            lost=sum(1 for r in self.records if not r.delivered),
            aoi_at_start=list(self.uav.aoi_at_start),
            track_times=times,
            track_points=points,
            records=self.records,
        )


def run_episode(sc: Scenario, scheme: SchemeSpec, stream: StreamDraws | int, generator: CommandGenerator,
                target: TargetTrajectory | None = None, channel: A2GChannel | None = None,
                trace_start: float = 0.0, ttis: np.ndarray | None = None) -> EpisodeResult:
    """One episode of ``scheme`` on draw stream ``stream`` with ``generator`` producing m_i at every TTI start;
    ``ttis`` (bool, indexed by i; ``fleet.served``): only the TTIs the BS gives this UAV (default: every one);
    ``trace_start``: where on a replayed link's trace (``link.trace``) the episode begins."""
    ep = Episode(sc, scheme, stream, target, channel, trace_start)
    generator.reset()
    while not ep.done:
        i = ep.i + 1
        ep.run_tti(generator.command(i, (i - 1) * ep.tti, ep.position, **queue_argument(generator, ep))
                   if ttis is None or ttis[i] else None)
    return ep.finish()


def queue_argument(generator: CommandGenerator, episodes) -> dict:
    """``{"queue": the queued displacement}`` for a generator whose state holds it (``uses_queue``: the
    relative-queue DQN), else nothing: the argument only such generators take (either engine's ``episodes``)."""
    return {"queue": episodes.queued_displacement()} if getattr(generator, "uses_queue", False) else {}


def run_scheme(sc: Scenario, scheme_name: str, runs: int, seed: int, *, generator_kwargs: dict | None = None,
               progress: Callable[[int], None] | None = None, channel=None, vehicle: int = 0) -> list[EpisodeResult]:
    """Monte Carlo: ``runs`` episodes of one named scheme. Run r draws from stream ``stream_key(seed, r)``, so every
    scheme sees the same per-run draws, results do not depend on which schemes run beside it, and run 0 is the twin
    of a socket run with the same seed. ``channel`` replaces the scenario's A2G channel (e.g. one wrapped to add
    delays). ``vehicle``: that vehicle of the scenario's fleet (its draws, trajectory and TTIs; model/fleet.py). A
    replayed link (``link.trace``) lays the runs end to end on the trace: run r starts at trace time r N_TTI T."""
    scheme = sc.scheme(scheme_name)
    target = vehicle_target(sc, build_trajectory(sc), vehicle)
    channel = channel if channel is not None else A2GChannel(sc.channel)
    generator = make_generator(scheme.generator, sc, target, scheme=scheme, **(generator_kwargs or {}))
    ttis = served(sc, vehicle, target.n_tti)
    results = []
    for r in range(runs):
        results.append(run_episode(sc, scheme, stream_key(seed, r, vehicle), generator, target, channel,
                                   r * target.n_tti * sc.timing.tti, ttis))
        if progress is not None:
            progress(r + 1)
    return results

