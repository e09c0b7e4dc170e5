"""The per-command trace: one JSONL line per C&C frame once its fate is known, written in the loop's slack.

The trace is off the forwarding path: the proxy's loop offers the writer its slack only on a turn whose ``select``
found nothing to read (emulator/proxy.py), so no line is formatted while frames wait. There, releases still come
first: a line is serialised only while no deadline is near (``TRACE_MARGIN_S``), for at most ``TRACE_SLICE_S`` a
turn, and ``TRACE_FORCED`` lines a turn once the backlog is past ``TRACE_FORCE_AT`` or the flush is overdue
(``TRACE_FLUSH_S``). On close every waiting line is written (the signal handlers stop the loop, so a SIGINT/SIGTERM
loses nothing).

The backlog is bounded (``TRACE_BACKLOG_MAX``): under a flood the commands become final faster than their lines can
be written, and an unbounded backlog held every command's state (issue: 61 -> 552 MB). Past the bound, the newest
command's line is dropped and counted (``lines_dropped``, and how many of those were delivered); the C&C decision
itself -- released or lost -- is never affected, and the summary's counts include every command.

A line is formatted straight from the command (:func:`trace_line`), the same text as the reference
``dump_json(cmd.record(clock))`` gives; about 12 µs of a line's cost is its ~26 floats' shortest repr, which any
text of the same values pays.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from json.encoder import encode_basestring_ascii
from pathlib import Path

from gsrc_mav.records import dump_json

TRACE_FLUSH_S = 0.25       # the trace reaches the file at least this often, however busy the loop
TRACE_FORCE_AT = 4096      # past this many waiting lines, they are written even with a release near ...
TRACE_FORCED = 32          # ... this many a loop turn
TRACE_SLICE_S = 1e-3       # at most this much wall time of trace writing per loop turn (a release may come next)
TRACE_MARGIN_S = 100e-6    # and none closer than this to the next deadline (a line takes ~15-20 µs)
TRACE_BACKLOG_MAX = 16384  # waiting lines kept (each holds a command's state, ~2 KB); newer ones are dropped


# A command's trace line, the text ``dump_json(cmd.record(clock))`` gives (emulator/link.py ``CcCommand.record``),
# formatted from the command itself without building its dicts: the same values, the same float repr (json writes
# a float as float.__repr__, an int as int.__repr__), the same separators; about two thirds of the reference's
# time. Whatever this does not cover exactly -- a non-finite float (JSON null), a value not a float where one is
# expected (a test's integer clock) -- takes the reference path.
_REP = ('{"k": %d, "t_send": %s, "p": [%s, %s, %s], "p_reported": %s, "los": %s, "snr_db": %s, "decoded": %s, '
        '"t_cc": %s}')
_HEAD = ('{"n": %d, "i": %d, "msgid": %d, "t_gen": %s, "wall_received": %s, "transmissions": %d, '
         '"repetitions": [')
_TAIL = ('], "t_arrival": %s, "delivered": %s, "final": %s, "wall_scheduled": %s, "wall_release": %s, '
         '"held_for_order_us": %s, "release_error_wall_us": %s, "release_error_us": %s, "send_error": %s, '
         '"vehicle_unreachable": %s')
_BOOL = ("false", "true")
_FLOAT = float.__repr__


def _opt(x) -> str:
    return "null" if x is None else _FLOAT(x)


def trace_line(cmd, clock) -> str:
    """``cmd``'s line of the trace (no newline): exactly ``dump_json(cmd.record(clock))``."""
    try:
        line = _fast_line(cmd, clock)
    except (TypeError, ValueError, IndexError):
        line = None
    if line is None or "inf" in line or "nan" in line:     # no key holds either; a float repr does when not finite
        return dump_json(cmd.record(clock))
    return line


# The last position formatted, (the tuple, its three coordinates as text): until a report moves the UAV, every
# draw's position is the same tuple object (emulator/link.py PositionTracker.at), so its text is made once.
_last_position: tuple = (None, None)


def _fast_line(cmd, clock) -> str:
    global _last_position
    f, b, st = _FLOAT, _BOOL, cmd.state
    reps = []
    last, rounded = _last_position
    for r, pos, reported in zip(st.sent, cmd.positions, cmd.reported):
        if pos is not last:
            last, rounded = pos, (f(round(pos[0], 6)), f(round(pos[1], 6)), f(round(pos[2], 6)))
            _last_position = (last, rounded)
        tr = r.transmission
        decoded = tr.decoded
        reps.append(_REP % (r.k, f(r.t_send), rounded[0], rounded[1], rounded[2], b[reported], b[tr.los],
                            f(tr.snr_db), b[decoded], f(tr.t_cc) if decoded else "null"))
    released, due, scheduled = cmd.wall_released, cmd.wall_due, cmd.wall_scheduled
    if released is not None:
        err_wall = released - due
        held = f((due - scheduled) * 1e6)
        err = f(err_wall * 1e6)
        err_em = f(err_wall / clock.time_scale * 1e6)
    else:
        held = err = err_em = "null"
    error = cmd.send_error
    t_arrival = st.t_arrival
    return (_HEAD % (cmd.n, cmd.i, cmd.msgid, f(st.t_gen), f(cmd.wall_received), len(st.sent))
            + ", ".join(reps)
            + _TAIL % (f(t_arrival) if st.delivered else "null", b[released is not None], b[cmd.final],
                       _opt(scheduled), _opt(released), held, err, err_em,
                       "null" if error is None else encode_basestring_ascii(error), b[cmd.vehicle_unreachable])
            + ("}" if cmd.sysid is None else f', "sysid": {cmd.sysid:d}}}'))


class TraceWriter:
    """The trace file and its bounded backlog of final commands; ``line(cmd)`` gives a command's JSON line."""

    def __init__(self, path: str | Path, line: Callable[[object], str], now: Callable[[], float],
                 backlog_max: int = TRACE_BACKLOG_MAX):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.f = open(path, "w")
        self.line = line
        self.now = now
        self.backlog: deque = deque()
        self.backlog_max = backlog_max
        self.flushed = now()
        self.lines_written = 0
        self.lines_dropped = 0
        self.dropped_delivered = 0

    def add(self, cmd) -> None:
        """A command became final: its line waits for the loop's slack (or is dropped past the bound)."""
        if len(self.backlog) >= self.backlog_max:
            self.lines_dropped += 1
            self.dropped_delivered += cmd.delivered
            return
        self.backlog.append(cmd)

    def slack(self, t: float, next_deadline: float | None) -> None:
        """Write lines until TRACE_MARGIN_S before the next deadline, at most TRACE_SLICE_S; forced a few when
        busy without a break."""
        until = t + TRACE_SLICE_S
        if next_deadline is not None and next_deadline - TRACE_MARGIN_S < until:
            until = next_deadline - TRACE_MARGIN_S
        forced = len(self.backlog) > TRACE_FORCE_AT or t - self.flushed >= TRACE_FLUSH_S
        self.drain(until, TRACE_FORCED if forced else 0)

    def drain(self, until: float, at_least: int = 0) -> None:
        """Write backlog lines while the wall clock is before ``until`` (and ``at_least`` lines); flush once the
        backlog is empty or the flush is due."""
        backlog, now, line = self.backlog, self.now, self.line
        popleft = backlog.popleft
        out = []
        append = out.append
        while backlog and (at_least > 0 or now() < until):
            at_least -= 1
            append(line(popleft()))
        if out:
            self.f.write("\n".join(out) + "\n")     # one write a turn, not one a line
            self.lines_written += len(out)
        if not backlog or now() - self.flushed >= TRACE_FLUSH_S:
            self.f.flush()
            self.flushed = now()

    def close(self, pending=()) -> None:
        """Every waiting line, then the commands still in flight (``pending``: not final, written as they are)."""
        backlog = self.backlog
        while backlog:
            self.f.write(self.line(backlog.popleft()) + "\n")
            self.lines_written += 1
        for cmd in pending:
            self.f.write(self.line(cmd) + "\n")
            self.lines_written += 1
        self.f.close()

    def summary(self) -> dict:
        return {"lines_written": self.lines_written, "lines_dropped": self.lines_dropped,
                "lines_dropped_delivered": self.dropped_delivered, "backlog_max": self.backlog_max}
