"""``gsrc-mav linktrace``: a telemetry log's link, per source and bin, as a trace file (docs/linktrace.md)."""

from __future__ import annotations

import argparse
import math

from .common import positive_float

SUMMARY_WIDTH = 64      # sparkline columns (80 in all); more bins than this are pooled


def register(sub) -> None:
    p = sub.add_parser("linktrace", help="extract a logged link's loss per source and bin from a tlog",
                       description="Read a MAVLink telemetry log (.tlog) and count, per source (system, component) "
                       "and bin, the frames expected and lost from the gaps in its 8-bit sequence (wrap-around, "
                       "restarts, duplicates and late frames handled), the run lengths of the lost ones, and "
                       "RADIO_STATUS's fields; write them as a trace that link.trace replays (docs/linktrace.md).")
    p.add_argument("log", metavar="LOG.tlog", help="the telemetry log")
    p.add_argument("--out", metavar="TRACE", help="write the trace here (plain-text CSV)")
    p.add_argument("--bin", type=positive_float, default=1.0, metavar="S", help="bin length, seconds of the log's "
                   "time (default: 1)")
    p.add_argument("--silence", type=positive_float, default=None, metavar="S",
                   help="a source unheard for longer than S seconds restarted: its sequence gap is not read as losses "
                        "(default: the time it sends 100 frames at its mean rate)")
    p.add_argument("--summary", action="store_true", help="print each source's loss over time as a sparkline, and "
                   "its totals (the default without --out)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ...model.linktrace import extract, write_trace

    trace, counts = extract(args.log, args.bin, args.silence)
    if args.out:
        write_trace(args.out, trace)
    if args.summary or not args.out:
        print_summary(trace, counts)
    return 0


def _pooled(values, width: int):
    """``values`` in at most ``width`` groups of consecutive bins, summed."""
    n = len(values)
    size = max(1, math.ceil(n / width))
    return [sum(values[i:i + size]) for i in range(0, n, size)], size


def print_summary(trace, counts) -> None:
    """Per source: its loss per bin as a sparkline (scaled to its highest bin), then its totals."""
    from rich.console import Console

    from ..dashboard import sparkline

    console = Console(highlight=False)
    console.print(f"{trace.meta.get('log', '')}: loss per bin of {trace.bin_s:g} s")
    for (s, c), bins in trace.sources.items():
        expected, pooled_by = _pooled([b.expected for b in bins], SUMMARY_WIDTH)
        lost, _ = _pooled([b.lost for b in bins], SUMMARY_WIDTH)
        rates = [x / e if e else 0.0 for x, e in zip(lost, expected)]
        runs = _whole_runs(bins)
        n_exp, n_lost = sum(b.expected for b in bins), sum(b.lost for b in bins)
        pooled = f", a column per {pooled_by} bins" if pooled_by > 1 else ""
        console.print(f"{s:>3}:{c:<3} {sparkline(rates, SUMMARY_WIDTH)}")
        mean = f", mean {sum(runs) / len(runs):.2f}, longest {max(runs)}" if runs else ""
        console.print(f"        lost {n_lost} of {n_exp} ({100 * n_lost / max(n_exp, 1):.2f}%), highest bin "
                      f"{100 * max(rates):.1f}%{pooled}\n        {len(runs)} runs{mean}; duplicates "
                      f"{sum(b.duplicates for b in bins)}, late {sum(b.late for b in bins)}, restarts "
                      f"{sum(b.restarts for b in bins)}")
    console.print(f"not frames: {counts['corrupt']} corrupt (CRC), {counts['junk']} junk records; "
                  f"{counts['stamps back']} stamps before the one ahead")


def _whole_runs(bins) -> list[int]:
    """The run lengths of lost frames, the pieces of a run that crosses bins joined."""
    runs: list[int] = []
    joining = False
    for b in bins:
        for k, n in enumerate(b.runs):
            if joining and k == 0:
                runs[-1] += n
            else:
                runs.append(n)
        joining = b.cont
    return runs
