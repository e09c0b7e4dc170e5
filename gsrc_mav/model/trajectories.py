"""Target trajectories g_0 .. g_{N_TTI}: ``line``, seeded ``random`` kept inside the disk R, a CSV of waypoints, a
QGroundControl ``.plan`` mission flown at a constant speed, or a logged flight's track (``tlog``, ``ulog``:
flightlogs.py)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass

import numpy as np

from .scenario import Scenario, ScenarioError


@dataclass(frozen=True)
class TargetTrajectory:
    """Waypoints g_i at t_i = i T; g(t) interpolates linearly between them (as Eq. 9 needs)."""

    waypoints: np.ndarray   # shape (N_TTI + 1, 3)
    tti: float

    @property
    def n_tti(self) -> int:
        return len(self.waypoints) - 1

    def g(self, i: int) -> np.ndarray:
        return self.waypoints[i]

    def at(self, t: np.ndarray | float) -> np.ndarray:
        """g(t) for scalar or array t (clamped to the episode)."""
        s = np.clip(np.asarray(t, dtype=float) / self.tti, 0.0, self.n_tti)
        k = np.minimum(np.floor(s).astype(int), self.n_tti - 1)
        w = (s - k)[..., None]
        return self.waypoints[k] * (1 - w) + self.waypoints[k + 1] * w


def line(p0, velocity, tti: float, n_tti: int) -> np.ndarray:
    """g_i = p_0 + i T v."""
    i = np.arange(n_tti + 1)[:, None]
    return np.asarray(p0, float) + i * tti * np.asarray(velocity, float)


def random_walk(p0, vx, vy, tti: float, n_tti: int, radius: float, centre, seed: int) -> np.ndarray:
    """Each step's velocity uniform over V^X x V^Y (z fixed); a step that would leave the disk R is reflected."""
    rng = np.random.default_rng(seed)
    c = np.asarray(centre, float)[:2]
    pts = [np.asarray(p0, float)]
    if np.linalg.norm(pts[0][:2] - c) > radius:
        raise ScenarioError("trajectory.p0", f"lies outside the disk of radius {radius:g} m around the BS")
    for _ in range(n_tti):
        v = np.array([rng.choice(vx), rng.choice(vy), 0.0])
        p = pts[-1]
        nxt = p + v * tti
        if np.linalg.norm(nxt[:2] - c) > radius:
            # Reflect off the rim by flipping the outward-pointing components, so every step stays in V^X x V^Y
            # (and the planned commands stay in the DQN's action set); reverse, or hover, if that is not enough.
            outward = v[:2] * (p[:2] - c) > 0
            flipped = np.where(np.append(outward, False), -v, v)
            for cand in (flipped, -v, np.zeros(3)):
                nxt = p + cand * tti
                if np.linalg.norm(nxt[:2] - c) <= radius:
                    break
        pts.append(nxt)
    return np.vstack(pts)


def from_csv(path, n_tti: int) -> np.ndarray:
    """Rows of x,y,z in metres (paper frame), an optional header; the first N_TTI + 1 rows are g_0 .. g_N."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except OSError as e:
        raise ScenarioError("trajectory.file", f"cannot read {path}: {e.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as e:     # a binary file, a NUL byte
        raise ScenarioError("trajectory.file", f"{path} is not a CSV text file ({e})") from None
    values = []
    for n, row in enumerate(rows, 1):
        try:
            values.append([float(x) for x in row[:3]])
            if len(row) < 3:
                raise ValueError
        except ValueError:
            if n == 1 and not values:
                continue  # a header
            raise ScenarioError("trajectory.file", f"{path} line {n}: expected three numbers x,y,z") from None
    if len(values) < n_tti + 1:
        raise ScenarioError("trajectory.file", f"{path} holds {len(values)} waypoints; N_TTI = {n_tti} needs "
                                               f"{n_tti + 1}")
    arr = np.asarray(values[: n_tti + 1], float)
    if not np.all(np.isfinite(arr)):
        raise ScenarioError("trajectory.file", f"{path} holds a non-finite coordinate")
    return arr


EARTH_RADIUS = 6_371_000.0
NAV_WAYPOINT, NAV_TAKEOFF = 16, 22


def tangent_plane(lat, lon, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """(north, east) metres of lat, lon (degrees) about lat0, lon0: the flat-earth (equirectangular) local tangent
    plane on a sphere of EARTH_RADIUS. At 47 deg N a distance on it is within 1 cm of the great-circle one out to
    500 m from lat0, lon0, 3 cm out to 1 km (the error grows as d^2 tan(lat))."""
    north = EARTH_RADIUS * np.radians(np.asarray(lat, float) - lat0)
    east = EARTH_RADIUS * math.cos(math.radians(lat0)) * np.radians(np.asarray(lon, float) - lon0)
    return north, east


@dataclass(frozen=True)
class PlanItem:
    """One SimpleItem of a QGroundControl .plan: its MAV_CMD, MAV_FRAME and seven params (null -> NaN)."""

    command: int
    frame: int
    params: tuple[float, ...]
    autocontinue: bool = True


def plan_items(path, complex_ok: bool = False) -> tuple[list[float] | None, list[PlanItem]]:
    """A QGroundControl .plan's ``mission.plannedHomePosition`` (lat, lon, alt, or None) and its simple items, in
    order. A complex item (a survey: QGC computes its waypoints) is refused, or with ``complex_ok`` left out."""
    try:
        with open(path) as f:
            plan = json.load(f)
        mission = plan["mission"]
        items = mission["items"]
    except OSError as e:
        raise ScenarioError("trajectory.file", f"cannot read {path}: {e.strerror}") from None
    except (ValueError, KeyError, TypeError):
        raise ScenarioError("trajectory.file", f"{path} is not a QGroundControl .plan (mission.items)") from None
    out = []
    for n, item in enumerate(items if isinstance(items, list) else [], 1):
        if complex_ok and isinstance(item, dict) and item.get("type") == "ComplexItem":
            continue
        if not isinstance(item, dict) or item.get("type", "SimpleItem") != "SimpleItem":
            raise ScenarioError("trajectory.file", f"{path} mission item {n}: only SimpleItems are read")
        params = item.get("params")
        if not (isinstance(item.get("command"), int) and isinstance(params, list) and len(params) == 7
                and all(v is None or isinstance(v, (int, float)) for v in params)):
            raise ScenarioError("trajectory.file", f"{path} mission item {n}: expected a command and 7 params")
        out.append(PlanItem(item["command"], int(item.get("frame", 3)),
                            tuple(math.nan if v is None else float(v) for v in params),
                            bool(item.get("autoContinue", True))))
    home = mission.get("plannedHomePosition")
    if home is not None and not (isinstance(home, list) and len(home) >= 3
                                 and all(isinstance(v, (int, float)) for v in home[:3])):
        raise ScenarioError("trajectory.file", f"{path}: plannedHomePosition is not [lat, lon, alt]")
    return (None if home is None else [float(v) for v in home[:3]]), out


def plan_waypoints(path) -> np.ndarray:
    """A QGroundControl .plan's waypoints in metres, paper frame (x north, y east, z up) about its home position.

    Home is ``mission.plannedHomePosition`` (else the first waypoint); altitudes are taken as relative to home.
    The local tangent plane of :func:`tangent_plane`.
    """
    home, items = plan_items(path, complex_ok=True)
    coords = [list(item.params[4:7]) for item in items if item.command in (NAV_WAYPOINT, NAV_TAKEOFF)
              and all(math.isfinite(v) for v in item.params[4:7])]
    if len(coords) < 2:
        raise ScenarioError("trajectory.file", f"{path} holds fewer than two waypoints")
    home = home or coords[0]
    lat, lon, alt = np.asarray(coords, float).T
    return np.column_stack([*tangent_plane(lat, lon, float(home[0]), float(home[1])), alt])


def along_polyline(vertices: np.ndarray, speed: float, tti: float, n_tti: int) -> np.ndarray:
    """g_i = the point reached after flying i T at ``speed`` along the polyline (then holding at its end)."""
    seg = np.linalg.norm(np.diff(vertices, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(np.arange(n_tti + 1) * tti * speed, cum[-1])
    return np.column_stack([np.interp(s, cum, vertices[:, k]) for k in range(3)])


def build_trajectory(sc: Scenario) -> TargetTrajectory:
    tr, tm = sc.trajectory, sc.timing
    if tr.kind == "line":
        wp = line(tr.p0, tr.velocity, tm.tti, tm.n_tti)
    elif tr.kind == "random":
        wp = random_walk(tr.p0, sc.actions.vx, sc.actions.vy, tm.tti, tm.n_tti, tr.radius,
                         sc.channel.bs_position, tr.seed)
    elif tr.kind == "csv":
        wp = from_csv(sc.resolve_path(tr.file), tm.n_tti)
    elif tr.kind in ("tlog", "ulog"):
        from .flightlogs import log_waypoints  # imports this module

        wp = log_waypoints(sc)
    else:
        speed = tr.speed if tr.speed is not None else float(np.linalg.norm(tr.velocity))
        wp = along_polyline(plan_waypoints(sc.resolve_path(tr.file)), speed, tm.tti, tm.n_tti)
    return TargetTrajectory(wp, tm.tti)
