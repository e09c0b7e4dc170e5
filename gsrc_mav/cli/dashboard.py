"""The live console dashboard of ``gsrc-mav up``: small rich renderables fed by the run's own JSONL files.

:class:`RunFeed` tails trace.jsonl (the proxy's per-command link outcomes) and track.jsonl (the vehicle's track,
with its receiver queue at every breakpoint); the ``render_*`` functions turn what it holds into renderables, and
:func:`dashboard` composes them. The processes never print for it: it reads what they record anyway.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from .launcher import RunState, covered_mse
from ..model.trajectories import build_trajectory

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


class RunFeed:
    """The state the dashboard shows, updated from the run directory at every tick."""

    def __init__(self, state: RunState):
        self.state = state
        sc = state.sc
        self.target = build_trajectory(sc)
        self.n_m = sc.timing.n_m
        self.trace = Tail(state.run_dir / "trace.jsonl")
        self.track = Tail(state.run_dir / "track.jsonl")
        self.recent: deque[dict] = deque(maxlen=RECENT)
        self.delivered = self.lost = self.transmissions = 0
        self.times: list[float] = []
        self.points: list[list[float]] = []
        self.errors: list[float] = []            # ||p - g|| at each TTI end
        self.last: dict | None = None            # the latest track record (its queue)

    def update(self) -> None:
        for r in self.trace.lines():
            self.recent.append(r)
            self.transmissions += r.get("transmissions", 0)
            if r.get("delivered"):
                self.delivered += 1
            elif r.get("final"):
                self.lost += 1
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

    def close(self) -> None:
        self.trace.close()
        self.track.close()


def sparkline(values, width: int = 48) -> str:
    v = np.asarray(list(values)[-width:], float)
    if v.size == 0:
        return ""
    hi = v.max()
    if hi <= 0:
        return SPARK[0] * v.size
    return "".join(SPARK[min(len(SPARK) - 1, int(x / hi * (len(SPARK) - 1) + 0.5))] for x in v)


def render_progress(feed: RunFeed) -> Table:
    st = feed.state
    sc = st.sc
    t = st.emulated_now()
    tti = int(np.clip(np.floor(t / sc.timing.tti) + 1, 0, sc.timing.n_tti)) if t is not None and t >= 0 else 0
    g = Table.grid(padding=(0, 1))
    g.add_row(Text(f"{st.scheme} seed {st.seed}", style="bold"),
              ProgressBar(total=sc.timing.n_tti, completed=tti, width=40),
              Text("handshake (t = 0 follows it)" if t is None else f"TTI {tti}/{sc.timing.n_tti}" if t >= 0
                   else f"t = 0 in {-t * sc.emulation.time_scale:.1f} s"))
    alive = " ".join(f"{n}:{'up' if c.returncode is None else c.returncode}" for n, c in st.children.items())
    g.add_row(Text(str(st.run_dir), style="dim"), Text(alive, style="dim"), "")
    return g


def render_commands(feed: RunFeed) -> Table:
    tab = Table(title="link outcome per command", expand=True, title_justify="left")
    for col in ("i", "tx", "LoS", "SNR dB", "decoded", "delay µs", "release err µs"):
        tab.add_column(col, justify="right")
    for r in feed.recent:
        reps = r.get("repetitions") or []
        los = "".join("L" if x.get("los") else "N" for x in reps)
        snr = " ".join(f"{x['snr_db']:.1f}" for x in reps if x.get("snr_db") is not None)
        dec = "".join("✓" if x.get("decoded") else "✗" for x in reps)
        delay = (r["t_arrival"] - r["t_gen"]) * 1e6 if r.get("t_arrival") is not None else None
        err = r.get("release_error_us")
        tab.add_row(str(r.get("i")), str(r.get("transmissions")), los, snr, dec,
                    "lost" if delay is None else f"{delay:.1f}", "" if err is None else f"{err:.2f}",
                    style=None if r.get("delivered") else "red")
    return tab


def render_queue(feed: RunFeed) -> Table:
    tab = Table(title="receiver queue (AoI, VoI, SI)", expand=True, title_justify="left")
    for col in ("cmd", "AoI µs", "VoI m", "SI", "budget µs"):
        tab.add_column(col, justify="right")
    rec = feed.last or {}
    head = rec.get("cmd")
    for cmd, aoi, voi, si, remaining in rec.get("queue") or []:
        tab.add_row(str(cmd), _fmt(aoi, 1e6, ".1f"), _fmt(voi, 1.0, ".2f"), _fmt(si, 1.0, ".3g"),
                    "∞" if remaining is None else _fmt(remaining, 1e6, ".1f"),
                    style="bold" if cmd == head else None)
    return tab


def _fmt(x, scale: float, spec: str) -> str:
    return "" if x is None else format(x * scale, spec)


def render_counters(feed: RunFeed) -> Table:
    g = Table.grid(padding=(0, 2))
    final = feed.delivered + feed.lost
    m = feed.running_mse()
    g.add_row("running MSE", "—" if m is None else f"{m:.1f} m²",
              "delivered", str(feed.delivered), "lost", str(feed.lost),
              "loss", f"{feed.lost / final:.3f}" if final else "—",
              "tx/cmd", f"{feed.transmissions / final:.2f}" if final else "—")
    g.add_row("‖p − g‖ per TTI", Text(sparkline(feed.errors), style="cyan"),
              "now", f"{feed.errors[-1]:.1f} m" if feed.errors else "—")
    return g


def dashboard(feed: RunFeed) -> Panel:
    return Panel(Group(render_progress(feed), render_counters(feed), render_commands(feed), render_queue(feed)),
                 title="gsrc-mav up", border_style="blue")
