"""Writes lossy.tlog: a ground station's log of a vehicle whose frames crossed a bursty link, dropped by a
Gilbert-Elliott process of our own (seeded), for ``gsrc-mav linktrace`` (docs/linktrace.md; the shipped
examples/lossy.trace is its trace).

    python examples/link_logs.py /tmp               # /tmp/lossy.tlog (90 kB), the same bytes every time
    gsrc-mav linktrace /tmp/lossy.tlog --out examples/lossy.trace --summary

The vehicle (system 1, component 1) sends a HEARTBEAT then an ATTITUDE, each 20 ms apart (50 frames/s), for 60 s;
the link's bursts change every 10 s (:data:`PHASES`, netem's ``loss gemodel p r``, 1-h = 1, 1-k = 0); the GCS's own
HEARTBEAT (system 255) at 1 Hz from t = 0 is logged as it is sent, so it shows no loss. The tests use
:func:`dropped_by_ge` and :func:`link_records` to write logs whose every lost frame they know.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flight_logs import LOG_EPOCH_S, heartbeat, mavlink2, write_tlog  # noqa: E402

HERE = Path(__file__).resolve().parent
RATE_HZ, DURATION_S, SEED = 50.0, 60.0, 2024
# (p, r) per 10 s: clean, light isolated loss, bursts of 4, heavy bursts of 10, light again, clean
PHASES = ((0.0, 1.0), (0.01, 0.8), (0.03, 0.25), (0.05, 0.1), (0.01, 0.8), (0.0, 1.0))


def dropped_by_ge(n: int, p: np.ndarray, r: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Which of n frames a simple Gilbert chain loses: frame k lost while bad, the chain moving before each frame
    with frame k's p[k], r[k] (the first frame and the last are kept: a log sees only gaps between frames)."""
    lost = np.zeros(n, bool)
    bad = False
    u = rng.random(n)
    for k in range(1, n - 1):
        bad = u[k] >= r[k] if bad else u[k] < p[k]
        lost[k] = bad
    return lost


def link_records(t: np.ndarray, system: int = 1, component: int = 1) -> list:
    """The vehicle's frames at send times ``t`` (seconds from the log's start), HEARTBEAT and ATTITUDE in turn,
    each stamped at its send time (the log's clock)."""
    att = [mavlink2.MAVLink_attitude_message(round(tk * 1e3), 0.0, 0.0, 0.01 * k, 0.0, 0.0, 0.0)
           for k, tk in enumerate(t)]
    return [(LOG_EPOCH_S + tk, system, component, heartbeat() if k % 2 == 0 else att[k]) for k, tk in enumerate(t)]


def lossy_log(path, rate_hz: float = RATE_HZ, duration_s: float = DURATION_S, phases=PHASES, seed: int = SEED):
    """Write the log; returns (send times of the vehicle's frames, which were lost), in the vehicle's order."""
    n = round(rate_hz * duration_s)
    t = (np.arange(n) + 0.5) / rate_hz       # mid-slot: no frame on a bin's edge
    phase = np.minimum((t // (duration_s / len(phases))).astype(int), len(phases) - 1)
    p, r = np.asarray(phases)[phase].T
    lost = dropped_by_ge(n, p, r, np.random.default_rng(seed))
    vehicle = link_records(t)
    # The GCS's first HEARTBEAT is the log's first record, t = 0: the vehicle's frames lie mid-slot, off bin edges.
    gcs = [(LOG_EPOCH_S + s, 255, 190, heartbeat(gcs=True)) for s in range(int(duration_s))]
    # Merged by time; the dropped ones by their index.
    order = sorted(range(n + len(gcs)), key=lambda i: (vehicle + gcs)[i][0])
    records = [(vehicle + gcs)[i] for i in order]
    position = {i: k for k, i in enumerate(order)}
    write_tlog(path, records, dropped=[position[i] for i in np.flatnonzero(lost)])
    return t, lost


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", nargs="?", type=Path, default=Path("."),
                    help="directory to write lossy.tlog into (default: the working directory)")
    lossy_log(ap.parse_args().out_dir / "lossy.tlog")
