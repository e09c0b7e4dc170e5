"""The ground station (BS): arms the vehicle and sets its offboard mode the ArduPilot way, then at every TTI start
t_{i-1} on the shared clock generates m_i with the scheme's generator from p_{i-1}, the vehicle's position at
t_{i-1} (the paper's ideal uplink), and sends it as SET_POSITION_TARGET_LOCAL_NED stamped with its generation time.

p_{i-1} comes from the vehicle's stamped reports (LOCAL_POSITION_NED_COV on the shared clock), evaluated at t_{i-1}
by the rule the link proxy draws the channel with (:class:`~gsrc_mav.mavlink.position.PositionTracker`), so both
see the vehicle exactly where it was, to float32. The BS waits for a report covering t_{i-1} as long as the release
can afford (:meth:`GroundStation.position_deadline`): a late command costs release timing only, one generated from
a stale position is another command. Past that it generates from the latest report carried on, and counts it
(``commands_from_stale_position``). An autopilot's unstamped LOCAL_POSITION_NED (ArduPilot, PX4) is used as it
comes, with a wait of ``uplink_wait`` for the report of t_{i-1}.

The BS owns the shared clock: without ``--epoch`` it fixes t = 0 once its handshake is done (EPOCH_MARGIN later)
and announces it as SYSTEM_TIME (time_boot_ms = 0, time_unix_usec = the epoch), ANNOUNCE_COPIES times before t = 0
and then once a second, so a proxy and a vehicle started without ``--epoch`` share it exactly.
"""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .mavlink.clock import (
    ANNOUNCE_COPIES,
    ANNOUNCE_GAP,
    COMMAND_LINE,
    EPOCH_MARGIN,
    HANDSHAKE,
    EpochLatch,
    SharedClock,
    epoch_announcement,
    epoch_in_us,
)
from .mavlink.endpoint import MavEndpoint
from .mavlink.frames import cc_message, ned_to_paper
from .mavlink.frames import mavlink2 as m
from .mavlink.position import STAMP_WINDOW_S, PositionTracker
from .model.channel import A2GChannel
from .model.fleet import served, vehicle_target
from .model.generators import SOCKET_QUEUE_REFUSAL, make_generator
from .model.scenario import Scenario, SchemeSpec
from .model.trajectories import build_trajectory
from .records import write_json_atomic
from .scheduling import Scheduler, Ticker

GCS_SYSID, GCS_COMPID = 255, m.MAV_COMP_ID_MISSIONPLANNER
VEHICLE_COMPID = 1       # the autopilot; a fleet's vehicles are systems 1..N (fleet.vehicles)
ARDUCOPTER_GUIDED = 4
PX4_OFFBOARD = 6         # PX4 main mode 6: MAV_CMD_DO_SET_MODE takes it in param2 (custom_mode bits 16-23)
RETRY = 0.5              # wall seconds between repeats of an unanswered COMMAND_LONG
# |beta|^2 ~ Exp(1) exceeds ln(1e6) once in a million draws: the fade bounding how soon a first repetition decodes.
FADE_QUANTILE = math.log(1e6)


class HandshakeError(RuntimeError):
    """The vehicle did not answer, or refused to arm or change mode."""


@dataclass(frozen=True)
class BsConfig:
    connect: str = "udpout:127.0.0.1:14550"
    epoch: float | None = None            # None: fixed after the handshake (epoch_margin later) and announced
    epoch_margin: float = EPOCH_MARGIN    # wall seconds from the handshake's end to t = 0
    epoch_not_before: float | None = None     # t = 0 no earlier than this Unix time (gsrc-mav up --lead)
    out: str | None = None                # writes bs.jsonl (one line per command) and bs.json
    handshake_timeout: float = 15.0       # wall seconds
    uplink_wait: float = 0.002            # wall seconds to wait past t_{i-1} for an unstamped report of p_{i-1}
    # Stamped reports: emulated seconds past t_{i-1} the BS may wait for the report covering t_{i-1}; None: as long
    # as the release of m_i's first repetition allows (release_floor, less release_margin).
    position_wait: float | None = None
    release_margin: float = 0.001         # wall seconds kept for generating, sending and the proxy's handling
    rearm: bool = False                   # a vehicle seen disarmed or out of GUIDED mid-stream is set up again
    handshake_delay: float = 0.0          # wall seconds added to the handshake (tests: a BS slow to start)


class ServedVehicle:
    """One vehicle the BS serves (docs/design.md §3, "A fleet"): its system id, its trajectory (the scenario's moved
    by its offset), its generator, the TTIs it is given, and what it has reported and answered."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec, sysid: int, target, generator_kwargs: dict):
        self.sysid = sysid
        self.target = vehicle_target(sc, target, sysid - 1)
        self.generator = make_generator(scheme.generator, sc, self.target, scheme=scheme, **generator_kwargs)
        if getattr(self.generator, "uses_queue", False):
            raise ValueError(SOCKET_QUEUE_REFUSAL)
        self.ttis = served(sc, sysid - 1, sc.timing.n_tti)       # indexed by i: TTI i carries its command
        self.position = np.array(self.target.g(0), float)   # p_0 until the vehicle reports
        self.position_boot_ms = -1
        self.positions = PositionTracker(self.position)     # the stamped reports (LOCAL_POSITION_NED_COV)
        self.position_stamps_refused = 0
        self.heartbeat = None
        self.heartbeat_wall = -np.inf
        self.acks: dict[int, int] = {}
        self.px4 = False
        # Each command's lateness, for the summary's exact percentiles: a float a command, not its record (that
        # goes to bs.jsonl), so an hour at 10 Hz holds ~1 MB.
        self.send_late_us: list[float] = []
        self.commands_from_stale_position = 0
        self.last_sent: dict | None = None     # the latest command's record (the rest are in bs.jsonl)
        self.rearms = 0
        self._rearm_wall = -np.inf
        self._rearm_hb = None
        self._offboard_accepted_once = False

    def summary(self) -> dict:
        late = np.asarray(self.send_late_us, dtype=float)
        return {"sysid": self.sysid, "commands_sent": late.size, "commands_due": int(self.ttis.sum()),
                "commands_from_stale_position": self.commands_from_stale_position,
                "position_reports_stamped": self.positions.stamped,
                "position_stamps_refused": self.position_stamps_refused, "rearms": self.rearms,
                "send_late_us_p50": float(np.percentile(late, 50)) if late.size else None,
                "send_late_us_p99": float(np.percentile(late, 99)) if late.size else None}


class GroundStation:
    """The BS of ``fleet.vehicles`` vehicles, systems 1..N, on one endpoint (the proxy's GCS side): each its own
    C&C stream from its own generator, in the TTIs ``fleet.sharing`` gives it. N = 1: the paper's BS."""

    def __init__(self, sc: Scenario, scheme: SchemeSpec, cfg: BsConfig, generator_kwargs: dict | None = None):
        self.sc = sc
        self.cfg = cfg
        self.target = build_trajectory(sc)
        self.vehicles = [ServedVehicle(sc, scheme, sysid, self.target, generator_kwargs or {})
                         for sysid in range(1, sc.fleet.vehicles + 1)]
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        self.endpoint = MavEndpoint(cfg.connect, GCS_SYSID, GCS_COMPID)
        # t = 0, latched once the handshake is done: --epoch if given, else the handshake's end + epoch_margin.
        self.epoch = EpochLatch(sc.emulation.time_scale)
        self.channel = A2GChannel(sc.channel)
        self.next_heartbeat = 0.0
        self.stop_requested = False
        self.stopped_by: str | None = None    # the signal's name when one stopped the BS: the run is partial
        self.log = None
        self.handshake_s = None
        self._handshake_wall = np.inf
        self.announcements = 0
        self.next_announce = np.inf            # no epoch yet: nothing to announce

    @property
    def clock(self) -> SharedClock | None:
        return self.epoch.clock

    @property
    def epoch_source(self) -> str | None:
        return self.epoch.source

    # ---- receiving -------------------------------------------------------------------------------------
    def _poll(self, wall_deadline: float, done=None) -> None:
        """Read until ``wall_deadline`` (or until ``done()``), keeping the latest position, heartbeat and ACKs."""
        while True:
            self._heartbeat()
            self._announce()
            self.endpoint.wait(min(wall_deadline, self.next_heartbeat, self.next_announce))
            for wall, msg in self.endpoint.receive():
                v = self.by_sysid.get(msg.get_srcSystem())
                if v is None:
                    continue
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED":
                    if msg.time_boot_ms >= v.position_boot_ms:
                        v.position = ned_to_paper((msg.x, msg.y, msg.z))
                        v.position_boot_ms = msg.time_boot_ms
                elif kind == "LOCAL_POSITION_NED_COV":
                    self._stamped(wall, msg, v)
                elif kind == "HEARTBEAT":
                    v.heartbeat = msg
                    v.heartbeat_wall = time.time()
                elif kind == "COMMAND_ACK":
                    v.acks[msg.command] = msg.result
            if time.time() >= wall_deadline or self.stop_requested or (done is not None and done()):
                return

    def _stamped(self, wall: float, msg, v: ServedVehicle) -> None:
        """A report stamped on the shared clock (time_usec = wall µs since the epoch), read as the proxy reads it
        (emulator/proxy.py ``_stamped``); one not on the shared clock (an autopilot's time_usec counts from its
        boot), non-finite, or before the epoch is known, is refused and counted."""
        clock = self.clock
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        t = clock.from_boot_us(msg.time_usec) if clock is not None else None
        if t is None or abs(clock.wall(t) - wall) > STAMP_WINDOW_S or not all(map(math.isfinite, values)):
            v.position_stamps_refused += 1
            return
        v.positions.report(t, ned_to_paper(values[:3]), ned_to_paper(values[3:]), clock.from_boot_us(1))

    def position_deadline(self, t: float, v: ServedVehicle) -> float:
        """Wall time until which m_i (generated at ``t`` = t_{i-1}) may wait for the report covering t_{i-1}: its
        first repetition is released at t_{i-1} + t_CC,1 at the earliest; a command generated later than that, less
        ``release_margin``, would make that release late, while one from a stale p_{i-1} changes the command."""
        wait = self.cfg.position_wait
        if wait is None:
            wait = release_floor(self.channel, v.positions.at(t, self.clock))
            return self.clock.wall(t + wait) - self.cfg.release_margin
        return self.clock.wall(t + wait)

    def position_at(self, t: float, v: ServedVehicle) -> tuple[np.ndarray, bool]:
        """(p_{i-1}, stale): vehicle ``v``'s position at ``t`` from its stamped reports, once one covering ``t`` has
        come or ``position_deadline`` has passed (then the latest carried on, stale); without stamped reports the
        latest LOCAL_POSITION_NED, given ``uplink_wait`` to come (stale if its time_boot_ms is before ``t``'s)."""
        clock = self.clock
        positions = v.positions
        if positions.stamped:
            if not positions.covers(t):
                self._poll(self.position_deadline(t, v), done=lambda: positions.covers(t))
            return np.array(positions.at(t, clock), float), not positions.covers(t)
        boot = clock.boot_ms(t)
        if v.position_boot_ms < boot:
            self._poll(time.time() + self.cfg.uplink_wait, done=lambda: v.position_boot_ms >= boot
                       or positions.stamped > 0)
            if positions.stamped:
                return self.position_at(t, v)
        return v.position.copy(), v.position_boot_ms < boot

    def _heartbeat(self) -> None:
        """A GCS heartbeat at 1 Hz: it also tells a udpin peer (the proxy, the vehicle) where we are."""
        now = time.time()
        if now >= self.next_heartbeat:
            self.endpoint.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                                           m.MAV_STATE_ACTIVE, 3))
            # 1 Hz once the vehicle is heard; faster before, so a peer that bound late learns of us quickly.
            self.next_heartbeat = now + (1.0 if all(v.heartbeat is not None for v in self.vehicles) else 0.1)

    def _announce(self) -> None:
        """SYSTEM_TIME announcing the epoch: ANNOUNCE_COPIES copies ANNOUNCE_GAP apart, then at 1 Hz (a receiver
        that lost them, or started late, still learns it)."""
        now = time.time()
        if now < self.next_announce:
            return
        self.endpoint.send(epoch_announcement(self.clock.epoch))
        self.announcements += 1
        self.next_announce = now + (ANNOUNCE_GAP if self.announcements < ANNOUNCE_COPIES else 1.0)

    # ---- the handshake ---------------------------------------------------------------------------------
    def _command(self, command: int, params: dict[int, list[float]], deadline: float) -> dict[int, int]:
        """Send a COMMAND_LONG to each vehicle named in ``params`` (sysid -> its params) until each one's
        COMMAND_ACK comes back; returns MAV_RESULT per system id."""
        waiting = [self.by_sysid[s] for s in params]
        for v in waiting:
            v.acks.pop(command, None)
        confirmation = 0
        while time.time() < deadline and not self.stop_requested:
            for v in waiting:
                self.endpoint.send(m.MAVLink_command_long_message(
                    v.sysid, VEHICLE_COMPID, command, confirmation,
                    *(params[v.sysid] + [0.0] * (7 - len(params[v.sysid])))))
            confirmation = min(confirmation + 1, 255)
            self._poll(min(deadline, time.time() + RETRY), done=functools.partial(_all_acked, waiting, command))
            waiting = [v for v in waiting if command not in v.acks]
            if not waiting:
                return {s: self.by_sysid[s].acks[command] for s in params}
        raise HandshakeError(f"no COMMAND_ACK for command {command} within the handshake timeout"
                             + (f" from systems {_ids(waiting)}" if len(self.vehicles) > 1 else ""))

    def handshake(self) -> None:
        """Wait for every vehicle's HEARTBEAT, set GUIDED, arm; each answered by COMMAND_ACK, as with ArduPilot, all
        vehicles at once. PX4 enters OFFBOARD only while setpoints stream, so for PX4 the handshake only arms and
        ``stream`` asks for OFFBOARD once m_1 is out (PX4 then flies the newest setpoint it holds)."""
        t0 = time.time()
        deadline = t0 + self.cfg.handshake_timeout
        while (silent := [v for v in self.vehicles if v.heartbeat is None]):
            if time.time() >= deadline or self.stop_requested:
                raise HandshakeError(f"no HEARTBEAT from system{'s' if len(silent) > 1 else ''} {_ids(silent)} on "
                                     f"{self.cfg.connect}")
            self._poll(deadline, done=lambda: all(v.heartbeat is not None for v in self.vehicles))
        for v in self.vehicles:
            v.px4 = v.heartbeat.autopilot == m.MAV_AUTOPILOT_PX4
        set_mode = {v.sysid: [m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_GUIDED]
                    for v in self.vehicles if not v.px4}
        steps = [(m.MAV_CMD_DO_SET_MODE, set_mode, "set mode")] if set_mode else []
        for command, params, what in steps + [(m.MAV_CMD_COMPONENT_ARM_DISARM,
                                               {v.sysid: [1.0] for v in self.vehicles}, "arm")]:
            results = self._command(command, params, deadline)
            refused = {s: r for s, r in results.items() if r != m.MAV_RESULT_ACCEPTED}
            if refused:
                sysid, result = next(iter(refused.items()))
                who = "the vehicle" if len(self.vehicles) == 1 else f"vehicle {sysid}"
                raise HandshakeError(f"{who} refused to {what} (MAV_RESULT {result})")
        if self.cfg.handshake_delay > 0:
            self._poll(time.time() + self.cfg.handshake_delay)
        self.handshake_s = time.time() - t0
        self._handshake_wall = time.time()

    # ---- streaming -------------------------------------------------------------------------------------
    def stream(self) -> None:
        """m_1 .. m_N at t_0 .. t_{N-1} (a Ticker on the wall clock), then listen until t_N for the last report."""
        T = self.sc.timing.tti
        clock = self.clock
        for v in self.vehicles:
            v.generator.reset()
        scheduler = Scheduler([Ticker(T, self._generate, first=0, last=self.sc.timing.n_tti - 1)])
        while (t_next := scheduler.next_deadline()) is not None:
            self._poll(clock.wall(t_next))
            if self.stop_requested:
                return
            # One command per pass, even when late: the socket is read between any two.
            scheduler.run_until(t_next, inclusive=True)
        self._poll(clock.wall(self.sc.timing.n_tti * T) + self.cfg.uplink_wait)

    def _generate(self, j: int, t_gen: float) -> None:
        """t_{i-1} = j T: m_i (i = j + 1) for every vehicle TTI i is given (``fleet.sharing``), in system id order."""
        i = j + 1
        for v in self.vehicles:
            if v.ttis[i]:
                self._generate_for(v, i, t_gen)

    def _generate_for(self, v: ServedVehicle, i: int, t_gen: float) -> None:
        """m_i for vehicle ``v`` from p_{i-1} (``position_at``), sent to its system id."""
        clock = self.clock
        boot = clock.boot_ms(t_gen)
        # The ideal uplink: p_{i-1}, the vehicle's position at t_{i-1} (an open-loop generator does not read it,
        # and waiting for it would only make its command late).
        if getattr(v.generator, "uses_position", True):
            p_prev, stale = self.position_at(t_gen, v)
        else:
            p_prev, stale = np.array(v.positions.at(t_gen, clock) if v.positions.stamped else v.position,
                                     float), False
        v.commands_from_stale_position += stale
        velocity = np.asarray(v.generator.command(i, t_gen, p_prev.copy()), float)
        wall = time.time()
        self.endpoint.send(cc_message(velocity, boot, target_system=v.sysid, target_component=VEHICLE_COMPID))
        if v.px4 and v.acks.get(m.MAV_CMD_DO_SET_MODE) != m.MAV_RESULT_ACCEPTED:
            # Until PX4 accepts OFFBOARD (a DENIED can come when the mode command overtakes m_1 in the link).
            v.acks.pop(m.MAV_CMD_DO_SET_MODE, None)
            self.endpoint.send(m.MAVLink_command_long_message(
                v.sysid, VEHICLE_COMPID, m.MAV_CMD_DO_SET_MODE, 0, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD,
                0, 0, 0, 0, 0))
        if self.cfg.rearm:
            v._offboard_accepted_once = v._offboard_accepted_once or \
                v.acks.get(m.MAV_CMD_DO_SET_MODE) == m.MAV_RESULT_ACCEPTED
            self._rearm_if_needed(v)
        rec = {"i": i, "t_gen": t_gen, "time_boot_ms": boot, "v": [float(x) for x in velocity],
               "p_prev": [float(x) for x in p_prev], "p_prev_stale": bool(stale), "wall_send": wall,
               "send_late_us": 1e6 * (wall - clock.wall(t_gen))}
        if len(self.vehicles) > 1:
            rec["sysid"] = v.sysid
        v.send_late_us.append(rec["send_late_us"])
        v.last_sent = rec
        if self.log is not None:
            self.log.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def _rearm_if_needed(self, v: ServedVehicle) -> None:
        """A vehicle that rebooted mid-run comes back disarmed in its initial mode: send the set-mode and arm
        commands again, without waiting for their ACKs (the stream must not stall), at most every RETRY s."""
        hb = v.heartbeat
        if hb is None or hb is v._rearm_hb or time.time() < v._rearm_wall + RETRY \
                or v.heartbeat_wall <= self._handshake_wall:
            return      # one try per HEARTBEAT that shows the need, heard after the handshake armed it
        if v.px4 and v._offboard_accepted_once is False:
            return      # PX4's first OFFBOARD is the stream's own business (see stream)
        guided = (hb.custom_mode >> 16) & 0xFF == PX4_OFFBOARD if v.px4 else hb.custom_mode == ARDUCOPTER_GUIDED
        if hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED and guided:
            return
        v._rearm_wall = time.time()
        v._rearm_hb = hb
        v.rearms += 1
        if not guided:
            self.endpoint.send(m.MAVLink_command_long_message(
                v.sysid, VEHICLE_COMPID, m.MAV_CMD_DO_SET_MODE, 0, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                PX4_OFFBOARD if v.px4 else ARDUCOPTER_GUIDED, 0, 0, 0, 0, 0))
        self.endpoint.send(m.MAVLink_command_long_message(v.sysid, VEHICLE_COMPID, m.MAV_CMD_COMPONENT_ARM_DISARM,
                                                          0, 1.0, 0, 0, 0, 0, 0, 0))

    def _fix_epoch(self) -> float:
        """The epoch: ``--epoch`` as given, or the handshake's end + epoch_margin (not before epoch_not_before),
        in whole µs, the precision of the announcement."""
        if self.cfg.epoch is not None:
            self.epoch.offer(self.cfg.epoch, COMMAND_LINE)
        else:
            self.epoch.offer(epoch_in_us(max(time.time() + self.cfg.epoch_margin, self.cfg.epoch_not_before or 0.0)),
                             HANDSHAKE)
        return self.epoch.clock.epoch

    def run(self, on_epoch=None) -> dict:
        """Handshake, fix the epoch (``on_epoch(epoch)`` is told it), stream; returns the summary."""
        out = Path(self.cfg.out) if self.cfg.out else None
        if out is not None:
            self.log = open(out / "bs.jsonl", "w", buffering=1)
        error = None
        try:
            self.handshake()
            epoch = self._fix_epoch()
            if self.epoch_source == COMMAND_LINE and time.time() > epoch:
                raise HandshakeError(f"the handshake ended {time.time() - epoch:.2f} s after the epoch; "
                                     "give a later --epoch, or none (the BS then fixes it)")
            self.next_announce = time.time()
            self._announce()
            if on_epoch is not None:
                on_epoch(epoch)
            self.stream()
        except HandshakeError as e:
            error = None if self.stopped_by else str(e)     # a signal ended the wait: partial, not a failure
        finally:
            summary = self.summary(error)
            if self.log is not None:
                self.log.close()
            if out is not None:
                write_json_atomic(out / "bs.json", summary)
            self.endpoint.close()
        return summary

    def summary(self, error: str | None) -> dict:
        """bs.json: the run's counts, added over the vehicles, and each vehicle's (``vehicles``)."""
        vehicles = [v.summary() for v in self.vehicles]
        late = np.concatenate([np.asarray(v.send_late_us, dtype=float) for v in self.vehicles])
        due = sum(v["commands_due"] for v in vehicles)
        return {"partial": self.stopped_by is not None, "stopped_by": self.stopped_by,
                "commands_sent": late.size, "n_tti": self.sc.timing.n_tti, "commands_due": due,
                "complete": error is None and late.size == due and not self.stop_requested,
                "error": error, "handshake_s": self.handshake_s,
                "commands_from_stale_position": sum(v["commands_from_stale_position"] for v in vehicles),
                "position_reports_stamped": sum(v["position_reports_stamped"] for v in vehicles),
                "position_stamps_refused": sum(v["position_stamps_refused"] for v in vehicles),
                "epoch": self.clock.epoch if self.clock else None, "epoch_source": self.epoch_source,
                "epoch_announcements": self.announcements,
                "send_late_us_p50": float(np.percentile(late, 50)) if late.size else None,
                "send_late_us_p99": float(np.percentile(late, 99)) if late.size else None,
                "bad_frames": self.endpoint.bad_frames,
                "frames_dropped_malformed": dict(sorted(self.endpoint.bad_reasons.items())),
                "rearms": sum(v["rearms"] for v in vehicles),
                "send_errors": self.endpoint.send_errors, "stream": self.endpoint.stream_counts(),
                "vehicles": vehicles}


def _all_acked(vehicles, command: int) -> bool:
    return all(command in v.acks for v in vehicles)


def _ids(vehicles) -> str:
    return ", ".join(str(v.sysid) for v in vehicles)


def release_floor(channel: A2GChannel, position) -> float:
    """The earliest a command's first repetition can decode after its generation, emulated seconds: t_CC (Eq. 4) of
    a LoS transmission at ``position`` in a fade exceeded once in a million draws (``FADE_QUANTILE``)."""
    return channel.transmission_time(channel.mean_snr(position, True) * FADE_QUANTILE)
