"""The vehicle's track file: one JSON object per line at every breakpoint of the piecewise-linear path.

Each line holds the emulated time ``t`` (s), the position ``p`` (paper frame, m), the velocity ``v`` flown from
there on, the executing command ``cmd`` with its ``aoi`` / ``voi`` / ``si`` (as of the queue's last ranking), the
whole queue, and the ``event`` that made the breakpoint. Because every breakpoint is written, the path between
lines is a straight segment and Eq. 9 is computed from the file exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class TrackWriter:
    """Line-buffered JSONL, so a dashboard tailing the file sees each breakpoint as it happens."""

    def __init__(self, path: str | Path | None):
        self._f = open(path, "w", buffering=1) if path else None
        self.records = 0

    @property
    def writing(self) -> bool:
        """Whether records go to a file (else they are only counted)."""
        return self._f is not None

    def write(self, record: dict) -> None:
        self.records += 1
        if self._f is not None:
            self._f.write(json.dumps(record, separators=(",", ":")) + "\n")

    def close(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None


def read_track(path: str | Path) -> list[dict]:
    """All records of a track file; a torn last line (the vehicle killed mid-write) is skipped."""
    out = []
    with open(path) as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def track_arrays(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(times, points) of the breakpoints, one per time (the last record at a time wins), for metrics.mse."""
    by_time: dict[float, list[float]] = {}
    for r in records:
        if "t" in r and "p" in r:
            by_time[float(r["t"])] = r["p"]
    if not by_time:
        return np.zeros(0), np.zeros((0, 3))
    times = np.array(sorted(by_time))
    return times, np.array([by_time[t] for t in times], float)
