"""A logged flight's track as the target trajectory: trajectory kinds ``tlog`` (a MAVLink telemetry log, read with
pymavlink's mavutil) and ``ulog`` (a PX4 ULog, read with pyulog: the ``logs`` extra). docs/scenarios.md ("Logged
tracks") describes the fields, the frame, the resampling and the refusals.

The position samples of one source are cleaned (a sample that is not finite or that the log marks invalid, or whose
time is not after the last kept one, is dropped and counted), put in the paper's frame about the first kept sample,
and resampled to the TTIs by linear interpolation in time. A log is a MAVLink boundary (docs/design.md §2): its NED
positions become the paper's frame here. Times are the vehicle's own sample times (``time_boot_ms``
of the MAVLink message, a ULog message's ``timestamp``), not the logger's arrival times, which carry the link's delay.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scenario import Scenario, ScenarioError
from .trajectories import tangent_plane

MAX_GAP_S = 1.0          # trajectory.max_gap left unset: a telemetry stream at 2 Hz may lose one sample in a row
TLOG_MESSAGES = {"local": "LOCAL_POSITION_NED", "global": "GLOBAL_POSITION_INT"}
ULOG_TOPICS = {"local": "vehicle_local_position", "global": "vehicle_global_position"}
FIELD = "trajectory.file"
CLOCK_S = 1e-6           # a ULog's clock tick: a window end that far past the last sample is at it (float rounding)


@dataclass(frozen=True)
class LoggedTrack:
    """One source's kept position samples: t in log seconds from the first, xyz (n, 3) in the paper's frame (x
    north, y east, z up, metres) about the first; ``dropped`` counts the samples left out, by cause."""

    source: str
    t: np.ndarray
    xyz: np.ndarray
    dropped: dict[str, int]


def tlog_messages(path: Path, field: str, types: list[str] | None = None) -> Iterator:
    """Every message of a tlog, in log order, through pymavlink's mavlogfile (the record's stamp as the message's
    ``_timestamp``); with ``types`` None, BAD_DATA too (bytes that are no frame, a frame whose CRC fails). A file
    that cannot be opened or parsed is a one-line ScenarioError naming ``field``."""
    # As gsrc_mav/mavlink/frames.py does (a layer above this one): MAVLINK20 makes set_dialect load the MAVLink 2
    # module, which reads MAVLink 1 frames too.
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    try:
        # mavlogfile itself, not mavlink_connection, which would read a file named *.bin as a DataFlash log.
        mavutil.set_dialect("ardupilotmega")
        log = mavutil.mavlogfile(str(path))
    except OSError as e:
        raise ScenarioError(field, f"cannot read {path}: {e.strerror}") from None
    try:
        while True:
            try:
                m = log.recv_match(type=types)
            except Exception as e:  # noqa: BLE001  a damaged file can make pymavlink's parser raise anything
                raise ScenarioError(field, f"{path} cannot be read as a tlog ({type(e).__name__}: {e})") from None
            if m is None:
                return
            yield m
    finally:
        log.close()


def _samples_tlog(path: Path, position: str | None, system: int | None) -> tuple[str, str, np.ndarray, np.ndarray]:
    """(kind, source, t, values) of the chosen system's LOCAL_POSITION_NED (t, n, e, d) or GLOBAL_POSITION_INT
    (t, lat, lon, alt up), in log order."""
    rows: dict[tuple[str, int, int], list[tuple[float, ...]]] = {}
    for m in tlog_messages(path, FIELD, list(TLOG_MESSAGES.values())):
        key = (m.get_type(), m.get_srcSystem(), m.get_srcComponent())
        if key[0] == "LOCAL_POSITION_NED":
            rows.setdefault(key, []).append((m.time_boot_ms * 1e-3, m.x, m.y, m.z, 1.0))
        else:
            rows.setdefault(key, []).append((m.time_boot_ms * 1e-3, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, 1.0))
    if not rows:
        raise ScenarioError(FIELD, f"{path} holds no LOCAL_POSITION_NED or GLOBAL_POSITION_INT")
    system = _pick_one(system, sorted({s for _, s, _ in rows}), "trajectory.system", path, "positions of", "system",
                       "systems")
    kind = _pick_kind(position, {k for k, name in TLOG_MESSAGES.items() if any(
        m == name and s == system for m, s, _ in rows)}, path, f"system {system}", TLOG_MESSAGES)
    name = TLOG_MESSAGES[kind]
    # Several components of one system sending positions (a companion computer relaying them): the lowest id, the
    # autopilot's (1) where it sends them, so that two clocks never interleave.
    component = min(c for m, s, c in rows if m == name and s == system)
    arr = np.asarray(rows[(name, system, component)], float)
    return kind, f"{name} of system {system} component {component}", arr[:, 0], arr[:, 1:]


def _samples_ulog(path: Path, position: str | None, instance: int | None) -> tuple[str, str, np.ndarray, np.ndarray]:
    """(kind, source, t, values) of the chosen instance of vehicle_local_position (t, x, y, z NED, valid) or
    vehicle_global_position (t, lat, lon, alt up, 1)."""
    try:
        from pyulog import ULog
    except ImportError:
        raise ScenarioError("trajectory.kind", "ulog needs pyulog: pip install 'gsrc-mav[logs]'") from None
    try:
        log = ULog(str(path), list(ULOG_TOPICS.values()))
    except OSError as e:
        raise ScenarioError(FIELD, f"cannot read {path}: {e.strerror}") from None
    except Exception as e:  # noqa: BLE001  pyulog raises anything from struct.error to IndexError on a bad file
        raise ScenarioError(FIELD, f"{path} cannot be read as a ULog ({type(e).__name__}: {e})") from None
    topics = {(d.name, d.multi_id): d.data for d in log.data_list if len(d.data.get("timestamp", ()))}
    if not topics:
        raise ScenarioError(FIELD, f"{path} holds no vehicle_local_position or vehicle_global_position")
    kind = _pick_kind(position, {k for k, name in ULOG_TOPICS.items() if any(n == name for n, _ in topics)},
                      path, "the log", ULOG_TOPICS)
    name = ULOG_TOPICS[kind]
    instance = _pick_one(instance, sorted(i for n, i in topics if n == name), "trajectory.instance", path, name,
                         "instance", "instances")
    d = topics[(name, instance)]
    fields = ("x", "y", "z") if kind == "local" else ("lat", "lon", "alt")
    missing = [f for f in fields if f not in d]
    if missing:
        raise ScenarioError(FIELD, f"{path}: {name} has no field {missing[0]}")
    n = len(d["timestamp"])
    # The estimator flags its estimate (vehicle_global_position since PX4 1.14): a sample whose horizontal or
    # vertical part is invalid is dropped.
    valid = np.ones(n, bool)
    for flag in ("xy_valid", "z_valid") if kind == "local" else ("lat_lon_valid", "alt_valid"):
        if flag in d:
            valid &= np.asarray(d[flag]) != 0
    values = np.column_stack([np.asarray(d[f], float) for f in fields] + [valid.astype(float)])
    return kind, f"{name} instance {instance}", np.asarray(d["timestamp"], float) * 1e-6, values


def _pick_one(chosen: int | None, present: list[int], field: str, path: Path, of: str, one: str, many: str) -> int:
    """The source asked for, or the only one present; refused where several are and none is asked for, or where
    the one asked for is absent."""
    listed = ", ".join(map(str, present))
    if chosen is None:
        if len(present) > 1:
            raise ScenarioError(field, f"{path} holds {of} {many} {listed}: pick one")
        return present[0]
    if chosen not in present:
        raise ScenarioError(field, f"{path} holds no {of} {one} {chosen} (it holds {many} {listed})")
    return chosen


def _pick_kind(position: str | None, present: set[str], path: Path, of: str, names: dict[str, str]) -> str:
    if position is None:
        return "local" if "local" in present else "global"
    if position not in present:
        raise ScenarioError("trajectory.position", f"{path} holds no {names[position]} of {of}")
    return position


def clean(t: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """The mask of the samples kept, and the count dropped by cause. ``values``' last column is the log's validity
    flag. A time that is not after the last kept one (a repeated frame, a reordered one, a clock that restarted) is
    dropped: the track never runs backwards in time."""
    valid = np.isfinite(t) & np.all(np.isfinite(values), axis=1) & (values[:, -1] != 0)
    # A sample is kept when its time exceeds every earlier valid one: a dropped time never raised that maximum.
    before = np.maximum.accumulate(np.where(valid, t, -np.inf))
    prev = np.concatenate([[-np.inf], before[:-1]])
    keep = valid & (t > prev)
    return keep, {"invalid": int(np.count_nonzero(~valid)), "time not increasing": int(np.count_nonzero(valid & ~keep))}


def paper_frame(kind: str, values: np.ndarray) -> np.ndarray:
    """(n, 3) in the paper's frame about the first row: from NED metres (``local``: x, y, z down) or from lat, lon
    (degrees) and altitude (metres up) through the local tangent plane of trajectories.tangent_plane (``global``)."""
    if kind == "local":
        d = values[:, :3] - values[0, :3]
        return np.column_stack([d[:, 0], d[:, 1], -d[:, 2]])
    north, east = tangent_plane(values[:, 0], values[:, 1], values[0, 0], values[0, 1])
    return np.column_stack([north, east, values[:, 2] - values[0, 2]])


@functools.lru_cache(maxsize=8)
def _read(kind: str, path: str, mtime_ns: int, position: str | None, source_id: int | None) -> LoggedTrack:
    reader = _samples_tlog if kind == "tlog" else _samples_ulog
    pos_kind, source, t, values = reader(Path(path), position, source_id)
    keep, dropped = clean(t, values)
    n = int(np.count_nonzero(keep))
    if n < 2:
        raise ScenarioError(FIELD, f"{path}: {source} holds {n} usable position sample{'s' * (n != 1)} "
                            f"({len(t)} logged); a track needs at least 2")
    t, values = t[keep], values[keep]
    if any(dropped.values()):
        # Counted and said once per process (the reading is cached): the track is still flown.
        print(f"gsrc-mav: {path}: {source}: dropped " + ", ".join(f"{v} {k}" for k, v in dropped.items() if v),
              file=sys.stderr)
    track = LoggedTrack(source, t - t[0], paper_frame(pos_kind, values), dropped)
    track.t.setflags(write=False)       # shared by every caller of the cache
    track.xyz.setflags(write=False)
    return track


def read_track(sc: Scenario) -> LoggedTrack:
    """The scenario's logged track (kind tlog or ulog), every sample kept, before resampling."""
    tr = sc.trajectory
    path = sc.resolve_path(tr.file)
    try:
        mtime = os.stat(path).st_mtime_ns
    except OSError as e:
        raise ScenarioError(FIELD, f"cannot read {path}: {e.strerror}") from None
    return _read(tr.kind, str(path), mtime, tr.position, tr.system if tr.kind == "tlog" else tr.instance)


def resample(track: LoggedTrack, start: float, end: float, n_tti: int, max_gap: float) -> np.ndarray:
    """g_i = the track at log time start + i (end - start) / N_TTI, i = 0..N_TTI, linear in time between the two
    samples around it. The window must lie inside the track, without a gap over ``max_gap`` seconds."""
    t = track.t
    if end > t[-1] + CLOCK_S:
        field = "trajectory.end" if start < t[-1] else "trajectory.start"
        raise ScenarioError(field, f"the window {start:g}..{end:g} s ends after {track.source}'s last position "
                            f"({t[-1]:g} s after its first)")
    # The intervals that overlap the window, [t_k, t_k+1] with t_k+1 > start and t_k < end.
    gaps = np.diff(t)
    inside = (t[1:] > start) & (t[:-1] < end)
    if np.any(inside & (gaps > max_gap)):
        k = int(np.flatnonzero(inside & (gaps > max_gap))[0])
        raise ScenarioError("trajectory.max_gap", f"{track.source} has no position for {gaps[k]:g} s after "
                            f"{t[k]:g} s, more than {max_gap:g} s")
    tau = start + (end - start) * np.arange(n_tti + 1) / n_tti
    return np.column_stack([np.interp(tau, t, track.xyz[:, k]) for k in range(3)])


def into_disk(wp: np.ndarray, radius: float, centre, fit: bool, source: str) -> np.ndarray:
    """``wp`` where every waypoint lies within ``radius`` of ``centre`` horizontally; else, with ``fit``, x and y
    scaled about ``centre`` so that the farthest lies on the rim (z kept), or refused."""
    c = np.asarray(centre, float)[:2]
    r = np.linalg.norm(wp[:, :2] - c, axis=1)
    far = float(r.max())
    if far <= radius:
        return wp
    if not fit:
        raise ScenarioError("trajectory.radius", f"{source}'s track leaves the disk R = {radius:g} m around the BS "
                            f"({far:.1f} m at g_{int(r.argmax())}); set trajectory.fit: true to scale it in")
    out = wp.copy()
    out[:, :2] = c + (wp[:, :2] - c) * (radius / far)
    return out


def log_waypoints(sc: Scenario) -> np.ndarray:
    """g_0 .. g_N_TTI of a ``tlog`` or ``ulog`` trajectory."""
    tr, tm = sc.trajectory, sc.timing
    track = read_track(sc)
    start = tr.start or 0.0
    end = tr.end if tr.end is not None else start + tm.n_tti * tm.tti
    wp = resample(track, start, end, tm.n_tti, tr.max_gap if tr.max_gap is not None else MAX_GAP_S)
    return into_disk(wp, tr.radius, sc.channel.bs_position, bool(tr.fit), track.source)
