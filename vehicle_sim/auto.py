"""AUTO: the vehicle flies its uploaded mission with the model's kinematics (the receiver's UAV, as GUIDED flies
setpoints), one straight leg at a time, each leg a budget-free command of the receiver (``Receiver.navigate``).

:class:`Navigator` is a process of the vehicle's scheduler (docs/design.md §2): due when the leg under way
reaches its target, or at the emulated time of an input that changes what to fly (AUTO entered while armed, armed
in AUTO, a new current item, a new mission), read on the vehicle's injected wall clock (``vehicle.wall_now``)
through the shared clock. It learns of those inputs as a listener of the action (:attr:`.Action.listeners`) and of
the mission store (:attr:`.Missions.listeners`), and reports each item it completes with :meth:`.Missions.advance`,
which moves the current item on; the mission protocol (:mod:`.mission`) knows nothing of it. It flies only armed in
AUTO (PX4: AUTO.MISSION); leaving that mode or disarming stops the leg (the runtime holds the receiver,
vehicle_sim/action.py says when).

The items flown (ArduPilot flies from seq 1, seq 0 being home; PX4 from seq 0); lat = lon = 0 means "here":

- NAV_TAKEOFF: straight up to the item's altitude (none if already above it).
- NAV_WAYPOINT: straight to it; reached within the acceptance radius (param2 if positive, else WPNAV_RADIUS /
  NAV_ACC_RAD), where the next leg starts (the corner is cut, as the autopilots' waypoint navigation does).
- NAV_LAND: to its position at the current altitude, then down at LAND_SPEED / MPC_LAND_SPEED to home's altitude;
  on touchdown the vehicle disarms (both autopilots disarm after landing; their delay is not modelled).
- NAV_RETURN_TO_LAUNCH: to home at max(current altitude, RTL_ALT / RTL_RETURN_ALT), then lands there.
- Any other item (a DO_ command, a loiter) completes at once: the stub does not fly it.

Each completed item is reported with MISSION_ITEM_REACHED, and every change of the current item with
MISSION_CURRENT, which is also the stream this module adds to the vehicle's telemetry. Horizontal speed is the
speed limit (WPNAV_SPEED / MPC_XY_VEL_MAX), vertical the climb and descent limits, as :mod:`gsrc_mav.model.limits`
reads them when the leg starts; the envelope (the fence) stops a leg as it stops a setpoint, and the vehicle then
hovers on that item.
After the last item the vehicle hovers where it is (ArduCopter's mission-complete loiter; PX4 holds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gsrc_mav.mavlink.frames import mavlink2 as m

from .mission import CHANGED, GLOBAL_FRAMES, REACHED, Item, Missions

TAKEOFF, WAYPOINT, LAND, RTL = (m.MAV_CMD_NAV_TAKEOFF, m.MAV_CMD_NAV_WAYPOINT, m.MAV_CMD_NAV_LAND,
                                m.MAV_CMD_NAV_RETURN_TO_LAUNCH)
# The parameters a mission reads, (name, scale to metres or m/s), per autopilot.
NAV_PARAMS = {
    "ardupilot": {"radius": ("WPNAV_RADIUS", 0.01), "rtl_alt": ("RTL_ALT", 0.01), "land_speed": ("LAND_SPEED", 0.01)},
    "px4": {"radius": ("NAV_ACC_RAD", 1.0), "rtl_alt": ("RTL_RETURN_ALT", 1.0), "land_speed": ("MPC_LAND_SPEED", 1.0)},
}


@dataclass
class Leg:
    seq: int
    command: int                  # the item's MAV_CMD (the mission may change under a leg: ArduPilot uploads)
    targets: list[np.ndarray]     # the item's straight segments, flown in turn (a landing: over, then down)
    radius: float                 # acceptance radius of the last segment
    k: int = 0                    # the segment under way
    t_reach: float | None = None  # emulated time it ends
    entry: object = None          # its receiver queue entry: gone if something else stopped it (the fence)


class Navigator:
    def __init__(self, missions: Missions, vehicle):
        self.missions = missions
        self.vehicle = vehicle
        self.receiver = vehicle.offboard
        self.action = vehicle.action
        self.flavour = vehicle.cfg.autopilot
        self.home = vehicle.cfg.home
        self.replan_at: float | None = None   # emulated time of an input that changes what to fly
        self.leg: Leg | None = None
        self.was_active = False
        missions.listeners.subscribe(self.mission_changed)
        self.action.listeners.subscribe(self.action_changed)

    # ---- inputs ----------------------------------------------------------------------------------------
    def _now(self) -> float | None:
        clock = self.vehicle.clock
        return None if clock is None else max(clock.emulated(self.vehicle.wall_now()), self.receiver.t)

    def action_changed(self) -> None:
        """After an arm, disarm or mode change: entering AUTO armed starts the current item now (a vehicle with
        no epoch yet takes t = 0 now: a mission flown without C&C has no other start)."""
        active = self.action.auto
        if active and not self.was_active:
            if self.vehicle.clock is None:
                self.vehicle.latch_epoch(self.vehicle.wall_now(), "AUTO")
            self.leg = None
            self.replan_at = self._now()
        elif not active:
            self.leg, self.replan_at = None, None
        self.was_active = active

    def mission_changed(self, change: str, seq: int) -> None:
        """The mission told of a change: set from outside (CHANGED), fly from the current item now (if in AUTO);
        item ``seq`` flown (REACHED), MISSION_ITEM_REACHED. Either way, MISSION_CURRENT."""
        if change == CHANGED and self.action.auto:
            self.leg = None
            self.replan_at = self._now()
        elif change == REACHED:
            self.vehicle.send(m.MAVLink_mission_item_reached_message(seq))
        self.vehicle.send(self.mission_current())

    # ---- the scheduling contract --------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        if not self.action.auto:
            return None
        if self.replan_at is not None:
            return max(self.replan_at, self.receiver.t)
        leg = self.leg
        if leg is None or leg.t_reach is None or self.receiver.uav.queue.head is not leg.entry:
            return None                       # hovering: done, stopped by the fence, or no speed to fly
        return leg.t_reach

    def fire(self, t: float) -> None:
        if self.replan_at is not None:
            self.replan_at = None
            self._start(t)
            return
        leg = self.leg
        if leg.k + 1 < len(leg.targets):
            leg.k += 1
            self._fly(t)
            return
        self.leg = None
        more = self.missions.advance(leg.seq)
        if leg.command in (LAND, RTL):
            self.receiver.hold(t, "landed")
            self.action.landed()              # disarmed: no longer flies (action_changed)
        elif more:
            self._start(t)
        else:
            self._hover(t, "mission_complete")

    # ---- flying ------------------------------------------------------------------------------------------
    def _param(self, what: str) -> float:
        name, scale = NAV_PARAMS[self.flavour][what]
        return max(0.0, float(self.vehicle.params.values.get(name, 0.0)) * scale)

    def _start(self, t: float) -> None:
        """Fly the current item from where the UAV is at ``t``; items with nothing to fly complete at once."""
        self.receiver.advance(t)
        items = self.missions.items
        while True:
            seq = self.missions.current
            if self.missions.complete or seq >= len(items):
                self._hover(t, "mission_complete")
                return
            self.leg = self._leg(items[seq])
            if self.leg is not None:
                self._fly(t)
                return
            if not self.missions.advance(seq):
                self._hover(t, "mission_complete")
                return

    def _leg(self, item: Item) -> Leg | None:
        here = np.array(self.receiver.position, dtype=float)
        if item.command not in (TAKEOFF, WAYPOINT, LAND, RTL):
            return None
        if item.command == RTL:
            z = max(float(here[2]), self._param("rtl_alt"))
            return Leg(item.seq, item.command, [np.array([0.0, 0.0, z]), np.zeros(3)], 0.0)
        x, y = self.home.local(item.x / 1e7, item.y / 1e7) if item.located else (here[0], here[1])
        z = float(item.z) - (self.home.alt if item.frame in GLOBAL_FRAMES else 0.0)
        if item.command == TAKEOFF:
            return Leg(item.seq, item.command, [np.array([here[0], here[1], max(here[2], z)])], 0.0)
        if item.command == LAND:
            return Leg(item.seq, item.command, [np.array([x, y, here[2]]), np.array([x, y, 0.0])], 0.0)
        radius = item.param2 if math.isfinite(item.param2) and item.param2 > 0 else self._param("radius")
        return Leg(item.seq, item.command, [np.array([x, y, z])], radius)

    def _fly(self, t: float) -> None:
        """The leg's segment k, straight, as fast as the speed limits let it, from the UAV's position at ``t``."""
        leg = self.leg
        last = leg.k == len(leg.targets) - 1
        radius = leg.radius if last else 0.0
        d = leg.targets[leg.k] - self.receiver.position
        dist = float(np.linalg.norm(d))
        if dist <= radius:
            leg.entry, leg.t_reach = self.receiver.navigate(t, np.zeros(3), seq=leg.seq), t
            return
        lim = self.receiver.limits
        down = lim.speed_down
        if last and leg.command in (LAND, RTL):
            down = min(down, self._param("land_speed"))
        h = math.hypot(d[0], d[1])
        # The largest s with |s d_h| <= the horizontal limit and s d_z within the climb or descent limit.
        s = min(lim.speed_xy / h if h > 0 else math.inf,
                (lim.speed_up if d[2] > 0 else down) / abs(d[2]) if d[2] != 0 else math.inf)
        if not (s > 0 and math.isfinite(s)):
            self._hover(t, "auto_no_speed")
            return
        leg.entry = self.receiver.navigate(t, d * s, seq=leg.seq)
        leg.t_reach = t + (1.0 - radius / dist) / s

    def _hover(self, t: float, reason: str) -> None:
        self.receiver.hold(t, reason)
        self.leg = None

    # ---- telemetry ---------------------------------------------------------------------------------------
    def mission_current(self):
        items = self.missions.items
        total = len(items) - self.missions.first_item
        if not items:
            state = m.MISSION_STATE_NO_MISSION
        elif self.missions.complete:
            state = m.MISSION_STATE_COMPLETE
        elif self.action.auto:
            state = m.MISSION_STATE_ACTIVE
        else:
            state = m.MISSION_STATE_NOT_STARTED
        mode = 1 if self.action.mode_name == self.action.flavour.mission_mode else 2   # MISSION_CURRENT.mission_mode
        return m.MAVLink_mission_current_message(self.missions.current, max(total, 0) if items else 65535, state,
                                                 mode)


def register(vehicle, missions: Missions) -> Navigator:
    """The navigator of ``missions``, added to the vehicle's scheduler after the TTI ticker and the receiver (at a
    tie, a leg starts after the model's own events at that instant), and the MISSION_CURRENT stream; the runtime
    keeps it as ``vehicle.navigator``."""
    navigator = Navigator(missions, vehicle)
    vehicle.scheduler.add(navigator)
    vehicle.stream_messages[m.MAVLINK_MSG_ID_MISSION_CURRENT] = navigator.mission_current
    return navigator
