"""The vehicle stub's runtime: one UDP endpoint, the shared clock, and the capabilities wired together.

Model events (TTI starts and ends) run at exact emulated times; a C&C is placed on the shared clock at the kernel's
receive stamp, after every model event due before it, so the queue sees events in the order the simulator would.
Wall-rate streams (HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, LOCAL_POSITION_NED at a steady rate) run beside them.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from gsrc_mav.clock import SharedClock
from gsrc_mav.mav_endpoint import MavEndpoint, udp_kernel_drops
from gsrc_mav.mavlink_frames import mavlink2 as m, ned_to_paper
from gsrc_mav.scenario import Scenario, SchemeSpec
from gsrc_mav.trajectories import build_trajectory

from . import telemetry
from .action import Action, Outcome
from .modes import FLAVOURS
from .offboard import Offboard
from .track import TrackWriter

SYSID, COMPID = 1, 1
_POS_IGNORED = 0b000000111    # type_mask bits: x, y, z ignored
_VEL_IGNORED = 0b000111000    # vx, vy, vz ignored
_GLOBAL_FRAMES = (m.MAV_FRAME_GLOBAL_INT, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
MAX_WAIT = 0.05               # wall seconds between checks of the stop flag


@dataclass(frozen=True)
class VehicleConfig:
    listen: str = "udpin:127.0.0.1:14560"
    epoch: float | None = None            # None: taken from the first C&C (assuming it arrived without delay)
    track: str | None = None
    summary: str | None = None
    failsafe_timeout: float | None = 3.0  # wall seconds of setpoint silence (ArduPilot GUID_TIMEOUT); None: off
    autopilot: str = "ardupilot"
    position_hz: float = 4.0              # steady LOCAL_POSITION_NED rate, wall Hz, besides every TTI end
    heartbeat_hz: float = 1.0
    status_hz: float = 1.0


class Vehicle:
    def __init__(self, sc: Scenario, scheme: SchemeSpec, cfg: VehicleConfig):
        self.sc = sc
        self.cfg = cfg
        self.tti = sc.timing.tti
        self.n_tti = sc.timing.n_tti
        self.endpoint = MavEndpoint(cfg.listen, SYSID, COMPID)
        self.action = Action(FLAVOURS[cfg.autopilot])
        self.track = TrackWriter(cfg.track)
        failsafe = None if cfg.failsafe_timeout is None else cfg.failsafe_timeout / sc.emulation.time_scale
        self.offboard = Offboard(sc, scheme, build_trajectory(sc).g(0), self.track, failsafe)
        self.clock: SharedClock | None = None
        self.epoch_source = None
        if cfg.epoch is not None:
            self._set_epoch(cfg.epoch, "command line")
        self.step = 0                         # next model step j: at t = j T, TTI j+1 starts and TTI j ends
        self.rates = {m.MAVLINK_MSG_ID_HEARTBEAT: cfg.heartbeat_hz, m.MAVLINK_MSG_ID_SYS_STATUS: cfg.status_hz,
                      m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: cfg.position_hz}
        self.next_wall = {mid: time.time() for mid in self.rates}
        self.counts = {"setpoints_received": 0, "setpoints_ignored_not_offboard": 0, "setpoints_rejected": 0,
                       "commands": 0, "position_reports": 0}
        self.stop_requested = False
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
        fs = self.offboard.failsafe_due()
        if fs is not None:
            due.append(fs)
        return self.clock.wall(min(due))

    def _run_model_until(self, t: float) -> None:
        """Every TTI boundary and failsafe due at or before emulated ``t``, in time order."""
        while True:
            t_step = self.step * self.tti if self.step <= self.n_tti else math.inf
            fs = self.offboard.failsafe_due()
            fs = math.inf if fs is None else fs
            if min(t_step, fs) > t:
                return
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
        elif kind == "COMMAND_LONG":
            if self._for_us(msg):
                self._ack(msg, self.action.command_long(msg))
        elif kind == "SET_MODE":
            if self._for_us(msg):
                self._ack(msg, self.action.set_mode_message(msg))

    def _ack(self, msg, out: Outcome) -> None:
        self.counts["commands"] += 1
        self.endpoint.send(m.MAVLink_command_ack_message(out.command, out.result, 0, 0, msg.get_srcSystem(),
                                                         msg.get_srcComponent()))
        for mid in out.send:
            self._send_stream(mid, time.time())
        if out.interval is not None:
            mid, hz = out.interval
            default = {m.MAVLINK_MSG_ID_HEARTBEAT: self.cfg.heartbeat_hz, m.MAVLINK_MSG_ID_SYS_STATUS:
                       self.cfg.status_hz, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.cfg.position_hz}[mid]
            self.rates[mid] = default if hz < 0 else hz
        if out.hold_reason is not None:
            t = self.clock.emulated(time.time()) if self.clock is not None else self.offboard.t
            self._run_model_until(t)
            self.offboard.hold(t, out.hold_reason)

    def _setpoint(self, stamp: float, msg) -> None:
        self.counts["setpoints_received"] += 1
        mask = msg.type_mask
        frame_ok = (msg.coordinate_frame == m.MAV_FRAME_LOCAL_NED if msg.get_type().endswith("LOCAL_NED")
                    else msg.coordinate_frame in _GLOBAL_FRAMES)
        v = (msg.vx, msg.vy, msg.vz)
        # Only velocity setpoints are modelled: position ignored, velocity used, finite numbers, a known frame.
        if (mask & _POS_IGNORED) != _POS_IGNORED or mask & _VEL_IGNORED or not frame_ok \
                or not all(math.isfinite(x) for x in v):
            self.counts["setpoints_rejected"] += 1
            return
        if self.clock is None:
            self._set_epoch(stamp - msg.time_boot_ms / 1000.0, "first C&C")
        if not self.action.offboard:
            self.counts["setpoints_ignored_not_offboard"] += 1
            return
        t = self.clock.emulated(stamp)
        self._run_model_until(t)
        self.offboard.setpoint(ned_to_paper(v), self.clock.from_boot_ms(msg.time_boot_ms), t, rx_wall=stamp)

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
                tmp = Path(self.cfg.summary + ".tmp")
                tmp.write_text(json.dumps(summary, indent=1) + "\n")
                tmp.replace(self.cfg.summary)      # a reader never sees half a summary
            self.endpoint.close()
        return summary

    def summary(self) -> dict:
        o = self.offboard
        e = self.endpoint
        return {"partial": self.stopped_by is not None, "stopped_by": self.stopped_by,
                **self.counts, "setpoints_accepted": o.accepted, "duplicates_dropped": o.duplicates,
                "failsafes": o.failsafes, "queue_dropped": o.uav.queue.dropped, "bad_frames": self.endpoint.bad_frames,
                "frames_in": self.endpoint.frames_in, "frames_out": self.endpoint.frames_out,
                "armed": self.action.armed, "mode": self.action.mode_name, "epoch": self.clock.epoch if self.clock
                else None, "epoch_source": self.epoch_source, "t_end": o.t, "ttis_run": min(self.step, self.n_tti),
                "position": [float(x) for x in o.position], "track_records": self.track.records,
                "kernel_drops": udp_kernel_drops(e.sock),
                "frames_dropped_malformed": dict(sorted(e.bad_reasons.items())), "frames_unknown_msgid":
                e.unknown_frames, "handler_errors": self.handler_errors, "first_handler_error": self.first_handler_error}
