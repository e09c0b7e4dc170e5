"""What the stub will fly, bounded as an autopilot bounds it: a horizontal and a vertical speed limit and a position
envelope (a fence), read from the autopilot's own parameters so that a GCS sees and sets them by their usual names.

- Speed: ArduPilot ``WPNAV_SPEED`` (horizontal, cm/s), ``WPNAV_SPEED_UP`` / ``WPNAV_SPEED_DN`` (cm/s); PX4
  ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP`` / ``MPC_Z_VEL_MAX_DN`` (m/s). A faster setpoint is scaled down to the
  limit keeping its direction (the horizontal part as a vector, as both position controllers limit it), and flown.
- Envelope: ArduPilot ``FENCE_RADIUS`` (m from home, horizontally), ``FENCE_ALT_MAX`` / ``FENCE_ALT_MIN`` (m above
  home); PX4 ``GF_MAX_HOR_DIST`` / ``GF_MAX_VER_DIST`` (a floor of ``ALT_MIN`` below home). On reaching it the
  vehicle stops there and hovers (a fence's brake action) until a setpoint leads back inside.

The defaults must leave every built-in scenario's numbers unchanged: the horizontal limit is the largest speed of
the scenario's action set, hypot(max |V^X|, max |V^Y|) (7071 m/s for the paper's {-5000..5000}^2: the DQN's
corner actions and the random trajectory's steps reach it, the line's 3606 m/s stays below), the vertical ones
max |V^Z| or the autopilot's default if larger, and the envelope (100 km, 10 km up) is far beyond any built-in run
(the paper's UAV gets at most 7071 m/s x 99 ms = 700 m from p_0) while keeping every telemetry field packable
(latitude/longitude in 1e-7 degrees and altitudes in mm are int32).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RADIUS = 100_000.0        # m: the default envelope, horizontally from home
ALT_MAX = 10_000.0        # m above home
ALT_MIN = -1_000.0        # m above home (below: a BS on a hill, a UAV in a valley)
YAW_RATE_MAX = 2 * math.pi   # rad/s: one turn a second; a faster yaw rate is flown at this
# The limits are compared with a relative slack: WPNAV_SPEED is in cm/s, and the rounding of m/s -> cm/s -> m/s
# must not count the paper's corner action as clamped.
SLACK = 1e-9


@dataclass(frozen=True)
class Limits:
    speed_xy: float           # m/s, horizontal
    speed_up: float           # m/s
    speed_down: float         # m/s
    radius: float = RADIUS    # m from home, horizontal
    alt_max: float = ALT_MAX  # m above home
    alt_min: float = ALT_MIN


def default_speeds(flavour: str, vx, vy, vz) -> tuple[float, float, float]:
    """(horizontal, up, down) m/s that keep a scenario's action set (V^X, V^Y, V^Z) unclamped."""
    xy = math.hypot(max(abs(v) for v in vx), max(abs(v) for v in vy))
    z = max(abs(v) for v in vz)
    up, down = (3.0, 1.0) if flavour == "px4" else (2.5, 1.5)   # MPC_Z_VEL_MAX_UP/DN; WPNAV_SPEED_UP/DN
    return xy, max(up, z), max(down, z)


def from_params(flavour: str, values: dict[str, float]) -> Limits:
    """The limits the parameters say now (a negative one reads as 0: no motion that way)."""
    def get(name: str, scale: float = 1.0) -> float:
        return max(0.0, float(values[name]) * scale)

    if flavour == "px4":
        return Limits(get("MPC_XY_VEL_MAX"), get("MPC_Z_VEL_MAX_UP"), get("MPC_Z_VEL_MAX_DN"),
                      get("GF_MAX_HOR_DIST"), get("GF_MAX_VER_DIST"), ALT_MIN)
    return Limits(get("WPNAV_SPEED", 0.01), get("WPNAV_SPEED_UP", 0.01), get("WPNAV_SPEED_DN", 0.01),
                  get("FENCE_RADIUS"), get("FENCE_ALT_MAX"), float(values["FENCE_ALT_MIN"]))


def bound_velocity(v, limits: Limits) -> tuple[tuple[float, float, float], bool]:
    """A paper-frame velocity (z up) within the speed limits, and whether it had to be scaled down."""
    vx, vy, vz = (float(c) for c in v)
    clamped = False
    h = math.hypot(vx, vy)
    if h > limits.speed_xy * (1 + SLACK):
        vx, vy = vx * (limits.speed_xy / h), vy * (limits.speed_xy / h)
        clamped = True
    z_max = limits.speed_up if vz > 0 else limits.speed_down
    if abs(vz) > z_max * (1 + SLACK):
        vz = math.copysign(z_max, vz)
        clamped = True
    return (vx, vy, vz), clamped


def bound_yaw_rate(rate: float | None) -> tuple[float | None, bool]:
    if rate is None or abs(rate) <= YAW_RATE_MAX:
        return rate, False
    return math.copysign(YAW_RATE_MAX, rate), True


def exit_time(p, v, limits: Limits) -> float | None:
    """Seconds until p + v s leaves the envelope (0: outside already and not heading back), or None if never."""
    # Plain floats: this runs for every setpoint, and numpy scalars cost ten times as much here.
    px, py, pz = p.tolist() if isinstance(p, np.ndarray) else p
    vx, vy, vz = v.tolist() if isinstance(v, np.ndarray) else v
    out = []
    # Horizontal: |a + b s| = R with a = (px, py), b = (vx, vy).
    ab, bb, aa, rr = px * vx + py * vy, vx * vx + vy * vy, px * px + py * py, limits.radius ** 2
    if aa > rr:
        if bb > 0 and ab >= 0:
            out.append(0.0)            # outside and not heading back
    elif bb > 0:
        out.append(max(0.0, (-ab + math.sqrt(max(0.0, ab * ab - bb * (aa - rr)))) / bb))
    # Vertical: alt_min <= pz + vz s <= alt_max.
    if vz > 0:
        out.append(max(0.0, (limits.alt_max - pz) / vz))
    elif vz < 0:
        out.append(max(0.0, (limits.alt_min - pz) / vz))
    return min(out) if out else None
