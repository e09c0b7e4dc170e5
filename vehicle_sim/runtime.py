"""The vehicle stub's runtime: one UDP endpoint, the shared clock, and the capabilities wired together.

Model events (TTI starts and ends) run at exact emulated times; a C&C is placed on the shared clock at the kernel's
receive stamp, after every model event due before it, so the queue sees events in the order the simulator would.
Wall-rate streams (HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, LOCAL_POSITION_NED at a steady rate) run beside them.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from gsrc_mav.mavlink.clock import SharedClock, announced_epoch
from gsrc_mav.records import write_json_atomic
from gsrc_mav.mavlink.endpoint import MavEndpoint, udp_kernel_drops
from gsrc_mav.mavlink.frames import mavlink2 as m, ned_to_paper
from gsrc_mav.model.scenario import Scenario, SchemeSpec
from gsrc_mav.model.trajectories import build_trajectory

from . import mission, setpoints, telemetry
from .action import Action, Outcome
from .modes import FLAVOURS
from .offboard import Offboard
from .params import Params, default_params
from .telemetry import Heading, Home
from .track import TrackWriter

SYSID, COMPID = 1, 1
PARAM_LIST_GAP = 0.2          # wall seconds: PARAM_REQUEST_LIST answered at most this often (coalesced)
MAX_WAIT = 0.05               # wall seconds between checks of the stop flag
STREAM_WINDOW = 0.5           # PX4 enters OFFBOARD only with a setpoint in the last 0.5 wall s (>= 2 Hz)


@dataclass(frozen=True)
class VehicleConfig:
    listen: str = "udpin:127.0.0.1:14560"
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


def _as_command_long(msg) -> SimpleNamespace:
    """COMMAND_INT's params 1-4 are COMMAND_LONG's; x, y, z stand in params 5-7 (none of our commands reads them
    as coordinates), so one set of handlers serves both."""
    return SimpleNamespace(command=msg.command, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                           param4=msg.param4, param5=float(msg.x), param6=float(msg.y), param7=float(msg.z))


class Vehicle:
    def __init__(self, sc: Scenario, scheme: SchemeSpec, cfg: VehicleConfig):
        self.sc = sc
        self.cfg = cfg
        self.tti = sc.timing.tti
        self.n_tti = sc.timing.n_tti
        self.endpoint = MavEndpoint(cfg.listen, SYSID, COMPID)
        self.action = Action(FLAVOURS[cfg.autopilot], self._setpoints_streaming)
        self.heading = Heading()
        self.last_setpoint_wall: float | None = None
        speed = max(abs(v) for v in (*sc.actions.vx, *sc.actions.vy))
        self.params = Params(default_params(cfg.autopilot, SYSID, cfg.failsafe_timeout, speed))
        self.signing = None
        if cfg.signing_key is not None:
            from gsrc_mav.mavlink.signing import Signing

            self.signing = Signing(cfg.signing_key)
            self.signing.attach(self.endpoint)
        self.track = TrackWriter(cfg.track)
        failsafe = None if cfg.failsafe_timeout is None else cfg.failsafe_timeout / sc.emulation.time_scale
        self.offboard = Offboard(sc, scheme, build_trajectory(sc).g(0), self.track, failsafe)
        self.queue_kind = scheme.queue
        self.clock: SharedClock | None = None
        self.epoch_source = None
        if cfg.epoch is not None:
            self._set_epoch(cfg.epoch, "command line")
        self.step = 0                         # next model step j: at t = j T, TTI j+1 starts and TTI j ends
        self.default_rates = {**telemetry.DEFAULT_RATES, m.MAVLINK_MSG_ID_HEARTBEAT: cfg.heartbeat_hz,
                              m.MAVLINK_MSG_ID_SYS_STATUS: cfg.status_hz,
                              m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: cfg.position_hz}
        self.rates = dict(self.default_rates)
        self.next_wall = {mid: time.time() for mid in self.rates}
        self.counts = {"setpoints_received": 0, "setpoints_ignored_not_offboard": 0, "setpoints_rejected": 0,
                       **{f"setpoints_rejected_{r}": 0 for r in setpoints.REASONS},
                       "setpoints_flown_on_entry": 0, "commands": 0, "position_reports": 0, "params_sent": 0,
                       "streams_requested": 0}
        self._held = None
        self.stop_requested = False
        self._param_list_wall = -math.inf     # wall time of the last PARAM_REQUEST_LIST answered
        self.counts["param_lists_coalesced"] = 0
        self.stopped_by: str | None = None    # the signal's name when one stopped the vehicle: the run is partial
        self.handler_errors = 0               # frames whose handling raised: counted, the vehicle carries on
        self.first_handler_error: str | None = None

    # ---- the clock -------------------------------------------------------------------------------------
    def _set_epoch(self, epoch: float, source: str) -> None:
        self.clock = SharedClock(epoch, self.sc.emulation.time_scale)
        self.epoch_source = source
        self.track.write({"event": "epoch", "epoch": epoch, "source": source,
                          "time_scale": self.sc.emulation.time_scale})

    def _next_model_wall(self) -> float:
        if self.clock is None or self.step > self.n_tti:
            return math.inf
        due = [self.step * self.tti]
        for extra in (self.offboard.failsafe_due(), self.offboard.next_spend()):
            if extra is not None:
                due.append(extra)
        return self.clock.wall(min(due))

    def _run_model_until(self, t: float) -> None:
        """Every TTI boundary and failsafe due at or before emulated ``t``, in time order."""
        while True:
            t_step = self.step * self.tti if self.step <= self.n_tti else math.inf
            fs = self.offboard.failsafe_due()
            fs = math.inf if fs is None else fs
            spend = self.offboard.next_spend()
            spend = math.inf if spend is None else spend
            if min(t_step, fs, spend) > t:
                return
            if spend < min(t_step, fs):
                # The velocity changes here: report it, so the link proxy evaluates the channel where the UAV
                # really is (it extrapolates the last report with its velocity).
                self.offboard.advance(spend)
                self._send_position(spend)
                continue
            if fs < t_step:
                self.offboard.failsafe(fs)
                continue
            j = self.step
            self.step += 1
            if j < self.n_tti:
                self.offboard.tti_start(t_step)
            self.offboard.mark(t_step, "tti_end", tti=j)
            self._send_position(t_step)

    # ---- sending ---------------------------------------------------------------------------------------
    def _send_position(self, t: float) -> None:
        boot = self.clock.boot_ms(t) if self.clock is not None else 0
        self.endpoint.send(telemetry.local_position(boot, self.offboard.position, self.offboard.velocity))
        self.counts["position_reports"] += 1

    def _send_stream(self, mid: int, now: float) -> None:
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            self.endpoint.send(telemetry.heartbeat(self.action))
        elif mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            self.endpoint.send(telemetry.sys_status(errors_comm=self.endpoint.bad_frames))
        elif mid == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if self.clock is not None and self.clock.emulated(now) >= self.offboard.t:
                self.offboard.mark(self.clock.emulated(now), "report")
            self._send_position(self.offboard.t)
        elif mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.endpoint.send(telemetry.autopilot_version())
        elif mid == m.MAVLINK_MSG_ID_HOME_POSITION:
            self.endpoint.send(telemetry.home_position(self.cfg.home, int(now * 1e6)))
        elif mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.endpoint.send(telemetry.extended_sys_state(self.action.armed))
        else:   # the position-derived streams, at the time of sending
            t, p, v = self._state_now(now)
            boot = self.clock.boot_ms(t) if self.clock is not None else 0
            if mid == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                self.endpoint.send(telemetry.global_position(boot, self.cfg.home, p, v, self.heading.at(now)))
            elif mid == m.MAVLINK_MSG_ID_GPS_RAW_INT:
                self.endpoint.send(telemetry.gps_raw(int(now * 1e6), self.cfg.home, p, v))
            elif mid == m.MAVLINK_MSG_ID_ATTITUDE:
                self.endpoint.send(telemetry.attitude(boot, self.heading.at(now), self.heading.rate))

    def _state_now(self, now: float):
        """(t, p, v) at wall ``now`` without running the model (its events keep their own order): the head flies
        on until its budget is spent, then the UAV hovers, unless an event comes first."""
        o = self.offboard
        if self.clock is None or self.clock.emulated(now) <= o.t:
            return o.t, o.position, o.velocity
        t = self.clock.emulated(now)
        head = o.uav.queue.head
        flown = min(t - o.t, head.remaining) if head is not None else 0.0
        return t, o.position + o.velocity * flown, o.velocity if flown == t - o.t else np.zeros(3)

    def _timers(self, now: float) -> None:
        for mid, hz in self.rates.items():
            if hz > 0 and now >= self.next_wall[mid]:
                self._send_stream(mid, now)
                self.next_wall[mid] = max(self.next_wall[mid] + 1.0 / hz, now)

    # ---- receiving -------------------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        return getattr(msg, "target_system", 0) in (0, SYSID)

    def _handle(self, stamp: float, msg) -> None:
        kind = msg.get_type()
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if self._for_us(msg):
                self._setpoint(stamp, msg)
        elif kind == "SYSTEM_TIME":
            epoch = announced_epoch(msg.time_unix_usec, msg.time_boot_ms)
            if epoch is not None and self.clock is None:    # --epoch wins; a running clock is never moved
                self._set_epoch(epoch, "SYSTEM_TIME")
        elif kind == "COMMAND_LONG":
            if self._for_us(msg):
                self._ack(msg, self.action.command_long(msg))
        elif kind == "COMMAND_INT":
            if self._for_us(msg):
                self._ack(msg, self.action.command_long(_as_command_long(msg)))
        elif kind == "SET_MODE":
            if self._for_us(msg):
                self._ack(msg, self.action.set_mode_message(msg))
        elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if kind == "PARAM_REQUEST_LIST" and self._for_us(msg):
                # One request is answered with every parameter: a flood of requests would be amplified that many
                # times (found by bench load). A request within PARAM_LIST_GAP of the last answered one is
                # covered by that answer and coalesced, as an autopilot restarts its one param stream.
                if stamp < self._param_list_wall + PARAM_LIST_GAP:
                    self.counts["param_lists_coalesced"] += 1
                    return
                self._param_list_wall = stamp
            if self._for_us(msg):
                handler = {"PARAM_REQUEST_LIST": self.params.request_list,
                           "PARAM_REQUEST_READ": self.params.request_read, "PARAM_SET": self.params.set}[kind]
                for reply in handler(msg):
                    self.endpoint.send(reply)
                    self.counts["params_sent"] += 1
        elif kind == "MISSION_REQUEST_LIST":
            if self._for_us(msg):
                for reply in mission.request_list(msg):
                    self.endpoint.send(reply)
        elif kind == "REQUEST_DATA_STREAM":
            if self._for_us(msg):
                self.counts["streams_requested"] += 1
                self.rates.update(telemetry.data_stream_rates(msg.req_stream_id, msg.req_message_rate,
                                                              bool(msg.start_stop)))

    def _ack(self, msg, out: Outcome) -> None:
        self.counts["commands"] += 1
        self.endpoint.send(m.MAVLink_command_ack_message(out.command, out.result, 0, 0, msg.get_srcSystem(),
                                                         msg.get_srcComponent()))
        for mid in out.send:
            self._send_stream(mid, time.time())
        if out.interval is not None:
            mid, hz = out.interval
            self.rates[mid] = self.default_rates[mid] if hz < 0 else hz
        if out.entered_offboard and self.action.offboard and self.action.flavour.offboard_needs_stream \
                and self._held is not None:
            stamp, held, sp = self._held
            self._held = None
            if time.time() - stamp <= STREAM_WINDOW:
                self.counts["setpoints_flown_on_entry"] += 1
                self._fly(max(stamp, time.time()), held, sp)
        if out.hold_reason is not None:
            t = self.clock.emulated(time.time()) if self.clock is not None else self.offboard.t
            self._run_model_until(t)
            self.offboard.hold(t, out.hold_reason)
            self.heading.stop(time.time())

    def _setpoints_streaming(self) -> bool:
        return self.last_setpoint_wall is not None and time.time() - self.last_setpoint_wall <= STREAM_WINDOW

    def _setpoint(self, stamp: float, msg) -> None:
        self.counts["setpoints_received"] += 1
        sp = setpoints.read(msg, self.heading.at(stamp))
        if isinstance(sp, str):
            self.counts["setpoints_rejected"] += 1
            self.counts[f"setpoints_rejected_{sp}"] += 1
            return
        if self.clock is None:
            self._set_epoch(stamp - msg.time_boot_ms / 1000.0, "first C&C")
        self.last_setpoint_wall = stamp     # the stream PX4 needs before OFFBOARD counts setpoints in any mode
        if not self.action.offboard:
            self.counts["setpoints_ignored_not_offboard"] += 1
            self._held = (stamp, msg, sp)     # PX4 flies the newest streamed setpoint on entering OFFBOARD
            return
        self._fly(stamp, msg, sp)

    def _fly(self, stamp: float, msg, sp: setpoints.Setpoint) -> None:
        t = self.clock.emulated(stamp)
        self._run_model_until(t)
        self.heading.set(stamp, sp.yaw, sp.yaw_rate)
        # A copy of the same frame (a repetition) has the same source, sequence number, stamp and content.
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq(), msg.time_boot_ms, sp.velocity_ned)
        if self.offboard.setpoint(ned_to_paper(sp.velocity_ned), self.clock.from_boot_ms(msg.time_boot_ms), t,
                                  key=key, rx_wall=stamp):
            self._send_position(t)   # a new velocity from here on (see _run_model_until)

    # ---- the loop --------------------------------------------------------------------------------------
    def run(self) -> dict:
        try:
            while not self.stop_requested:
                deadline = min([self._next_model_wall(), time.time() + MAX_WAIT]
                               + [w for mid, w in self.next_wall.items() if self.rates[mid] > 0])
                self.endpoint.wait(deadline)
                had_peer = self.endpoint.peer is not None
                for stamp, msg in self.endpoint.receive():
                    try:
                        self._handle(stamp, msg)
                    except Exception as e:   # one bad frame must not take the vehicle down; the count shows it
                        self.handler_errors += 1
                        self.first_handler_error = self.first_handler_error or f"{msg.get_type()}: {e!r}"
                if not had_peer and self.endpoint.peer is not None:
                    self._send_stream(m.MAVLINK_MSG_ID_HEARTBEAT, time.time())  # greet a new GCS at once
                now = time.time()
                if self.clock is not None:
                    self._run_model_until(self.clock.emulated(now))
                self._timers(now)
        finally:
            summary = self.summary()
            self.track.close()
            if self.cfg.summary:
                write_json_atomic(self.cfg.summary, summary)
            self.endpoint.close()
        return summary

    def summary(self) -> dict:
        o = self.offboard
        e = self.endpoint
        return {"partial": self.stopped_by is not None, "stopped_by": self.stopped_by,
                "autopilot": self.cfg.autopilot, "queue": self.queue_kind, **self.counts,
                "setpoints_accepted": o.accepted, "duplicates_dropped": o.duplicates,
                "failsafes": o.failsafes, "queue_dropped": o.uav.queue.dropped, "bad_frames": self.endpoint.bad_frames,
                **(self.signing.counts() if self.signing is not None else {}),
                "frames_in": self.endpoint.frames_in, "frames_out": self.endpoint.frames_out,
                "armed": self.action.armed, "mode": self.action.mode_name, "epoch": self.clock.epoch if self.clock
                else None, "epoch_source": self.epoch_source, "t_end": o.t, "ttis_run": min(self.step, self.n_tti),
                "position": [float(x) for x in o.position], "track_records": self.track.records,
                "kernel_drops": udp_kernel_drops(e.sock),
                "frames_dropped_malformed": dict(sorted(e.bad_reasons.items())), "frames_unknown_msgid":
                e.unknown_frames, "handler_errors": self.handler_errors, "first_handler_error": self.first_handler_error}
