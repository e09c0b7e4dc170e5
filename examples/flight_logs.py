"""Writes examples/flight.tlog and examples/flight.ulg: one made-up flight, logged as a MAVLink telemetry log (through
pymavlink) and as a PX4 ULog (through the small writer below), for the trajectory kinds ``tlog`` and ``ulog``
(docs/scenarios.md, "Logged tracks"; examples/logged_flight.yaml flies it).

    python examples/flight_logs.py          # the same bytes every time

The flight (:func:`flight`): from home, a vertical climb at 2.5 m/s to 20 m, then a circle of radius 120 m through
home at 12 m/s, 60 s in all, positions at 10 Hz. The tlog holds what a GCS logs of it: the vehicle's (system 1,
component 1) HEARTBEAT at 1 Hz, GLOBAL_POSITION_INT and LOCAL_POSITION_NED at 10 Hz, and the GCS's own HEARTBEAT
(system 255). The tests use the writers to make logs with the quirks of real ones.
"""

from __future__ import annotations

import argparse
import heapq
import math
import os
import struct
from collections.abc import Collection, Iterable, Sequence
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

HERE = Path(__file__).resolve().parent
HOME = (47.397742, 8.545594, 488.0)       # lat, lon (degrees), altitude AMSL (m): PX4 SITL's default home
BOOT_S = 120.0                            # the autopilot's clock (time_boot_ms) at the first position
LOG_EPOCH_S = 1_700_000_000.0             # the GCS's wall clock then (the tlog's record stamps)
CLIMB_RATE, CRUISE_Z, RADIUS, SPEED = 2.5, 20.0, 120.0, 12.0
DURATION, RATE_HZ = 60.0, 10.0
EARTH_RADIUS = 6_371_000.0                # the sphere of gsrc_mav.model.trajectories.tangent_plane


def flight(t: np.ndarray) -> np.ndarray:
    """(n, 3) position at t seconds, paper frame (x north, y east, z up) about home."""
    t = np.asarray(t, float)
    climb = CRUISE_Z / CLIMB_RATE
    phi = SPEED * np.maximum(t - climb, 0.0) / RADIUS
    return np.column_stack([RADIUS - RADIUS * np.cos(phi), RADIUS * np.sin(phi),
                            np.minimum(CLIMB_RATE * t, CRUISE_Z)])


def to_global(xyz: np.ndarray, home: Sequence[float] = HOME) -> np.ndarray:
    """(n, 3) lat, lon (degrees), altitude AMSL: the inverse of the flat-earth tangent plane about home."""
    lat = home[0] + np.degrees(xyz[:, 0] / EARTH_RADIUS)
    lon = home[1] + np.degrees(xyz[:, 1] / (EARTH_RADIUS * math.cos(math.radians(home[0]))))
    return np.column_stack([lat, lon, home[2] + xyz[:, 2]])


# ---- tlog -------------------------------------------------------------------------------------------------------

def write_tlog(path, records: Iterable[tuple[float, int, int, object]], dropped: Collection[int] = ()) -> None:
    """A .tlog as MAVProxy and QGroundControl write one: per frame, its wall time in µs (big-endian uint64), then
    the frame. ``records``: (wall seconds, system, component, pymavlink message), each source's sequence counted;
    the records at the indices in ``dropped`` are numbered but not written (frames the link lost)."""
    senders: dict[tuple[int, int], mavlink2.MAVLink] = {}
    dropped = frozenset(dropped)
    with open(path, "wb") as f:
        for n, (wall, system, component, msg) in enumerate(records):
            mav = senders.setdefault((system, component), mavlink2.MAVLink(None, system, component))
            frame = msg.pack(mav)
            if n not in dropped:
                f.write(struct.pack(">Q", round(wall * 1e6)) + frame)
            mav.seq = (mav.seq + 1) % 256       # as MAVLink.send counts (pack alone does not)


def position_messages(t_boot: float, xyz, gxyz) -> list:
    """LOCAL_POSITION_NED and GLOBAL_POSITION_INT of one sample (paper frame -> NED; degrees -> degE7, mm)."""
    ms = round(t_boot * 1e3)
    return [mavlink2.MAVLink_local_position_ned_message(ms, xyz[0], xyz[1], -xyz[2], 0.0, 0.0, 0.0),
            mavlink2.MAVLink_global_position_int_message(ms, round(gxyz[0] * 1e7), round(gxyz[1] * 1e7),
                                                         round(gxyz[2] * 1e3), round(xyz[2] * 1e3), 0, 0, 0, 0)]


def heartbeat(gcs: bool = False):
    if gcs:
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                              mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink2.MAV_STATE_ACTIVE, 3)


def flight_records(t: np.ndarray, system: int = 1, xyz: np.ndarray | None = None) -> list:
    """The tlog records of the flight at sample times ``t`` (seconds from the first position): positions at each,
    both HEARTBEATs once a second; each frame stamped 20 ms after its sample time (the link's delay)."""
    xyz = flight(t) if xyz is None else xyz
    gxyz = to_global(xyz)
    out = []
    for k, tk in enumerate(t):
        wall = LOG_EPOCH_S + tk + 0.02
        if k == 0 or int(tk) != int(t[k - 1]):
            out += [(wall, system, 1, heartbeat()), (wall, 255, 190, heartbeat(gcs=True))]
        out += [(wall, system, 1, m) for m in position_messages(BOOT_S + tk, xyz[k], gxyz[k])]
    return out


# ---- ULog -------------------------------------------------------------------------------------------------------

ULOG_TYPES = {"uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "uint8_t": "B", "int32_t": "i"}
LOCAL_FIELDS = (("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"), ("bool", "xy_valid"),
                ("bool", "z_valid"))
GLOBAL_FIELDS = (("uint64_t", "timestamp"), ("double", "lat"), ("double", "lon"), ("float", "alt"))


def _ulog_message(kind: str, body: bytes) -> bytes:
    return struct.pack("<HB", len(body), ord(kind)) + body


def write_ulog(path, topics: Sequence[tuple[str, int, Sequence[tuple[str, str]], Sequence[tuple]]],
               dropouts: Sequence[tuple[int, int]] = ()) -> None:
    """A ULog (docs.px4.io, "ULog File Format", version 1): header, flag bits, one format per topic name, one
    subscription per (name, multi_id), then the data messages in time order. ``topics``: (name, multi_id, fields
    as (type, name) with uint64_t timestamp first, rows of values); ``dropouts``: (timestamp µs, duration ms)."""
    out = [b"ULog\x01\x12\x35" + struct.pack("<BQ", 1, 0), _ulog_message("B", bytes(16) + bytes(24))]
    key = b"char[8] sys_name"
    out.append(_ulog_message("I", struct.pack("<B", len(key)) + key + b"gsrc-mav"))
    formats = {}
    for name, _, fields, _ in topics:
        formats.setdefault(name, fields)
        if formats[name] != fields:
            raise ValueError(f"topic {name}: two instances with different fields")
    for name, fields in formats.items():
        out.append(_ulog_message("F", f"{name}:{''.join(f'{t} {n};' for t, n in fields)}".encode()))
    streams = [[(ts, _ulog_message("O", struct.pack("<H", ms))) for ts, ms in dropouts]]
    for msg_id, (name, multi_id, fields, rows) in enumerate(topics):
        out.append(_ulog_message("A", struct.pack("<BH", multi_id, msg_id) + name.encode()))
        fmt = "<" + "".join(ULOG_TYPES[t] for t, _ in fields)
        streams.append([(row[0], _ulog_message("D", struct.pack("<H", msg_id) + struct.pack(fmt, *row)))
                        for row in rows])
    # Merged by time, each topic's rows kept in the order given (a test's timestamps may go back).
    out += [m for _, m in heapq.merge(*streams, key=lambda r: r[0])]
    Path(path).write_bytes(b"".join(out))


def flight_topics(t: np.ndarray, boot_s: float = BOOT_S) -> list:
    """vehicle_local_position and vehicle_global_position of the flight at sample times ``t``."""
    xyz, gxyz = flight(t), to_global(flight(t))
    us = [round((boot_s + tk) * 1e6) for tk in t]
    local = [(u, p[0], p[1], -p[2], True, True) for u, p in zip(us, xyz)]
    glob = [(u, g[0], g[1], g[2]) for u, g in zip(us, gxyz)]
    return [("vehicle_local_position", 0, LOCAL_FIELDS, local), ("vehicle_global_position", 0, GLOBAL_FIELDS, glob)]


def main(out_dir: Path = HERE) -> None:
    t = np.arange(round(DURATION * RATE_HZ) + 1) / RATE_HZ
    write_tlog(out_dir / "flight.tlog", flight_records(t))
    write_ulog(out_dir / "flight.ulg", flight_topics(t))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", nargs="?", type=Path, default=HERE,
                    help="directory to write flight.tlog and flight.ulg into (default: examples/)")
    main(ap.parse_args().out_dir)
