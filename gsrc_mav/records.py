"""Run records on disk: JSON summaries written atomically, JSONL traces and tracks read back whole lines only.

One writer and one reader for every process (bs, proxy, vehicle, launcher) and every consumer (dashboard,
benchmarks, tests), and the records' types: a line of the proxy's trace (:class:`TraceLine`), of the vehicle's
track (:class:`TrackLine`), of the BS's log (:class:`BsLine`), and the proxy's summary (:class:`ProxySummary`).
They are TypedDicts: what is on disk is plain JSON, the types say what a reader may rely on. This module sits
below the runtimes and the CLI and imports nothing of the project.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypedDict

import numpy as np


class Percentiles(TypedDict):
    n: int
    p50: float | None
    p99: float | None
    max: float | None


class TraceRepetition(TypedDict):
    k: int                    # 1-based repetition index (Alg. 3)
    t_send: float             # t_{i,k}, emulated seconds
    p: list[float]            # UAV position (paper frame) the channel was drawn at
    los: bool
    snr_db: float
    decoded: bool
    t_cc: float | None     # Eq. 4, when decoded


class TraceLine(TypedDict):
    """One C&C frame through the proxy's link (``trace.jsonl``)."""

    n: int                    # order of reception
    i: int                    # command index, addresses the draws
    msgid: int
    t_gen: float
    wall_received: float
    transmissions: int
    repetitions: list[TraceRepetition]
    t_arrival: float | None
    delivered: bool
    final: bool
    wall_scheduled: float | None       # wall(t_i^A)
    wall_release: float | None
    held_for_order_us: float | None    # how long it waited behind an earlier frame of its side
    release_error_wall_us: float | None
    release_error_us: float | None
    send_error: str | None
    vehicle_unreachable: bool


class TrackLine(TypedDict, total=False):
    """One line of the vehicle's ``track.jsonl``: an event of the receiver queue x kinematics, or the epoch."""

    t: float
    event: str                # move, arrival, tti_start, spent, failsafe, epoch, ...
    p: list[float]
    v: list[float]
    cmd: int | None           # index i of the command executing (the queue's head)
    aoi: float                # the head's AoI, VoI and SI as of the queue's last ranking
    voi: float
    si: float
    queue: list[list]         # every entry, head first: [i, aoi, voi, si, remaining budget (None: unbounded)]
    epoch: float
    source: str


class BsLine(TypedDict):
    """One command the BS sent (``bs.jsonl``)."""

    i: int
    t_gen: float
    time_boot_ms: int
    v: list[float]
    p_prev: list[float]
    p_prev_stale: bool
    wall_send: float
    send_late_us: float


class ProxySummary(TypedDict):
    """``proxy.json``."""

    partial: bool
    stopped_by: str | None
    scheme: str
    k_max: int
    t_rep: float
    time_scale: float
    frames: str                            # emulation.frames: cc or all
    epoch: float | None
    epoch_source: str | None            # command line, SYSTEM_TIME or first C&C
    seed: int
    gcs: str
    vehicle: str | list[str]               # the vehicle endpoint (a fleet: one per vehicle)
    vehicles: list[dict]                   # per vehicle: its system id, its link's and its side's counts
    cc_types: list[str]
    wall_duration_s: float
    cpu_s: float                           # the proxy's CPU seconds from its loop's start
    max_rss_mb: float                      # its peak resident memory (Linux ru_maxrss)
    frames_gcs_to_vehicle: int
    frames_vehicle_to_gcs: int
    bytes_gcs_to_vehicle: int
    bytes_vehicle_to_gcs: int
    cc_received: int
    cc_delivered: int
    cc_lost: int
    cc_pending: int
    repetitions: int
    repetitions_beyond_first: int
    avg_transmissions: float | None
    loss_rate: float | None
    malformed_dropped_gcs: int
    malformed_dropped_vehicle: int
    frames_dropped_malformed: dict         # side -> reason -> count
    duplicates_dropped: dict               # side -> byte-identical copies dropped before parsing
    order_held: dict                       # side -> frames that waited behind an earlier one
    order_drops: dict                      # side -> frames refused with that direction's FIFO full
    cc_order_drops: int
    frames_channel_lost: dict              # side -> non-C&C frames the channel lost (frames: all)
    frames_trace_lost: dict                # side -> non-C&C frames a replayed trace lost (link.trace)
    cc_decode_errors: int
    queue_drops: int
    cc_send_failed: int
    vehicle_gaps: list[dict]
    vehicle_gaps_total: int
    vehicle_refused: int
    gcs_clients_evicted: int
    kernel_drops: dict
    streams: dict                          # side -> TCP connections (made, ended, refused, up); null for UDP
    send_errors: int
    position_reports: int
    position_decode_errors: int
    position_reports_stamped: int          # LOCAL_POSITION_NED_COV on the shared clock (docs/design.md §4)
    position_stamps_refused: int           # stamped reports not on it
    draws_waited_for_position: int         # draws that waited for the report of their instant
    draws_before_position_report: int      # draws made without it (the wait ran out)
    radio_status_sent: int
    release_error_wall_us: Percentiles
    release_error_us: Percentiles
    trace: dict | None                  # lines written / dropped past the backlog bound
    egress: dict | None
    radio: dict | None                  # the radio's accounts per direction (docs/radio.md); None: clean
    held: dict                          # structure -> {"size", "bound"}: what grows with the traffic, at the end


def vehicle_file(name: str, sysid: int, vehicles: int) -> str:
    """A vehicle's file in a run directory: ``name`` itself for one vehicle (track.jsonl), ``stem-<sysid>.ext``
    for each of a fleet's (track-3.jsonl)."""
    if vehicles == 1:
        return name
    stem, dot, ext = name.partition(".")
    return f"{stem}-{sysid}{dot}{ext}"


def _finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: write them as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


# One encoder, built once: json.dumps with non-default arguments builds a new one per call (the proxy writes a
# trace line per command). Same settings, same text. No circular check (a dict insert and delete per container):
# what is written here is built fresh, a tree (a cycle would recurse in _finite below anyway).
_ENCODER = json.JSONEncoder(sort_keys=False, indent=None, separators=(", ", ": "), allow_nan=False,
                            check_circular=False)


def dump_json(obj: Any) -> str:
    """One line of JSON; non-finite floats become null."""
    try:   # the common case at C speed; same text as below
        return _ENCODER.encode(obj)
    except ValueError:
        return json.dumps(_finite(obj), sort_keys=False, indent=None, separators=(", ", ": "))


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` to ``path`` through a temporary file and a rename: a reader never sees half a summary."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dump_json(obj) + "\n")
    os.replace(tmp, path)


def read_json(path: str | Path) -> dict | None:
    """A JSON summary, or None when it is missing or unreadable (a process killed before it wrote one)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_jsonl(path: str | Path) -> list[dict]:   # list[TraceLine], list[TrackLine], list[BsLine]
    """Every whole line of a JSONL file, none if it is not there (a torn last line is skipped)."""
    out = []
    try:
        f = open(path)
    except OSError:
        return out
    with f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue   # a torn last line of a killed process
    return out


def percentiles(values: Iterable[float], scale: float = 1.0, points: tuple[int, ...] = (50, 99)) -> dict:
    """{"n", "p50", "p99", "max"} of ``values`` multiplied by ``scale`` (e.g. 1e6 for seconds to µs); None when
    there are none. The one percentile summary of every record (release errors, send lateness, ...)."""
    a = np.fromiter(values, dtype=float) * scale
    out: dict = {"n": int(a.size)}
    for q in points:
        out[f"p{q}"] = float(np.percentile(a, q)) if a.size else None
    out["max"] = float(a.max()) if a.size else None
    return out
