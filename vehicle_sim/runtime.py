"""The vehicle stub's runtime: one UDP endpoint, the shared clock, and the capabilities wired together.

Model events (TTI starts and ends, the failsafe, the fence, spent budgets) are processes of one
:class:`~gsrc_mav.scheduling.Scheduler` on the wall clock and run at their exact emulated times; a C&C is placed on
the shared clock at the kernel's receive stamp, after every model event due at or before it, so the queue sees
events in the order the simulator would.
Wall-rate streams (HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, LOCAL_POSITION_NED at a steady rate) run beside them.

Nothing a peer sends may stop the vehicle: each frame's handling, each stream, the greeting and the model's events
are guarded (counted in ``handler_errors``, ``timer_errors``, ``model_errors``, with the first of each), a frame
that cannot be packed is counted and not sent (``telemetry_unpackable``), what it flies is bounded
(:mod:`.limits`), and a byte-identical copy of a recent datagram is not parsed again (``datagrams_repeated``). An
exception that escapes all of that still leaves a summary, marked partial, with the error.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.endpoint import MavEndpoint, wait_many
from gsrc_mav.mavlink.frames import mavlink2 as m
from gsrc_mav.mavlink.frames import ned_to_paper
from gsrc_mav.model import fleet, limits
from gsrc_mav.model.receiver import Receiver
from gsrc_mav.model.scenario import Scenario, SchemeSpec
from gsrc_mav.model.trajectories import build_trajectory
from gsrc_mav.records import write_json_atomic
from gsrc_mav.scheduling import Scheduler, Ticker

from . import action, auto, flow, mission, params, setpoints, telemetry
from .action import Action, Outcome
from .auto import Navigator
from .dispatch import Dispatch, Timer
from .mission import Missions
from .modes import FLAVOURS
from .params import Params, ParamStream, default_params, from_file, own_params
from .telemetry import Heading, Home
from .track import TrackWriter

if TYPE_CHECKING:
    from gsrc_mav.mavlink.signing import Signing

COMPID = 1                    # the autopilot's component; the system id is the config's (1..N in a fleet)
MAX_WAIT = 0.05               # wall seconds between checks of the stop flag
STEP_SLACK = 1e-3             # wall seconds: a vehicle whose work is due this soon steps (its own checks time it)
STREAM_WINDOW = 0.5           # PX4 enters OFFBOARD only with a setpoint in the last 0.5 wall s (>= 2 Hz)
# A byte-identical copy of one of the last this many datagrams is not parsed again: its frames are the original's
# (handled again, as a copy of a command must be answered again: pymavlink's pack() leaves the sequence number
# alone, so a GCS's retries can be byte-identical), so a flood of copies costs a lookup, not a parse.
REPEAT_WINDOW = 64
UNPACKABLE = (struct.error, OverflowError, ValueError)   # a field out of its type's range (int(inf), int32)
# Served as the stub uses them, whatever a parameter file says (its system id, the failsafe silence).
FIXED_PARAMS = ("SYSID_THISMAV", "GUID_TIMEOUT", "MAV_SYS_ID", "COM_OF_LOSS_T")


@dataclass(frozen=True)
class VehicleConfig:
    listen: str = "udpin:127.0.0.1:14560"
    sysid: int = 1                        # vehicle sysid - 1 of the scenario's fleet: its trajectory's offset
    epoch: float | None = None            # None: the BS's SYSTEM_TIME announcement, else the first C&C (assumed
                                          # to have arrived without delay)
    track: str | None = None
    summary: str | None = None
    failsafe_timeout: float | None = 3.0  # wall seconds of setpoint silence (ArduPilot GUID_TIMEOUT); None: off
    autopilot: str = "ardupilot"
    position_hz: float = 4.0              # steady LOCAL_POSITION_NED rate, wall Hz, besides every TTI end
    heartbeat_hz: float = 1.0
    status_hz: float = 1.0
    home: Home = Home()
    signing_key: bytes | None = field(default=None, repr=False)   # never printed, logged or written
    params_file: str | None = None        # a NAME VALUE parameter file served instead of the generated set
    param_rate: float = 200.0             # PARAM_VALUE per wall second while a list streams (params.py)
    mission_retry: float = mission.RETRY      # wall s: an upload's item re-requested (mission.py cites ArduPilot)
    mission_timeout: float = mission.TIMEOUT  # wall s without an item: the upload is cancelled


class Vehicle:
    """One vehicle: its endpoint, its model, its capabilities, composed here (as MAVSDK's core composes one plugin
    per capability); every attribute is declared below, none is added by a capability module (each module's
    ``register`` returns what the runtime keeps). Wall time is read from ``wall_now`` alone (time.time unless a
    test injects a clock), and no state is a module global."""

    sc: Scenario
    cfg: VehicleConfig
    sysid: int
    wall_now: Callable[[], float]         # wall seconds now (Unix time)
    tti: float
    n_tti: int
    queue_kind: str
    endpoint: MavEndpoint
    signing: Signing | None
    track: TrackWriter
    # The model on the shared clock: t = 0 (the epoch), the receiver (queue x kinematics x failsafe x fence), the
    # TTI ticker and the scheduler of its processes.
    epoch: EpochLatch
    offboard: Receiver
    ttis: Ticker
    scheduler: Scheduler
    # The capabilities, and the wiring between them (vehicle_sim/dispatch.py): the receive path (the clock's
    # announcement, then each capability's messages), a capability's own wall-clock work (dispatch.Timer) and its
    # streams (message id -> the message now), ticked beside the telemetry streams.
    dispatch: Dispatch
    timers: list[Timer]
    stream_messages: dict[int, Callable[[], object]]
    action: Action                        # arm, modes, commands
    params: Params
    param_stream: ParamStream             # PARAM_REQUEST_LIST's answer, a few PARAM_VALUE a tick
    missions: Missions                    # the mission protocol's stores and uploads
    navigator: Navigator                  # AUTO: flies the mission, a process of the scheduler
    flow: flow.StreamSlowdown             # ArduPilot's flow control on the radio's RADIO_STATUS
    heading: Heading
    # The telemetry streams: wall rates (Hz; 0: stopped) and each one's next wall time.
    default_rates: dict[int, float]
    rates: dict[int, float]
    next_wall: dict[int, float]
    # Setpoints: the last one's wall stamp (PX4's OFFBOARD needs a stream), the newest one held outside OFFBOARD.
    last_setpoint_wall: float | None
    _held: tuple | None
    # What the run did, and what went wrong: nothing a peer sends may stop the vehicle (the module's docstring).
    counts: dict[str, int]
    stop_requested: bool
    stopped_by: str | None                # the signal's name when one stopped the vehicle: the run is partial
    error: str | None                     # an exception that escaped the loop: the run is partial
    handler_errors: int                   # frames whose handling raised: counted, the vehicle carries on
    first_handler_error: str | None
    timer_errors: int                     # streams (and the greeting) whose sending raised
    first_timer_error: str | None
    model_errors: int                     # model events that raised: retried after MAX_WAIT, never spun on
    first_model_error: str | None
    _model_retry: float                   # wall time before which a failed model step is not retried
    first_unpackable: str | None

    def __init__(self, sc: Scenario, scheme: SchemeSpec, cfg: VehicleConfig,
                 wall_now: Callable[[], float] = time.time):
        self.sc = sc
        self.cfg = cfg
        self.wall_now = wall_now
        self.tti = sc.timing.tti
        self.n_tti = sc.timing.n_tti
        if not 1 <= cfg.sysid <= sc.fleet.vehicles:
            raise ValueError(f"system id {cfg.sysid} outside the scenario's fleet 1..{sc.fleet.vehicles} "
                             "(give --vehicles N)")
        self.sysid = cfg.sysid
        self.endpoint = MavEndpoint(cfg.listen, cfg.sysid, COMPID, repeat_window=REPEAT_WINDOW)
        self.action = Action(FLAVOURS[cfg.autopilot], self._setpoints_streaming)
        self.heading = Heading()
        self.last_setpoint_wall = None
        speeds = limits.default_speeds(cfg.autopilot, sc.actions.vx, sc.actions.vy, sc.actions.vz)
        own = own_params(cfg.autopilot, cfg.sysid, cfg.failsafe_timeout, *speeds)
        self.params = Params(default_params(cfg.autopilot, cfg.sysid, cfg.failsafe_timeout, *speeds)
                             if cfg.params_file is None else from_file(cfg.params_file, own, FIXED_PARAMS))
        self.signing = None
        if cfg.signing_key is not None:
            from gsrc_mav.mavlink.signing import Signing

            self.signing = Signing(cfg.signing_key)
            self.signing.attach(self.endpoint)
        self.track = TrackWriter(cfg.track)
        failsafe = None if cfg.failsafe_timeout is None else cfg.failsafe_timeout / sc.emulation.time_scale
        start = fleet.vehicle_target(sc, build_trajectory(sc), cfg.sysid - 1).g(0)   # p_0 of its trajectory
        self.offboard = Receiver(sc, scheme, start, self.track, failsafe,
                                 limits.from_params(cfg.autopilot, self.params.values), listener=self._model_event)
        self.queue_kind = scheme.queue
        self.epoch = EpochLatch(sc.emulation.time_scale, cfg.epoch)
        if self.clock is not None:
            self._epoch_latched()
        # Model step j at t = j T: TTI j+1 starts and TTI j ends. At equal times: the step, then the receiver's
        # own events (the failsafe, the fence, a spent budget, in that order: Receiver.fire).
        self.ttis = Ticker(self.tti, self._tti_boundary, first=0, last=self.n_tti)
        # The position at each instant the link may draw a repetition, after the events due then (docs/design.md §4).
        draws = telemetry.DrawInstants(self.tti, sc.link.t_rep, sc.k_max_of(scheme), self.n_tti,
                                       self._report_position_at)
        self.scheduler = Scheduler([self.ttis, self.offboard, draws])
        self.default_rates = {**telemetry.DEFAULT_RATES, m.MAVLINK_MSG_ID_HEARTBEAT: cfg.heartbeat_hz,
                              m.MAVLINK_MSG_ID_SYS_STATUS: cfg.status_hz,
                              m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: cfg.position_hz}
        self.rates = dict(self.default_rates)
        self.next_wall = {mid: self.wall_now() for mid in self.rates}
        self.counts = {"setpoints_received": 0, "setpoints_ignored_not_offboard": 0, "setpoints_rejected": 0,
                       **{f"setpoints_rejected_{r}": 0 for r in setpoints.REASONS},
                       "setpoints_flown_on_entry": 0, "setpoints_clamped": 0, "commands": 0, "position_reports": 0,
                       "position_reports_stamped": 0, "params_sent": 0, "param_lists_coalesced": 0,
                       "streams_requested": 0, "telemetry_unpackable": 0}
        self._held = None
        self.stop_requested = False
        self.stopped_by = None
        self.error = None
        self.handler_errors, self.first_handler_error = 0, None
        self.timer_errors, self.first_timer_error = 0, None
        self.model_errors, self.first_model_error = 0, None
        self._model_retry = -math.inf
        self.first_unpackable = None
        self.dispatch = Dispatch(cfg.sysid, COMPID)
        self.timers = []
        self.stream_messages = {}
        self.dispatch.register("SYSTEM_TIME", self._system_time)
        self.flow = flow.StreamSlowdown()
        for capability in (setpoints, action, telemetry, flow):
            capability.register(self.dispatch, self)
        self.param_stream = params.register(self.dispatch, self)
        self.missions = mission.register(self.dispatch, self)
        # After the TTI ticker, the receiver and the draws in the scheduler: a leg starts after the model's own
        # events at the same instant.
        self.navigator = auto.register(self, self.missions)

    # ---- the clock -------------------------------------------------------------------------------------
    @property
    def clock(self) -> SharedClock | None:
        return self.epoch.clock

    @property
    def epoch_source(self) -> str | None:
        return self.epoch.source

    def latch_epoch(self, wall: float, source: str) -> None:
        """t = 0 at ``wall``, learned from ``source``, unless an epoch is latched already."""
        if self.epoch.offer(wall, source):
            self._epoch_latched()

    def _epoch_latched(self) -> None:
        self.track.write({"event": "epoch", "epoch": self.clock.epoch, "source": self.epoch_source,
                          "time_scale": self.sc.emulation.time_scale})

    def _next_model_wall(self) -> float:
        return max(self.scheduler.next_wall(self.clock), self._model_retry)

    def _run_model_until(self, t: float) -> None:
        """Every model event due at or before emulated ``t``, in time order."""
        self.scheduler.run_until(t, inclusive=True)

    def _tti_boundary(self, j: int, t: float) -> None:
        if j < self.n_tti:
            self.offboard.tti_start(t)
        self.offboard.mark(t, "tti_end", tti=j)
        self._send_position(t)

    def _model_event(self, event: str, t: float) -> None:
        if event in ("spent", "fence", "failsafe", "disarm", "mode_change"):
            # The velocity changes here: report it, so the link proxy evaluates the channel where the UAV
            # really is (it carries each report on along its velocity until the next).
            self._send_position(t)

    # ---- sending ---------------------------------------------------------------------------------------
    def send(self, what, *args) -> None:
        """Send a message, or build one (``what(*args)``) and send it; one whose fields do not fit their types is
        counted, not sent (a GCS would rather miss one frame than lose the vehicle)."""
        try:
            self.endpoint.send(what(*args) if callable(what) else what)
        except UNPACKABLE as e:
            self.counts["telemetry_unpackable"] += 1
            name = getattr(what, "__name__", type(what).__name__)
            self.first_unpackable = self.first_unpackable or f"{name}: {e!r}"

    def _send_position(self, t: float) -> None:
        boot = self.clock.boot_ms(t) if self.clock is not None else 0
        self.send(telemetry.local_position, boot, self.offboard.position, self.offboard.velocity)
        self.counts["position_reports"] += 1
        self._send_stamped(t, self.offboard.position, self.offboard.velocity)

    def _report_position_at(self, t: float) -> None:
        """The UAV's (p, v) at ``t`` for the link proxy alone (no track record, no LOCAL_POSITION_NED): the events
        due by ``t`` have fired, so the head flies on to it."""
        self._send_stamped(t, *self.offboard.predict(t))

    def _send_stamped(self, t: float, p, v) -> None:
        # On the shared clock, and only from t = 0 on: a report before the epoch would be stamped in the future
        # (1 ms of slack for the float rounding of wall(emulated(now)), far below the epoch margin).
        if self.clock is not None and self.clock.wall(t) <= self.wall_now() + 1e-3:
            self.send(telemetry.position_report, self.clock, t, p, v)
            self.counts["position_reports_stamped"] += 1

    def _send_stream(self, mid: int, now: float) -> None:
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            self.send(telemetry.heartbeat, self.action)
        elif mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            self.send(telemetry.sys_status, 0, self.endpoint.bad_frames)
        elif mid == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if self.clock is not None and self.clock.emulated(now) >= self.offboard.t:
                self.offboard.mark(self.clock.emulated(now), "report")
            self._send_position(self.offboard.t)
        elif mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.send(telemetry.autopilot_version, self.sysid)
        elif mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            self.send(telemetry.home_position, self.cfg.home, int(now * 1e6))
        elif mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.send(telemetry.extended_sys_state, self.action.armed)
        elif mid in self.stream_messages:
            self.send(self.stream_messages[mid])
        else:   # the position-derived streams, at the time of sending
            t, p, v = self._state_now(now)
            boot = self.clock.boot_ms(t) if self.clock is not None else 0
            if mid == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                self.send(telemetry.global_position, boot, self.cfg.home, p, v, self.heading.at(now))
            elif mid == m.MAVLINK_MSG_ID_GPS_RAW_INT:
                self.send(telemetry.gps_raw, int(now * 1e6), self.cfg.home, p, v)
            elif mid == m.MAVLINK_MSG_ID_ATTITUDE:
                self.send(telemetry.attitude, boot, self.heading.at(now), self.heading.rate)

    def _state_now(self, now: float):
        """(t, p, v) at wall ``now`` without running the model (its events keep their own order): the head flies
        on until its budget is spent or the envelope's edge is reached, then the UAV hovers, unless an event
        comes first."""
        o = self.offboard
        if self.clock is None or self.clock.emulated(now) <= o.t:
            return o.t, o.position, o.velocity
        t = self.clock.emulated(now)
        return (t, *o.predict(t))

    def _guarded(self, kind: str, what: str, fn, *args) -> bool:
        """Run one timer or model step; an exception is counted as ``{kind}_errors`` (the first one kept), never
        raised. True if it ran through."""
        try:
            fn(*args)
            return True
        except Exception as e:
            setattr(self, f"{kind}_errors", getattr(self, f"{kind}_errors") + 1)
            first = f"first_{kind}_error"
            setattr(self, first, getattr(self, first) or f"{what}: {e!r}")
            return False

    def _timers(self, now: float) -> None:
        for mid, hz in self.rates.items():
            if hz > 0 and now >= self.next_wall[mid]:
                # The next time is set first: a stream that fails is retried at its rate, not spun on.
                self.next_wall[mid] = max(self.next_wall[mid] + 1.0 / hz + self.flow.at(now), now)
                self._guarded("timer", m.mavlink_map[mid].msgname if mid in m.mavlink_map else str(mid),
                              self._send_stream, mid, now)
        for timer in self.timers:
            due = timer.next_wall()
            if due is not None and now >= due:
                self._guarded("timer", timer.name, timer.fire, now)

    # ---- receiving -------------------------------------------------------------------------------------
    def _system_time(self, _stamp: float, msg) -> None:
        if self.epoch.announced(msg.time_unix_usec, msg.time_boot_ms):
            self._epoch_latched()

    def ack(self, msg, out: Outcome) -> None:
        """COMMAND_ACK for a command, then what its outcome asks of the runtime."""
        self.counts["commands"] += 1
        self.send(m.MAVLink_command_ack_message, out.command, out.result, 0, 0, msg.get_srcSystem(),
                  msg.get_srcComponent())
        for mid in out.send:
            self._send_stream(mid, self.wall_now())
        if out.interval is not None:
            mid, hz = out.interval
            self.rates[mid] = self.default_rates[mid] if hz < 0 else hz
        if out.entered_offboard and self.action.offboard and self.action.flavour.offboard_needs_stream \
                and self._held is not None:
            stamp, held, sp, key = self._held
            self._held = None
            if self.wall_now() - stamp <= STREAM_WINDOW:
                self.counts["setpoints_flown_on_entry"] += 1
                self._fly(max(stamp, self.wall_now()), held, sp, key)
        if out.hold_reason is not None:
            t = self.clock.emulated(self.wall_now()) if self.clock is not None else self.offboard.t
            self._run_model_until(t)
            self.offboard.hold(t, out.hold_reason)
            self.heading.stop(self.wall_now())

    def _setpoints_streaming(self) -> bool:
        return self.last_setpoint_wall is not None and self.wall_now() - self.last_setpoint_wall <= STREAM_WINDOW

    def setpoint(self, stamp: float, msg) -> None:
        self.counts["setpoints_received"] += 1
        # A copy of a frame already flown (a repetition, a flood of copies) has the same source, sequence number,
        # stamp and content: recognised here, before it is read or the model runs.
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq(), msg.time_boot_ms, msg.type_mask,
               msg.coordinate_frame, msg.vx, msg.vy, msg.vz)
        if self.offboard.is_copy(key):
            self.last_setpoint_wall = stamp
            return
        sp = setpoints.read(msg, self.heading.at(stamp))
        if isinstance(sp, str):
            self.counts["setpoints_rejected"] += 1
            self.counts[f"setpoints_rejected_{sp}"] += 1
            return
        if self.clock is None and self.epoch.first_cc(stamp, msg.time_boot_ms):
            self._epoch_latched()
        self.last_setpoint_wall = stamp     # the stream PX4 needs before OFFBOARD counts setpoints in any mode
        if not self.action.offboard:
            self.counts["setpoints_ignored_not_offboard"] += 1
            self._held = (stamp, msg, sp, key)     # PX4 flies the newest streamed setpoint on entering OFFBOARD
            return
        self._fly(stamp, msg, sp, key)

    def _fly(self, stamp: float, msg, sp: setpoints.Setpoint, key) -> None:
        t = self.clock.emulated(stamp)
        self._run_model_until(t)
        # Flown within the autopilot's limits, as GUIDED / OFFBOARD would: 1e38 m/s is flown at WPNAV_SPEED.
        velocity, clamped = limits.bound_velocity(ned_to_paper(sp.velocity_ned), self.offboard.limits)
        yaw_rate, clamped_rate = limits.bound_yaw_rate(sp.yaw_rate)
        self.counts["setpoints_clamped"] += clamped or clamped_rate
        self.heading.set(stamp, sp.yaw, yaw_rate)
        if self.offboard.setpoint(velocity, self.clock.from_boot_ms(msg.time_boot_ms), t,
                                  key=key, rx_wall=stamp, src=[msg.get_srcSystem(), msg.get_srcComponent()]):
            self._send_position(t)   # a new velocity from here on (see _run_model_until)

    # ---- the loop --------------------------------------------------------------------------------------
    def run(self) -> dict:
        return run_vehicles([self])[0]

    def next_wake(self) -> float:
        """The wall time of this vehicle's next own work (a model event, a stream, a timer), MAX_WAIT at most."""
        return min([self._next_model_wall(), self.wall_now() + MAX_WAIT]
                   + [w for mid, w in self.next_wall.items() if self.rates[mid] > 0]
                   + [w for timer in self.timers if (w := timer.next_wall()) is not None])

    def step(self) -> None:
        """What has come in, then the model's events and the streams due by now."""
        had_peer = self.endpoint.peer is not None
        for stamp, msg in self.endpoint.receive():
            try:
                self.dispatch(stamp, msg)
            except Exception as e:   # one bad frame must not take the vehicle down; the count shows it
                self.handler_errors += 1
                self.first_handler_error = self.first_handler_error or f"{msg.get_type()}: {e!r}"
        if not had_peer and self.endpoint.peer is not None:   # greet a new GCS at once
            self._guarded("timer", "HEARTBEAT", self._send_stream, m.MAVLINK_MSG_ID_HEARTBEAT, self.wall_now())
        now = self.wall_now()
        if self.clock is not None and now >= self._model_retry:
            if not self._guarded("model", "model step", self._run_model_until, self.clock.emulated(now)):
                self._model_retry = now + MAX_WAIT
        self._timers(now)

    def finish(self) -> dict:
        """The summary (written to ``summary``), the track and the endpoint closed."""
        summary = self.summary()
        self.track.close()
        if self.cfg.summary:
            write_json_atomic(self.cfg.summary, summary)
        self.endpoint.close()
        return summary

    def summary(self) -> dict:
        o = self.offboard
        e = self.endpoint
        return {"partial": self.stopped_by is not None or self.error is not None, "stopped_by": self.stopped_by,
                "error": self.error,
                "autopilot": self.cfg.autopilot, "queue": self.queue_kind, **self.counts,
                "setpoints_accepted": o.accepted, "duplicates_dropped": o.duplicates,
                "failsafes": o.failsafes, "queue_dropped": o.uav.queue.dropped, "bad_frames": self.endpoint.bad_frames,
                "fence_stops": o.fence_stops, "limits": asdict(o.limits),
                **self.missions.counts,
                "param_sets_not_finite": self.params.sets_not_finite, "param_sets_unknown": self.params.sets_unknown,
                "datagrams_repeated": e.recent.hits, "first_unpackable": self.first_unpackable,
                "timer_errors": self.timer_errors, "first_timer_error": self.first_timer_error,
                "model_errors": self.model_errors, "first_model_error": self.first_model_error,
                **(self.signing.counts() if self.signing is not None else {}),
                "frames_in": self.endpoint.frames_in, "frames_out": self.endpoint.frames_out,
                "armed": self.action.armed, "mode": self.action.mode_name, "epoch": self.clock.epoch if self.clock
                else None, "epoch_source": self.epoch_source, "t_end": o.t, "ttis_run": min(self.ttis.j, self.n_tti),
                "position": [float(x) for x in o.position], "track_records": self.track.records,
                "aoi_at_start": o.uav.aoi_stats.summary(),     # every command of the run, in constant memory
                "kernel_drops": e.kernel_drops(), "stream": e.stream_counts(), "send_errors": e.send_errors,
                "frames_dropped_malformed": dict(sorted(e.bad_reasons.items())), "frames_unknown_msgid":
                e.unknown_frames, "frames_addressed_elsewhere": self.dispatch.addressed_elsewhere,
                "handler_errors": self.handler_errors,
                "first_handler_error": self.first_handler_error}


def run_vehicles(vehicles: list[Vehicle]) -> list[dict]:
    """Run vehicles in one loop until every one is asked to stop, as ArduPilot's SITL runs instances: one wait on
    every endpoint, then each vehicle whose endpoint has data or whose own work is due steps; returns their
    summaries. An exception that escapes marks every vehicle's summary partial with the error."""
    endpoints = [v.endpoint for v in vehicles]
    wake = [v.next_wake() for v in vehicles]
    try:
        while not all(v.stop_requested for v in vehicles):
            readable = wait_many(endpoints, min(wake))
            for k, v in enumerate(vehicles):
                # STEP_SLACK: a select that wakes a hair early still steps the vehicle it woke for.
                if k in readable or v.wall_now() + STEP_SLACK >= wake[k]:
                    v.step()
                    wake[k] = v.next_wake()
    except BaseException as e:
        for v in vehicles:
            v.error = f"{type(e).__name__}: {e}"
        raise
    finally:
        summaries = [v.finish() for v in vehicles]
    return summaries
