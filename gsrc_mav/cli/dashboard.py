"""The live console dashboard of ``gsrc-mav up``: small rich renderables fed by the run's own files.

:class:`RunFeed` tails trace.jsonl (the proxy's per-command link outcomes) and track.jsonl (the vehicle's track,
with its receiver queue at every breakpoint), and with a radio (docs/radio.md) the RADIO_STATUS frames each radio
sent its own side, from the proxy's .tlog files (:class:`RadioFeed`); the ``render_*`` functions turn what it holds
into renderables, and :func:`dashboard` composes them. The processes never print for it: it reads what they record
anyway."""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np
from rich import box
from rich.console import Console, Group
from rich.measure import Measurement
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from emulator.radio import RADIO_SYSID

from ..model.fleet import vehicle_target
from ..model.trajectories import build_trajectory
from ..records import TraceLine, TrackLine, vehicle_file
from .launcher import RunState, covered_mse

SPARK = "▁▂▃▄▅▆▇█"
RECENT = 8          # commands shown


class Tail:
    """New whole lines of a file that another process is appending to."""

    def __init__(self, path: Path):
        self.path = path
        self._f = None
        self._rest = ""

    def lines(self) -> list[dict]:
        if self._f is None:
            try:
                self._f = open(self.path)
            except OSError:
                return []
        chunk = self._rest + self._f.read()
        parts = chunk.split("\n")
        self._rest = parts.pop()          # a line still being written
        out = []
        for p in parts:
            try:
                out.append(json.loads(p))
            except json.JSONDecodeError:
                continue
        return out

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


class TlogTail:
    """New frames of a pymavlink .tlog that another process is appending to (8-byte stamp, then one frame)."""

    def __init__(self, path: Path):
        self.path = path
        self._f = None
        self._rest = b""

    def frames(self) -> list[bytes]:
        if self._f is None:
            try:
                self._f = open(self.path, "rb")
            except OSError:
                return []
        data = self._rest + self._f.read()
        out, i, n = [], 0, len(data)
        while n - i >= 8 + 3:
            magic, length = data[i + 8], data[i + 9]
            size = 12 + length + (13 if data[i + 10] & 1 else 0) if magic == 0xFD else 8 + length
            if magic not in (0xFD, 0xFE):
                i = n                      # not a tlog the proxy wrote: nothing more to read from it
                break
            if n - i < 8 + size:
                break                      # a record still being written
            out.append(data[i + 8:i + 8 + size])
            i += 8 + size
        self._rest = data[i:]
        return out

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


class RadioFeed:
    """The latest RADIO_STATUS each radio sent its own side (system 51, as the proxy's radio reports)."""

    def __init__(self, run_dir: Path, preset: str):
        from emulator import frames as fr

        self.preset = preset
        self._single = fr.single
        self._msgid = fr.MSG_ID["RADIO_STATUS"]
        self._reader = fr.FieldReader(self._msgid, ("rssi", "remrssi", "txbuf", "rxerrors"))
        self.tails = {side: TlogTail(run_dir / f"proxy-{side}.tlog") for side in ("gcs", "vehicle")}
        self.last: dict[str, tuple] = {}

    def update(self) -> None:
        for side, tail in self.tails.items():
            for frame in tail.frames():
                sysid = frame[5] if frame[0] == 0xFD else frame[3]
                if sysid == RADIO_SYSID and self._single(frame) == self._msgid:
                    self.last[side] = self._reader.read(frame)

    def close(self) -> None:
        for tail in self.tails.values():
            tail.close()


class TrackFeed:
    """One vehicle as the dashboard holds it: its commands' outcomes, its track (points, ||p - g|| at each TTI end,
    the latest record and its queue) against its own trajectory."""

    def __init__(self, sysid: int, path: Path, target, n_m: int):
        self.sysid = sysid
        self.target = target
        self.n_m = n_m
        self.track = Tail(path)
        self.delivered = self.lost = self.transmissions = 0
        self.times: list[float] = []
        self.points: list[list[float]] = []
        self.errors: list[float] = []            # ||p - g|| at each TTI end
        self.last: TrackLine | None = None       # the latest track record (its queue)

    def count(self, r: TraceLine) -> None:
        self.transmissions += r.get("transmissions", 0)
        if r.get("delivered"):
            self.delivered += 1
        elif r.get("final"):
            self.lost += 1

    def update(self) -> None:
        for r in self.track.lines():
            if "t" not in r or "p" not in r:
                continue
            self.last = r
            if self.times and r["t"] < self.times[-1]:
                continue
            if self.times and r["t"] == self.times[-1]:
                self.points[-1] = r["p"]
            else:
                self.times.append(r["t"])
                self.points.append(r["p"])
            if r.get("event") == "tti_end":
                self.errors.append(float(np.linalg.norm(np.asarray(r["p"]) - self.target.at(np.array([r["t"]]))[0])))

    def running_mse(self) -> float | None:
        """Eq. 9 over the sample points the track already covers (the whole episode's MSE once it ends)."""
        return covered_mse(self.times, self.points, self.target, self.n_m)[0]


class RunFeed:
    """The state the dashboard shows, updated from the run directory at every tick: the run's counts and each
    vehicle's (``vehicles``, a :class:`TrackFeed` per system id; one vehicle's fields are the run's)."""

    def __init__(self, state: RunState):
        self.state = state
        sc = state.sc
        n = sc.fleet.vehicles
        base = build_trajectory(sc)
        self.vehicles = [TrackFeed(s, state.run_dir / vehicle_file("track.jsonl", s, n),
                                   vehicle_target(sc, base, s - 1), sc.timing.n_m) for s in range(1, n + 1)]
        self.trace = Tail(state.run_dir / "trace.jsonl")
        self.recent: deque[TraceLine] = deque(maxlen=RECENT)
        self.delivered = self.lost = self.transmissions = 0
        self.radio = RadioFeed(state.run_dir, sc.radio.preset) if sc.radio.enabled else None

    def __getattr__(self, name):
        # The first vehicle's track (the only one's, the paper's case): times, points, errors, last.
        if name in ("times", "points", "errors", "last"):
            return getattr(self.__dict__["vehicles"][0], name)
        raise AttributeError(name)

    def update(self) -> None:
        one = len(self.vehicles) == 1
        for r in self.trace.lines():
            self.recent.append(r)
            self.transmissions += r.get("transmissions", 0)
            if r.get("delivered"):
                self.delivered += 1
            elif r.get("final"):
                self.lost += 1
            sysid = 1 if one else r.get("sysid")
            if isinstance(sysid, int) and 1 <= sysid <= len(self.vehicles):
                self.vehicles[sysid - 1].count(r)
        for v in self.vehicles:
            v.update()
        if self.radio is not None:
            self.radio.update()

    def running_mse(self) -> float | None:
        """Eq. 9 so far: one vehicle's, or the mean of a fleet's once each has a score."""
        scores = [v.running_mse() for v in self.vehicles]
        return None if None in scores else float(np.mean(scores))

    def close(self) -> None:
        self.trace.close()
        for v in self.vehicles:
            v.track.close()
        if self.radio is not None:
            self.radio.close()


def sparkline(values, width: int = 48) -> str:
    v = np.asarray(list(values)[-width:], float) if width > 0 else np.zeros(0)
    if v.size == 0:
        return ""
    hi = v.max()
    if hi <= 0:
        return SPARK[0] * v.size
    return "".join(SPARK[min(len(SPARK) - 1, int(x / hi * (len(SPARK) - 1) + 0.5))] for x in v)


def child_status(child) -> str:
    """up while it runs; stopped when the launcher ended it (its SIGTERM exit code is no failure); else its code."""
    if child.returncode is None:
        return "up"
    if child.stopped:
        return "stopped"
    return "done" if child.returncode == 0 else f"exit {child.returncode}"


def render_progress(feed: RunFeed, width: int = 76) -> Group:
    st = feed.state
    sc = st.sc
    t = st.emulated_now()
    tti = int(np.clip(np.floor(t / sc.timing.tti) + 1, 0, sc.timing.n_tti)) if t is not None and t >= 0 else 0
    label = f"{st.scheme} seed {st.seed}"
    clock = ("handshake (t = 0 follows it)" if t is None else f"TTI {tti}/{sc.timing.n_tti}" if t >= 0
             else f"t = 0 in {-t * sc.emulation.time_scale:.1f} s")
    g = Table.grid(padding=(0, 1))
    for _ in range(3):
        g.add_column(no_wrap=True)
    g.add_row(Text(label, style="bold"),
              ProgressBar(total=sc.timing.n_tti, completed=tti,
                          width=max(5, min(40, width - len(label) - len(clock) - 2))), Text(clock))
    alive = "  ".join(f"{n} {child_status(c)}" for n, c in st.children.items())
    where = f"  {st.run_dir}" if len(alive) + 2 + len(str(st.run_dir)) <= width else ""  # the summary names it
    return Group(g, Text(alive + where, style="dim", no_wrap=True))


# Columns of the per-command table; when the console is too narrow they drop in DROP_ORDER (the per-repetition
# strings grow with K_max).
COMMAND_COLUMNS = ("i", "tx", "LoS", "SNR dB", "decoded", "delay µs", "release err µs")
DROP_ORDER = ("LoS", "SNR dB", "decoded", "release err µs")


def _command_cells(r: TraceLine) -> dict[str, str]:
    reps = r.get("repetitions") or []
    delay = (r["t_arrival"] - r["t_gen"]) * 1e6 if r.get("t_arrival") is not None else None
    err = r.get("release_error_us")
    return {"i": str(r.get("i")), "tx": str(r.get("transmissions")),
            "LoS": "".join("L" if x.get("los") else "N" for x in reps),
            "SNR dB": " ".join(f"{x['snr_db']:.1f}" for x in reps if x.get("snr_db") is not None),
            "decoded": "".join("✓" if x.get("decoded") else "✗" for x in reps),
            "delay µs": "lost" if delay is None else f"{delay:.1f}",
            "release err µs": "" if err is None else f"{err:.2f}"}


def _table(title: str) -> Table:
    # No outer edge: a title, a header and its rule are all the lines a table costs beyond its rows.
    return Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False)


def _width(console: Console, table: Table) -> int:
    return Measurement.get(console, console.options, table).maximum


def render_commands(feed: RunFeed, rows: int = RECENT, width: int = 76, console: Console | None = None) -> Table:
    """The latest ``rows`` commands, with the columns that fit in ``width`` (rows never wrap)."""
    console = console or Console(width=width)
    recent = list(feed.recent)[-rows:] if rows > 0 else []
    cells = [_command_cells(r) for r in recent]
    columns = list(COMMAND_COLUMNS)
    while True:
        tab = _table("link outcome per command")
        for col in columns:
            tab.add_column(col, justify="right", no_wrap=True)
        for r, c in zip(recent, cells):
            tab.add_row(*(c[col] for col in columns), style=None if r.get("delivered") else "red")
        dropping = [col for col in DROP_ORDER if col in columns]
        if _width(console, tab) <= width or not dropping:
            tab.expand = True
            return tab
        columns.remove(dropping[0])


def render_queue(feed: RunFeed, rows: int | None = None) -> Table:
    """The vehicle's receiver queue; beyond ``rows`` lines the rest is counted on the last one."""
    tab = _table("receiver queue (AoI, VoI, SI)")
    for col in ("cmd", "AoI µs", "VoI m", "SI", "budget µs"):
        tab.add_column(col, justify="right", no_wrap=True)
    rec = feed.last or {}
    head = rec.get("cmd")
    queue = rec.get("queue") or []
    shown = queue if rows is None or len(queue) <= rows else queue[: max(rows - 1, 0)]
    for cmd, aoi, voi, si, remaining in shown:
        tab.add_row(str(cmd), _fmt(aoi, 1e6, ".1f"), _fmt(voi, 1.0, ".2f"), _fmt(si, 1.0, ".3g"),
                    "∞" if remaining is None else _fmt(remaining, 1e6, ".1f"),
                    style="bold" if cmd == head else None)
    if len(shown) < len(queue):
        tab.add_row(f"+{len(queue) - len(shown)}", "more", "", "", "", style="dim")
    tab.expand = True
    return tab


def _fmt(x, scale: float, spec: str) -> str:
    return "" if x is None else format(x * scale, spec)


def render_counters(feed: RunFeed, width: int = 76) -> Group:
    """Two lines: the running score and link counters (the last ones dropped where they do not fit), and a
    sparkline of ||p - g|| per TTI as wide as the console allows."""
    final = feed.delivered + feed.lost
    m = feed.running_mse()
    items = ["MSE " + ("—" if m is None else f"{m:.1f} m²"), f"delivered {feed.delivered}", f"lost {feed.lost}",
             "loss " + (f"{feed.lost / final:.3f}" if final else "—"),
             "tx/cmd " + (f"{feed.transmissions / final:.2f}" if final else "—")]
    while len("   ".join(items)) > width and len(items) > 1:
        items.pop()
    now = f"  now {feed.errors[-1]:.1f} m" if feed.errors else ""
    label = "‖p − g‖ "
    spark = Text(label) + Text(sparkline(feed.errors, width - len(label) - len(now)), style="cyan") + Text(now)
    return Group(Text("   ".join(items), no_wrap=True), spark)


def render_radio(feed: RunFeed, width: int = 76) -> Text:
    """One line: each radio's air queue fill (100 - txbuf), its rssi and the other's, the packets it received in
    error, from its latest RADIO_STATUS; the vehicle's radio's part dropped where it does not fit."""
    radio = feed.radio
    parts = [f"radio {radio.preset}"]
    for side, label in (("gcs", "GCS"), ("vehicle", "UAV")):
        f = radio.last.get(side)
        parts.append(f"{label} —" if f is None else f"{label} buf {100 - f[2]}% rssi {f[0]}/{f[1]} err {f[3]}")
    while len("  ".join(parts)) > width and len(parts) > 1:
        parts.pop()
    return Text("  ".join(parts), no_wrap=True)


FLEET_COLUMNS = ("sys", "delivered", "lost", "loss", "tx/cmd", "MSE m²", "‖p−g‖ m")


def _fleet_cells(label: str, delivered: int, lost: int, tx: int, mse, err) -> tuple[str, ...]:
    final = delivered + lost
    return (label, str(delivered), str(lost), f"{lost / final:.3f}" if final else "—",
            f"{tx / final:.2f}" if final else "—", "—" if mse is None else f"{mse:.1f}",
            "—" if err is None else f"{err:.1f}")


def render_fleet(feed: RunFeed, rows: int) -> Table:
    """A row per vehicle while they fit in ``rows`` with the totals; else the worst (by running MSE, then loss)
    in the room left, a line counting the others, and the totals."""
    vehicles = feed.vehicles
    n = len(vehicles)
    scored = [(v, v.running_mse()) for v in vehicles]
    if n + 1 <= rows:
        shown, title = scored, f"fleet: {n} vehicles"
    else:
        k = max(rows - 2, 0)
        worst = sorted(scored, key=lambda vm: (-1 if vm[1] is None else vm[1],
                                               vm[0].lost / max(vm[0].delivered + vm[0].lost, 1)), reverse=True)[:k]
        shown, title = sorted(worst, key=lambda vm: vm[0].sysid), f"fleet: {n} vehicles, the worst {k} by MSE"
    tab = _table(title)
    for col in FLEET_COLUMNS:
        tab.add_column(col, justify="right", no_wrap=True)
    for v, mse in shown:
        tab.add_row(*_fleet_cells(str(v.sysid), v.delivered, v.lost, v.transmissions, mse,
                                  v.errors[-1] if v.errors else None))
    if len(shown) < n and rows >= 2:
        tab.add_row(f"+{n - len(shown)}", "more", "", "", "", "", "", style="dim")
    if rows >= 1:
        errs = [v.errors[-1] for v in vehicles if v.errors]
        tab.add_row(*_fleet_cells("all", feed.delivered, feed.lost, feed.transmissions, feed.running_mse(),
                                  max(errs) if errs else None), style="bold")
    tab.expand = True
    return tab


FIXED_LINES = 2 + 2 + 2    # the panel's border, the progress lines, the counters
TABLE_LINES = 3            # a table's title, header and rule


class Dashboard:
    """The dashboard laid out for the console it is drawn on: tables lose rows and then columns to fit, so at
    80 x 24 nothing is cut mid-table (rich's Live would cut what overflows the screen)."""

    def __init__(self, feed: RunFeed):
        self.feed = feed

    def __rich_console__(self, console: Console, options):
        width = options.max_width - 4                      # the panel's border and padding
        height = options.height or options.size.height
        feed = self.feed
        parts = [render_progress(feed, width), render_counters(feed, width)]
        one = height - FIXED_LINES - TABLE_LINES          # rows for one table
        if feed.radio is not None:
            parts.append(render_radio(feed, width))
            one -= 1
        two = one - TABLE_LINES                            # rows for both
        if len(feed.vehicles) > 1:                         # a fleet: a row per vehicle instead of its details
            if one >= 1:
                parts.append(render_fleet(feed, one))
            yield Panel(Group(*parts), title="gsrc-mav up", border_style="blue")
            return
        queue_len = len((feed.last or {}).get("queue") or [])
        cmd_rows = min(len(feed.recent), RECENT)
        if two >= 2:
            q_rows = queue_len if cmd_rows + queue_len <= two else max(min(queue_len, two // 2), two - cmd_rows)
            parts += [render_commands(feed, two - q_rows, width, console), render_queue(feed, q_rows)]
        elif one >= 1:                                     # room for one table only: the link outcomes
            parts.append(render_commands(feed, one, width, console))
        yield Panel(Group(*parts), title="gsrc-mav up", border_style="blue")


def dashboard(feed: RunFeed) -> Dashboard:
    return Dashboard(feed)
