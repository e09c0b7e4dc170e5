"""A logged link as a trace, and the trace as a loss process (docs/linktrace.md).

**Extraction** (:func:`extract`): a MAVLink telemetry log (``.tlog``, read as the logged tracks are, through
:func:`~gsrc_mav.model.flightlogs.tlog_messages`) holds every frame its logger received, each with its source's
8-bit sequence number. Per source (system, component) the gaps in that sequence are the frames that never reached
the logger, counted per bin of the log's time: the frames expected and lost, the run lengths of the lost ones, the
duplicates, late (reordered) frames and restarts, and RADIO_STATUS's fields where a radio reported them.

**Replay** (:class:`TraceLoss`): one source's trace as a two-state Gilbert-Elliott process (Gilbert 1960, Elliott
1963), in netem's ``loss gemodel p r 1-h 1-k`` vocabulary with 1-h = 1 and 1-k = 0 (a frame is lost exactly when the
chain is bad: the simple Gilbert model), fitted per bin by maximum likelihood: p = runs begun / frames received,
r = runs ended / frames lost. Its stationary loss p/(p+r) is the bin's lost/expected and its mean run length 1/r
the bin's; ``lost(t, rng)`` draws one frame's loss at emulated time t. Pure model code: time comes in as an
argument, randomness from the numpy Generator given, no sockets.
"""

from __future__ import annotations

import csv
import functools
import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .flightlogs import tlog_messages
from .radio.loss import GilbertElliott
from .scenario import ScenarioError

FORMAT = "gsrc-mav linktrace 1"
RADIO_MEANS = ("rssi", "remrssi", "noise", "remnoise", "txbuf")      # RADIO_STATUS levels, mean per bin
RADIO_COUNTERS = ("rxerrors", "fixed")                                 # uint16 counters: their increase per bin
COLUMNS = ("system", "component", "t_s", "expected", "lost", "runs", "duplicates", "late", "restarts", "silence_s",
           *RADIO_MEANS, *RADIO_COUNTERS)
REQUIRED = COLUMNS[:5]
UNITS = {"t_s": "s, the bin's start after the log's first record", "expected": "frames", "lost": "frames",
         "runs": "frames: the run lengths of the bin's lost frames in order, a trailing + continuing into the next bin",
         "duplicates": "frames", "late": "frames", "restarts": "count", "silence_s": "s of the bin inside a silence",
         **{k: "RADIO_STATUS units, the bin's mean" for k in RADIO_MEANS},
         **{k: "the counter's increase in the bin" for k in RADIO_COUNTERS}}
SEQ_WINDOW = 128        # a forward jump of up to 128 is read as losses; one back, within 128, as a late frame
COPY_WINDOW = 16        # a copy comes within this many frames of its original (a second route, a resend)
SILENCE_FRAMES = 100    # default silence: the time in which the source sends this many frames at its mean rate
ENDS = ("loop", "clean", "lost")
TRACE_SPAWN = 3         # the trace's draws: SeedSequence(stream key, spawn_key=(3,)); docs/linktrace.md


@dataclass
class Bin:
    """One source's frames in one bin of the log's time."""

    t_s: float
    expected: int = 0
    lost: int = 0
    runs: list[int] = field(default_factory=list)   # run lengths of the lost frames, in order, split at bin edges
    cont: bool = False                              # the last run goes on into the next bin
    duplicates: int = 0
    late: int = 0
    restarts: int = 0
    silence_s: float = 0.0
    radio: dict[str, float] = field(default_factory=dict)


@dataclass
class LinkTrace:
    """Per source (system, component), its bins from the one of its first frame to the one of its last."""

    bin_s: float
    sources: dict[tuple[int, int], list[Bin]]
    meta: dict[str, str] = field(default_factory=dict)

    def source(self, which: tuple[int, int] | None, field_path: str = "link.trace_source") -> tuple[int, int]:
        """The source [system, component] asked for, or, left unset, the one with the most frames expected (the
        autopilot's, in a ground station's log)."""
        if which is None:
            return max(self.sources, key=lambda s: (sum(b.expected for b in self.sources[s]), -s[0], -s[1]))
        key = (int(which[0]), int(which[1]))
        if key not in self.sources:
            raise ScenarioError(field_path, f"the trace holds no source [{key[0]}, {key[1]}] (it holds "
                                f"{', '.join(f'[{s}, {c}]' for s, c in self.sources)})")
        return key


# ---- extraction -------------------------------------------------------------------------------------------------

@dataclass
class _Source:
    """One source's frames in sequence order as slots (time, lost), and its events."""

    times: list[float] = field(default_factory=list)
    lost: list[bool] = field(default_factory=list)
    last: dict[int, int] = field(default_factory=dict)      # seq -> its latest slot
    frame: dict[int, bytes] = field(default_factory=dict)   # seq -> the bytes last received with it
    events: dict[str, list[float]] = field(default_factory=lambda: {"duplicates": [], "late": [], "restarts": []})
    silences: list[tuple[float, float]] = field(default_factory=list)
    radio: list[tuple[float, dict[str, int]]] = field(default_factory=list)


def _read_frames(path: Path, field_path: str):
    """(seconds after the log's first record, system, component, seq, message or None) of every intact frame, and
    the counts of what was not one (``corrupt``: a frame whose CRC fails; ``junk``: bytes no frame starts in;
    ``stamps back``: a record stamped before the one ahead of it, taken at that one's time)."""
    frames, counts = [], {"corrupt": 0, "junk": 0, "stamps back": 0}
    t_first = t_max = None
    for m in tlog_messages(path, field_path):
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            data = bytes(getattr(m, "data", b""))
            if reason.startswith("unknown MAVLink message ID") and len(data) >= 6:
                # A frame of a dialect pymavlink does not know: its header still numbers it.
                header = (data[5], data[6], data[4]) if data[0] == 0xFD and len(data) >= 7 else (data[3], data[4],
                                                                                                  data[2])
                sample = (header, None, data)
            else:
                counts["corrupt" if "CRC" in reason else "junk"] += 1
                continue
        else:
            sample = ((m.get_srcSystem(), m.get_srcComponent(), m.get_seq()), m, bytes(m.get_msgbuf()))
        t = float(m._timestamp)
        if t_first is None:
            t_first = t_max = t
        if t < t_max:
            counts["stamps back"] += 1
            t = t_max
        t_max = t
        (system, component, seq), msg, data = sample
        frames.append((t - t_first, system, component, seq, msg, data))
    return frames, counts, t_first


def _source_rates(frames) -> dict[tuple[int, int], float]:
    """Each source's mean rate, frames per second of the log it spans."""
    span: dict[tuple[int, int], list[float]] = {}
    for t, s, c, *_ in frames:
        first, _, n = span.get((s, c), (t, t, 0))
        span[(s, c)] = [first, t, n + 1]
    return {k: (n - 1) / (b - a) if b > a else math.inf for k, (a, b, n) in span.items()}


def _sequence(src: _Source, t: float, seq: int, data: bytes, prev: tuple[float, int] | None,
              silence: float) -> bool:
    """Place one received frame in its source's sequence (docs/linktrace.md, "Sequence gaps"); True where it took
    the sequence's newest place (a late frame and a copy do not)."""
    if prev is None:
        _append(src, t, seq, False, data)
        return True
    t_prev, seq_prev = prev
    d = (seq - seq_prev) % 256
    if d > SEQ_WINDOW:
        d -= 256                                       # signed, in (-128, 128]
    if t - t_prev > silence and d != 1:
        # Unheard for longer than the 8-bit sequence can count: a restart, its frames not read as losses.
        src.events["restarts"].append(t)
        src.silences.append((t_prev, t))
        _append(src, t, seq, False, data)
    elif d >= 1:
        for j in range(1, d):                          # the missing frames, spread evenly in time between the two
            _append(src, t_prev + (t - t_prev) * j / d, (seq_prev + j) % 256, True, b"")
        _append(src, t, seq, False, data)
    else:
        slot = src.last.get(seq)
        back = len(src.times) - slot if slot is not None else math.inf
        if back <= SEQ_WINDOW and src.lost[slot]:
            src.lost[slot] = False                     # a reordered frame: it arrived after all
            src.frame[seq] = data
            src.events["late"].append(t)
            return False
        if back <= COPY_WINDOW and src.frame.get(seq) == data:
            src.events["duplicates"].append(t)         # the same bytes again, soon after
            return False
        src.events["restarts"].append(t)               # the sequence jumped back: the sender began again
        _append(src, t, seq, False, data)
    return True


def _append(src: _Source, t: float, seq: int, lost: bool, data: bytes) -> None:
    src.last[seq] = len(src.times)
    src.frame[seq] = data
    src.times.append(t)
    src.lost.append(lost)


def _bins(src: _Source, bin_s: float) -> list[Bin]:
    times = np.asarray(src.times)
    k = np.floor(times / bin_s).astype(int)
    k0, k1 = int(k[0]), int(k[-1])
    bins = [Bin(t_s=float((k0 + j) * bin_s)) for j in range(k1 - k0 + 1)]
    run_bin = None                                     # the bin holding the run being read
    for kj, lost in zip(k - k0, src.lost):
        b = bins[kj]
        b.expected += 1
        if not lost:
            run_bin = None
            continue
        b.lost += 1
        if run_bin == kj:
            b.runs[-1] += 1
        else:
            if run_bin is not None:
                bins[run_bin].cont = True              # the run crosses into this bin
            b.runs.append(1)
            run_bin = kj
    for kind, ts in src.events.items():
        for t in ts:
            j = int(math.floor(t / bin_s)) - k0
            setattr(bins[j], kind, getattr(bins[j], kind) + 1)
    for a, b_ in src.silences:
        for j in range(int(math.floor(a / bin_s)) - k0, int(math.floor(b_ / bin_s)) - k0 + 1):
            lo, hi = max(a, bins[j].t_s), min(b_, bins[j].t_s + bin_s)
            bins[j].silence_s += max(0.0, hi - lo)
    _radio_bins(src.radio, bins, bin_s, k0)
    return bins


def _radio_bins(samples, bins: list[Bin], bin_s: float, k0: int) -> None:
    """RADIO_STATUS per bin: the levels' means; each counter's increase since the sample before (uint16, wrapping;
    a counter that falls was reset, and its new value is the increase)."""
    sums: dict[int, dict[str, list[float]]] = {}
    prev: dict[str, int] = {}
    for t, values in samples:
        j = int(math.floor(t / bin_s)) - k0
        acc = sums.setdefault(j, {})
        for name in RADIO_MEANS:
            acc.setdefault(name, []).append(values[name])
        for name in RADIO_COUNTERS:
            v = values[name]
            inc = 0 if name not in prev else (v - prev[name]) % 65536
            if name in prev and inc > 32768:
                inc = v
            prev[name] = v
            acc.setdefault(name, []).append(inc)
    for j, acc in sums.items():
        bins[j].radio = {name: (float(np.mean(v)) if name in RADIO_MEANS else float(np.sum(v)))
                         for name, v in acc.items()}


def extract(path, bin_s: float = 1.0, silence: float | None = None,
            field_path: str = "") -> tuple[LinkTrace, dict[str, int]]:
    """The trace of a tlog: per source and bin of ``bin_s`` seconds of the log's time (from its first record), and
    the counts of what was not an intact frame. ``silence``: seconds without a frame after which a source's
    sequence is not read as losses (default: the time it sends 100 frames at its mean rate)."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise ScenarioError(field_path, f"cannot read {path}: {e.strerror}") from None
    if size == 0:
        raise ScenarioError(field_path, f"{path} is empty")
    frames, counts, t_first = _read_frames(path, field_path)
    if not frames:
        raise ScenarioError(field_path, f"{path} is not a tlog: no intact MAVLink frame after an 8-byte time stamp "
                            f"in it ({counts['corrupt']} corrupt)")
    rates = _source_rates(frames)
    sources: dict[tuple[int, int], _Source] = {}
    prev: dict[tuple[int, int], tuple[float, int]] = {}
    for t, s, c, seq, msg, data in frames:
        key = (s, c)
        src = sources.setdefault(key, _Source())
        wait = silence if silence is not None else SILENCE_FRAMES / rates[key]
        if _sequence(src, t, seq, data, prev.get(key), wait):
            prev[key] = (t, seq)
        if msg is not None and msg.get_type() == "RADIO_STATUS":
            src.radio.append((t, {k: int(getattr(msg, k)) for k in RADIO_MEANS + RADIO_COUNTERS}))
    trace = LinkTrace(bin_s, {k: _bins(v, bin_s) for k, v in sorted(sources.items())},
                      {"log": path.name, "first_record_unix_s": f"{t_first:.6f}",
                       "corrupt_frames": str(counts["corrupt"]), "junk_records": str(counts["junk"]),
                       "stamps_back": str(counts["stamps back"])})
    return trace, counts


# ---- the file ---------------------------------------------------------------------------------------------------

def _runs_text(b: Bin) -> str:
    return " ".join(map(str, b.runs)) + ("+" if b.cont else "")


def _number(x: float) -> str:
    return f"{x:.9g}"


def write_trace(path, trace: LinkTrace) -> None:
    """The trace as CSV: ``#`` lines first (the format, ``key: value`` metadata, the columns' units), then a header
    naming the columns, then one row per source and bin (docs/linktrace.md, "The file")."""
    meta = {"bin_s": _number(trace.bin_s), **{k: v for k, v in trace.meta.items() if k != "bin_s"}}
    lines = [f"# {FORMAT}"] + [f"# {k}: {v}" for k, v in meta.items()]
    lines += [f"#   {k}: {u}" for k, u in UNITS.items()]
    with open(path, "w", newline="") as f:
        f.write("\n".join(lines) + "\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for (s, c), bins in trace.sources.items():
            for b in bins:
                radio = [_number(b.radio[k]) if k in b.radio else "" for k in RADIO_MEANS + RADIO_COUNTERS]
                w.writerow([s, c, _number(b.t_s), b.expected, b.lost, _runs_text(b), b.duplicates, b.late, b.restarts,
                            _number(round(b.silence_s, 9)), *radio])


def _field_error(field_path: str, path, line: int, message: str) -> ScenarioError:
    return ScenarioError(field_path, f"{path} line {line}: {message}")


def read_trace(path, field_path: str = "link.trace") -> LinkTrace:
    """A trace file written by :func:`write_trace` or by hand; every refusal one line naming the file's line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError(field_path, f"cannot read {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ScenarioError(field_path, f"{path} is not a trace (not text)") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != f"# {FORMAT}":
        raise ScenarioError(field_path, f"{path} is not a trace: its first line is not '# {FORMAT}'")
    meta: dict[str, str] = {}
    n = 0
    while n < len(lines) and lines[n].startswith("#"):
        m = re.match(r"# (\w+): (.*)$", lines[n])      # metadata; the units' lines are indented further
        if m:
            meta[m.group(1)] = m.group(2).strip()
        n += 1
    try:
        bin_s = float(meta.get("bin_s", "nan"))
    except ValueError:
        bin_s = math.nan
    if not (math.isfinite(bin_s) and bin_s > 0):
        raise ScenarioError(field_path, f"{path}: '# bin_s: S' with S > 0 seconds is missing")
    rows = list(csv.reader(lines[n:]))
    if not rows:
        raise ScenarioError(field_path, f"{path}: no header line")
    header = [h.strip() for h in rows[0]]
    unknown = [h for h in header if h not in COLUMNS]
    missing = [h for h in REQUIRED if h not in header]
    if unknown or missing:
        raise _field_error(field_path, path, n + 1, f"unknown column {unknown[0]!r}" if unknown else
                           f"no column {missing[0]!r}")
    sources: dict[tuple[int, int], list[Bin]] = {}
    for j, row in enumerate(rows[1:], start=n + 2):
        if not row:
            continue
        if len(row) != len(header):
            raise _field_error(field_path, path, j, f"{len(row)} values for {len(header)} columns")
        b, key = _parse_row(dict(zip(header, (v.strip() for v in row))), bin_s, field_path, path, j)
        bins = sources.setdefault(key, [])
        if bins and abs(b.t_s - bins[-1].t_s - bin_s) > 1e-6 * bin_s:
            raise _field_error(field_path, path, j, f"source {key[0]}:{key[1]}: t_s {b.t_s:g} does not follow "
                               f"{bins[-1].t_s:g} by one bin ({bin_s:g} s)")
        bins.append(b)
    if not sources:
        raise ScenarioError(field_path, f"{path} holds no bins")
    return LinkTrace(bin_s, sources, meta)


def _parse_row(v: dict[str, str], bin_s: float, field_path: str, path, line: int) -> tuple[Bin, tuple[int, int]]:
    def count(name: str, hi: int | None = None) -> int:
        text = v.get(name, "") or "0"
        if not text.isdigit():
            raise _field_error(field_path, path, line, f"{name}: expected a count, got {text!r}")
        x = int(text)
        if hi is not None and x > hi:
            raise _field_error(field_path, path, line, f"{name}: {x} is out of range (<= {hi})")
        return x

    def number(name: str) -> float | None:
        text = v.get(name, "")
        if not text:
            return None
        try:
            x = float(text)
        except ValueError:
            x = math.nan
        if not (math.isfinite(x) and x >= 0):
            raise _field_error(field_path, path, line, f"{name}: expected a number >= 0, got {text!r}")
        return x

    key = (count("system", 255), count("component", 255))
    t_s = number("t_s")
    if t_s is None or abs(t_s / bin_s - round(t_s / bin_s)) > 1e-6:
        raise _field_error(field_path, path, line, f"t_s: expected a multiple of bin_s ({bin_s:g}), got "
                           f"{v.get('t_s')!r}")
    b = Bin(t_s=t_s, expected=count("expected"), lost=count("lost"), duplicates=count("duplicates"),
            late=count("late"), restarts=count("restarts"), silence_s=number("silence_s") or 0.0)
    if b.lost > b.expected:
        raise _field_error(field_path, path, line, f"lost {b.lost} exceeds expected {b.expected}")
    runs = v.get("runs", "")
    b.cont = runs.endswith("+")
    parts = runs.rstrip("+").split()
    if not all(p.isdigit() and int(p) > 0 for p in parts):
        raise _field_error(field_path, path, line, f"runs: expected run lengths > 0, a + after the last at most, "
                           f"got {runs!r}")
    b.runs = [int(p) for p in parts]
    if "runs" in v and sum(b.runs) != b.lost:
        raise _field_error(field_path, path, line, f"runs sum to {sum(b.runs)}, not to lost ({b.lost})")
    if "runs" not in v and b.lost:
        b.runs = [1] * b.lost                    # no run lengths given: isolated losses
    b.radio = {k: x for k in RADIO_MEANS + RADIO_COUNTERS if (x := number(k)) is not None}
    return b, key


@functools.lru_cache(maxsize=8)
def _cached(path: str, mtime_ns: int, field_path: str) -> LinkTrace:
    return read_trace(path, field_path)


def _version(path, field_path: str) -> tuple[str, int]:
    try:
        return str(path), os.stat(path).st_mtime_ns
    except OSError as e:
        raise ScenarioError(field_path, f"cannot read {path}: {e.strerror}") from None


def load_trace(path, field_path: str = "link.trace") -> LinkTrace:
    """:func:`read_trace`, read once per file version (a scenario checks it, every episode replays it)."""
    return _cached(*_version(path, field_path), field_path)


# ---- the loss process -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GeFit:
    """Per bin of one source: netem's gemodel p (good -> bad) and r (bad -> good), 1-h = 1, 1-k = 0, and the bin's
    loss rate pi = lost / expected (the chain's first state is drawn from it)."""

    bin_s: float
    p: np.ndarray
    r: np.ndarray
    pi: np.ndarray

    @property
    def duration(self) -> float:
        return self.bin_s * len(self.p)


def fit(bins: Iterable[Bin], bin_s: float) -> GeFit:
    """Maximum-likelihood transition rates per bin: p = runs begun / frames received, r = runs ended / frames lost.
    A bin without frames holds the bin before it, unless it lies in a silence: then it is an outage (all lost)."""
    p, r, pi = [], [], []
    before = (0.0, 1.0, 0.0)
    cont_in = False
    for b in bins:
        received = b.expected - b.lost
        begun = len(b.runs) - (1 if cont_in and b.runs else 0)
        ended = len(b.runs) - (1 if b.cont else 0)
        if b.expected == 0:
            now = (1.0, 0.0, 1.0) if b.silence_s > 0 else before
        else:
            now = (min(1.0, begun / received) if received else 1.0, ended / b.lost if b.lost else 1.0,
                   b.lost / b.expected)
        p.append(now[0])
        r.append(now[1])
        pi.append(now[2])
        before, cont_in = now, b.cont
    return GeFit(bin_s, np.asarray(p), np.asarray(r), np.asarray(pi))


class TraceLoss:
    """One source's trace replayed frame by frame on the emulated clock: the chain moves once per frame with the
    bin at t's p and r, and the frame is lost while it is bad. Past the trace's end, ``end`` says: ``loop`` (from
    its start again), ``clean`` (nothing lost) or ``lost`` (everything lost)."""

    def __init__(self, gefit: GeFit, end: str = "loop"):
        if end not in ENDS:
            raise ValueError(f"end {end!r} is not one of {', '.join(ENDS)}")
        self.fit = gefit
        self.end = end
        self.state: int | None = None          # the chain's; None until the first frame

    def bin(self, t: float) -> int | None:
        """The bin at emulated time ``t`` (trace time = t), or None past the end unless it loops."""
        d = self.fit.duration
        if t >= d:
            if self.end != "loop":
                return None
            t = math.fmod(t, d)
        return min(len(self.fit.p) - 1, max(0, int(t // self.fit.bin_s)))

    def lost(self, t: float, rng: np.random.Generator) -> bool:
        """One frame sent at emulated time ``t``: lost or not (one uniform from ``rng``, none past a trace that
        does not loop)."""
        j = self.bin(t)
        if j is None:
            return self.end == "lost"
        u = float(rng.random())
        if self.state is None:
            self.state = GilbertElliott.BAD if u < self.fit.pi[j] else GilbertElliott.GOOD
        else:
            self.state = GilbertElliott.move(self.state, float(self.fit.p[j]), float(self.fit.r[j]), u)
        return self.state == GilbertElliott.BAD


def trace_rng(stream: int) -> np.random.Generator:
    """The trace's draws for the run on draw stream ``stream`` (:func:`~gsrc_mav.model.draws.stream_key`): apart
    from the channel's, the same for a simulator run and the socket run of its seed."""
    return np.random.default_rng(np.random.SeedSequence(int(stream), spawn_key=(TRACE_SPAWN,)))


@functools.lru_cache(maxsize=8)
def _fitted(path: str, mtime_ns: int, source: tuple[int, int] | None) -> GeFit:
    trace = _cached(path, mtime_ns, "link.trace")
    return fit(trace.sources[trace.source(source)], trace.bin_s)


def scenario_trace_loss(sc) -> TraceLoss:
    """The scenario's ``link.trace`` as a fresh loss process (its chain at its start); the trace is read and
    fitted once per file version, not per episode."""
    lk = sc.link
    source = tuple(lk.trace_source) if lk.trace_source is not None else None
    return TraceLoss(_fitted(*_version(sc.resolve_path(lk.trace), "link.trace"), source), lk.trace_end or "loop")


__all__ = ["Bin", "LinkTrace", "GeFit", "TraceLoss", "extract", "fit", "load_trace", "read_trace", "write_trace",
           "trace_rng", "scenario_trace_loss", "COLUMNS", "ENDS"]
