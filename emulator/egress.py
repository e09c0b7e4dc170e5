"""A receiver queue at the proxy's vehicle-side egress, for an autopilot that has none (ArduPilot, PX4).

The C&C frames the link delivers do not go to the autopilot as they are: they enter the scheme's receiver queue
(``latest`` or ``vaqom``; :mod:`gsrc_mav.model.queues`), run by the very object the vehicle stub runs
(:class:`gsrc_mav.model.receiver.Receiver`: the queue x the kinematics), with the TTI starts, on the one
:class:`~gsrc_mav.scheduling.Scheduler` over the shared clock. Whenever the queue
re-ranks (a TTI start, an arrival, a spent head) and at a refresh rate, the autopilot gets the head command's
velocity as a fresh velocity-only SET_POSITION_TARGET_LOCAL_NED (zero velocity, i.e. hover, when the queue is
empty), stamped with the head's generation time. So a plain autopilot, which flies the newest setpoint it got,
flies what a VA-QOM receiver would.

These are new frames from the proxy (system 255, component MAV_COMP_ID_UDP_BRIDGE), not the GCS's: they cannot
carry the GCS's MAVLink 2 signature. Signing and the egress queue combine only when the proxy is given the key
(``--signing-key``), and then the proxy signs its frames itself.

Between the autopilot's position reports the queue's position is dead-reckoned from the velocity it commands; each
LOCAL_POSITION_NED report re-anchors it (VA-QOM's Eqs. 19-21 need p(t) and p(t_gen)).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.frames import VELOCITY_TYPE_MASK, paper_to_ned
from gsrc_mav.model.receiver import SEEN_WINDOW, Receiver
from gsrc_mav.model.scenario import Scenario
from gsrc_mav.scheduling import Scheduler, Ticker

from . import frames as fr

EGRESS_SYSID = 255
EGRESS_COMPID = 240          # MAV_COMP_ID_UDP_BRIDGE
EGRESS_LINK_ID = 7           # the proxy's own signing stream, apart from the GCS's
QUEUE_KINDS = ("latest", "vaqom")
_REASONS = {"tti_start", "arrival", "spent", "failsafe"}
EMITTED_KEEP = 4096          # the newest setpoints sent, kept for a reader (a test, a debugger): seconds of them


@dataclass(frozen=True)
class Emitted:
    """One setpoint the egress sent: emulated time, paper-frame velocity, why, and the head's command index."""

    t: float
    velocity: tuple[float, float, float]
    reason: str
    i: int | None


class EgressQueue:
    """Runs ``kind``'s receiver queue on the shared clock and turns its head into setpoint frames via ``send``."""

    def __init__(self, sc: Scenario, kind: str, send, epoch: EpochLatch, refresh_hz: float = 4.0, signing=None):
        if kind not in QUEUE_KINDS:
            raise ValueError(f"egress queue: expected one of {', '.join(QUEUE_KINDS)}, got {kind!r}")
        self.tti = sc.timing.tti
        self.kind = kind
        self.send = send                       # bytes -> bool
        self.refresh = 1.0 / refresh_hz if refresh_hz > 0 else math.inf
        self.mav = fr.dialect.MAVLink(None, srcSystem=EGRESS_SYSID, srcComponent=EGRESS_COMPID)
        if signing is not None:
            signing.attach(self.mav)
        scheme = replace(sc.scheme("tucf"), queue=kind)
        self.offboard = Receiver(sc, scheme, sc.trajectory.p0, listener=self._event)
        self.epoch = epoch                     # the proxy's: its clock is the egress queue's
        self.clock: SharedClock | None = None  # the latch's, from start() on
        self.target = (1, 1)
        self.ttis = Ticker(self.tti, lambda j, t: self.offboard.tti_start(t))   # TTI j+1 starts at j T
        self.scheduler = Scheduler([self.ttis, self.offboard])
        # The refresh is a wall-rate stream for the autopilot's own setpoint timeout, not a model event.
        self.next_refresh_wall = math.inf
        self.emitted: deque[Emitted] = deque(maxlen=EMITTED_KEEP)   # the setpoints sent, newest kept
        self.counts = {"arrivals": 0, "sent": 0, "send_failed": 0, "anchors": 0,
                       **{f"sent_{r}": 0 for r in sorted(_REASONS | {"refresh"})}}

    # ---- the shared clock -------------------------------------------------------------------------
    def start(self, wall_now: float) -> bool:
        """Whether the clock is known; the first call that finds it latched (--epoch, SYSTEM_TIME, the first C&C)
        starts the TTIs from the current TTI on."""
        if self.clock is not None:
            return True
        clock = self.epoch.clock
        if clock is None:
            return False
        self.clock = clock
        t = max(0.0, clock.emulated(wall_now))
        self.ttis.j = int(math.floor(t / self.tti + 1e-9))     # the next TTI start, from the current TTI on
        self.offboard.advance(self.ttis.j * self.tti)     # the queue is empty: the UAV waits there
        self.next_refresh_wall = wall_now + self.refresh
        return True

    def next_wall(self) -> float | None:
        """The wall time of the next event: a TTI start, the head's budget running out, or the refresh."""
        if self.clock is None:
            return None
        return min(self.scheduler.next_wall(self.clock), self.next_refresh_wall)

    def run_until_wall(self, wall_now: float) -> None:
        """Every model event due by ``wall_now``, each at its emulated time, then the refresh if due."""
        if self.clock is None:
            return
        self.scheduler.run_until_wall(self.clock, wall_now)
        if wall_now >= self.next_refresh_wall:
            self._emit(max(self.offboard.t, self.clock.emulated(wall_now)), "refresh")

    # ---- inputs -----------------------------------------------------------------------------------
    def arrival(self, frame: bytes, t_arrival: float, wall_now: float) -> bool:
        """A C&C frame the link delivered at emulated ``t_arrival``; False if it is no velocity setpoint."""
        try:
            msg = fr.decode(frame)
            v = (float(msg.vx), float(msg.vy), float(msg.vz))
            t_gen = self.clock.from_boot_ms(int(msg.time_boot_ms))
        except Exception:
            return False
        if not all(math.isfinite(x) for x in v):
            return False
        self.target = (int(msg.target_system), int(msg.target_component))
        self.run_until_wall(min(wall_now, self.clock.wall(t_arrival)))   # model events before it, in time order
        self.counts["arrivals"] += 1
        self.offboard.setpoint(np.array([v[0], v[1], -v[2]]), min(t_gen, t_arrival), t_arrival,
                               key=(bytes(frame),))
        return True

    def anchor(self, position_paper, wall: float) -> None:
        """The autopilot's own position report re-anchors the queue's p(t)."""
        if self.clock is None:
            return
        t = self.clock.emulated(wall)
        if t < self.offboard.t:
            return
        self.run_until_wall(wall)
        self.offboard.uav.relocate(t, position_paper)
        self.counts["anchors"] += 1

    # ---- output -----------------------------------------------------------------------------------
    def _event(self, event: str, t: float) -> None:
        """The receiver's listener: each re-ranking event becomes a setpoint to send."""
        if event in _REASONS:
            self._emit(t, event)

    def _emit(self, t: float, reason: str) -> None:
        head = self.offboard.uav.queue.head
        v = head.command.velocity if head is not None else np.zeros(3)
        t_gen = head.command.t_gen if head is not None else t
        vx, vy, vz = paper_to_ned(v)
        boot = self.clock.boot_ms(t_gen) if self.clock is not None else 0
        msg = fr.dialect.MAVLink_set_position_target_local_ned_message(
            boot & 0xFFFFFFFF, self.target[0], self.target[1], fr.dialect.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK,
            0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0)
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.send(data):
            self.counts["sent"] += 1
            self.counts[f"sent_{reason}"] += 1
        else:
            self.counts["send_failed"] += 1
        self.emitted.append(Emitted(t, (float(v[0]), float(v[1]), float(v[2])), reason,
                                    head.command.i if head is not None else None))
        if self.clock is not None:
            self.next_refresh_wall = self.clock.wall(t) + self.refresh if reason != "refresh" \
                else self.next_refresh_wall + self.refresh

    def summary(self) -> dict:
        return {"kind": self.kind, **self.counts, "queue_dropped": self.offboard.uav.queue.dropped}

    def held(self) -> dict[str, dict[str, int]]:
        """The size and bound of each structure that grows with the arrivals (the proxy summary's ``held``): the
        setpoints sent, the receiver's path (kept between ``keep`` and ``keep`` + a quarter, kinematics.Track), the
        AoIs at start, the copy window and the queue."""
        uav, rx = self.offboard.uav, self.offboard
        keep = uav.track.keep
        return {"egress_emitted": {"size": len(self.emitted), "bound": self.emitted.maxlen},
                "egress_track": {"size": len(uav.track.times), "bound": keep + keep // 4},
                "egress_aoi_at_start": {"size": len(uav.aoi_at_start), "bound": uav.aoi_at_start.maxlen},
                "egress_seen": {"size": len(rx._seen), "bound": SEEN_WINDOW},
                "egress_queue": {"size": len(uav.queue.entries), "bound": uav.queue.q_max}}
