"""The link-emulating proxy: the GCS side, a side per vehicle, a router, and one link per vehicle between them
(docs/design.md §4, "The proxy as a composition").

One thread runs everything: it waits on every side's socket with ``select`` (microsecond timeouts, unlike epoll's
whole milliseconds), wakes ``spin`` seconds before the next release (a repetition draw needs no such precision: it
is slept to), and polls the sockets without blocking until that moment, so a release goes out within a few
microseconds of its time while traffic keeps flowing; a release within ``guard`` goes before the next datagram.
A single thread also keeps the GIL out of the timing (a spinning release thread would hold it against the
forwarder for a whole switch interval).

The parts, one job each:

- the sides (:class:`~emulator.forward.Side`): an endpoint each, its tlog, its copies window and tallies; read in
  one place of the loop (``keep_up()`` in :meth:`Proxy.run`, then ``recv()`` in
  :meth:`~emulator.ingress.Ingress.read`);
- the per-frame path, written once for every side (:mod:`emulator.ingress`): copies dropped, frames validated,
  routed, read (:mod:`emulator.reports`), C&C into its links' Alg. 3, the rest into its links' direction;
- the router (:mod:`emulator.router`): which links a GCS frame goes to, whether a vehicle's frame goes to the GCS;
- the links (:mod:`emulator.links`: :class:`~emulator.links.CleanLink`, :class:`~emulator.airlink.AirLink`), one
  per vehicle system id, their kind fixed here: what they let go comes back out through their sides, C&C through
  :meth:`Proxy._release_cc` (the vehicle gaps of :mod:`emulator.gaps`, the egress queue of :mod:`emulator.egress`);
- the trace writer (:mod:`emulator.trace`): a JSONL line per C&C once its fate is known, formatted only in the
  loop's slack; the summary (:mod:`emulator.summary`).
"""

from __future__ import annotations

import math
import select
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.endpoint import Endpoint
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import Scenario
from gsrc_mav.records import ProxySummary, write_json_atomic

from .airlink import air_links
from .deadlines import Deadlines
from .forward import Side, Tlog
from .ingress import Ingress
from .link import CcCommand
from .links import CleanLink
from .reports import Reports
from .router import Router
from .summary import proxy_summary
from .trace import TraceWriter, trace_line
from .tracelink import TraceLink

DEFAULT_CC_TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
TLOG_FLUSH_S = 1.0


@dataclass
class ProxyConfig:
    scenario: Scenario
    scheme: str
    gcs: str = "udpin:127.0.0.1:14550"
    vehicle: str | tuple[str, ...] = "udpout:127.0.0.1:14560"   # one endpoint per vehicle, in ``vehicles``' order
    vehicles: tuple[int, ...] = (1,)  # the vehicles' system ids, a link and a vehicle side each
    seed: int = 0
    epoch: float | None = None
    trace: str | None = None
    summary: str | None = None
    tlog_dir: str | None = None
    cc_types: tuple[str, ...] = DEFAULT_CC_TYPES
    radio_status_hz: float = 1.0
    max_inflight: int = 1024
    spin: float = 300e-6          # wall seconds before a release at which the loop stops sleeping and polls
    guard: float = 30e-6          # a release this close is waited for before the next datagram is handled
    # Emulated seconds a repetition's draw may wait for the vehicle's stamped report of its instant (never past the
    # arrival it would have, nor a release due after it): the channel is then drawn where the vehicle was.
    position_wait: float = 100e-6
    duration: float | None = None     # stop cleanly after this many wall seconds
    stop_after: int | None = None     # stop cleanly once this many C&C frames are final (delivered or lost) ...
    linger: float = 0.5               # ... and this many wall seconds more of forwarding have passed
    egress_queue: str | None = None   # latest / vaqom: run that receiver queue here, in front of the autopilot
    egress_refresh_hz: float = 4.0
    signing_key: bytes | None = field(default=None, repr=False)   # signs the egress queue's frames only


class Proxy:
    def __init__(self, cfg: ProxyConfig, clock_fn=time.time):
        sc = cfg.scenario
        self.cfg = cfg
        self.now = clock_fn
        self.k_max = sc.k_max_of(sc.scheme(cfg.scheme))
        self.t_rep = sc.link.t_rep
        self.epoch = EpochLatch(sc.emulation.time_scale, cfg.epoch)   # the links' clock once latched
        if not cfg.vehicles or len(set(cfg.vehicles)) != len(cfg.vehicles) or not all(
                0 < s < 256 for s in cfg.vehicles):
            raise ValueError(f"vehicles: distinct system ids 1..255, got {cfg.vehicles!r}")
        if sc.radio.enabled and cfg.egress_queue is not None:
            raise ValueError("a radio and --egress-queue together are not supported: the egress queue would sit "
                             "behind the radio; use one of them")
        if cfg.egress_queue is not None and len(cfg.vehicles) > 1:
            raise ValueError("--egress-queue serves one vehicle")
        # The link kind is chosen here, once: the clean path builds and runs no radio code (docs/radio.md).
        channel = A2GChannel(sc.channel)
        if sc.radio.enabled:     # several vehicles share one radio network (docs/radio.md, "A fleet")
            self.links = air_links(cfg, channel, self.epoch, clock_fn, self._release_cc, self._on_final)
        else:
            kind = TraceLink if sc.link.trace is not None else CleanLink
            self.links = [kind(cfg, sysid, run, channel, self.epoch, clock_fn, self._release_cc, self._on_final)
                          for run, sysid in enumerate(cfg.vehicles)]
        self.deadlines = Deadlines(self.links)    # the links' times, read again only where a link was touched
        self.router = Router({link.sysid: link for link in self.links})
        self.stop_reason: str | None = None
        self.partial = False
        self.side_gcs: Side | None = None
        self.vehicle_sides: list[Side] = []
        self.sides: list[Side] = []
        self.trace: TraceWriter | None = None
        self._final_count = 0
        self._wall_start = None
        self._cpu_start = None
        self.egress = None
        if cfg.egress_queue is not None:
            from .egress import EGRESS_LINK_ID, EgressQueue

            signing = None
            if cfg.signing_key is not None:
                from gsrc_mav.mavlink.signing import Signing

                signing = Signing(cfg.signing_key, link_id=EGRESS_LINK_ID)
            self.egress = EgressQueue(sc, cfg.egress_queue, self._egress_send, self.epoch, cfg.egress_refresh_hz,
                                      signing)
        self.reports = Reports(self.epoch, self._latched, self.egress.anchor if self.egress is not None else None)
        self.ingress = Ingress(cfg.cc_types, self.router, self.reports, self.epoch, self._latched, clock_fn,
                               self._release_first, self._release_if_due,
                               self.deadlines.touch if len(self.links) > 1 else None)

    @property
    def link(self):
        """The first vehicle's link."""
        return self.links[0]

    @property
    def gaps(self):
        """The first vehicle side's gaps."""
        return self.links[0].gaps

    def vehicle_urls(self) -> tuple[str, ...]:
        """The vehicle endpoints, one per system id of ``vehicles``."""
        urls = (self.cfg.vehicle,) if isinstance(self.cfg.vehicle, str) else tuple(self.cfg.vehicle)
        if len(urls) != len(self.links):
            raise ValueError(f"{len(self.links)} vehicles need as many vehicle endpoints, got {len(urls)}")
        return urls

    @property
    def side_vehicle(self) -> Side | None:
        return self.vehicle_sides[0] if self.vehicle_sides else None

    @property
    def clock(self) -> SharedClock | None:
        return self.epoch.clock

    @property
    def epoch_source(self) -> str | None:
        return self.epoch.source

    @property
    def gcs(self) -> Endpoint | None:
        return self.side_gcs.ep if self.side_gcs is not None else None

    @property
    def vehicle(self) -> Endpoint | None:
        return self.side_vehicle.ep if self.side_vehicle is not None else None

    def _latched(self) -> None:
        """The shared clock is set (an announcement, the first C&C): every link's Alg. 3 runs on it."""
        for link in self.links:
            link.cc.clock = self.epoch.clock
        self.deadlines.touch_all()

    # ---- set-up and tear-down ---------------------------------------------------------------------
    def attach(self, gcs: Side, vehicles: list[Side]) -> None:
        """The sides, a vehicle side per link in order."""
        if len(vehicles) != len(self.links):
            raise ValueError(f"{len(self.links)} links need as many vehicle sides, got {len(vehicles)}")
        self.side_gcs, self.vehicle_sides = gcs, list(vehicles)
        self.sides = [gcs, *vehicles]
        for side, link in zip(vehicles, self.links):
            side.link = link
            link.attach(gcs, side)

    def open(self) -> None:
        """Open the sides and the output files (separate from ``run`` so a caller can report readiness). One
        vehicle's side is named ``vehicle`` (its tlog proxy-vehicle.tlog); a fleet's ``vehicle-<sysid>``."""
        urls = self.vehicle_urls()
        names = ["vehicle"] if len(urls) == 1 else [f"vehicle-{sysid}" for sysid in self.cfg.vehicles]
        d = Path(self.cfg.tlog_dir) if self.cfg.tlog_dir else None
        if d is not None:
            d.mkdir(parents=True, exist_ok=True)
        eps: list[Endpoint] = []
        try:
            for url in (self.cfg.gcs, *urls):
                eps.append(Endpoint(url))
        except Exception:
            for ep in eps:
                ep.close()
            raise
        sides = [Side(name, ep, Tlog(d / f"proxy-{name}.tlog") if d is not None else None)
                 for name, ep in zip(["gcs", *names], eps)]
        self.attach(sides[0], sides[1:])
        if self.cfg.trace:
            self.trace = TraceWriter(self.cfg.trace, self._trace_line, self.now)

    def close(self) -> dict:
        """Write the trace lines (those of commands still in flight too), the summary; close everything. Returns
        the summary."""
        if self.trace is not None:
            self.trace.close(sorted((c for link in self.links for c in link.cc.pending()), key=lambda c: c.n))
        summary = self.summary()
        for side in self.sides:
            if side.tlog is not None:
                side.tlog.close()
                side.tlog = None
            side.ep.close()
        if self.cfg.summary:
            write_json_atomic(self.cfg.summary, summary)
        return summary

    def request_stop(self, reason: str, partial: bool = True) -> None:
        self.partial = self.partial or partial
        self.stop_reason = self.stop_reason or reason

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            self.request_stop(signal.Signals(signum).name, partial=True)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    # ---- time -------------------------------------------------------------------------------------
    def next_wall(self) -> float | None:
        """Wall time of the links' earliest event (a draw, an arrival, a frame's turn, a radio event)."""
        return self.deadlines.next_deadline()

    def next_release(self) -> float | None:
        """The earliest moment a frame leaves a link, not a draw: only these need the loop awake and polling."""
        return self.deadlines.next_release()

    # ---- the loop ---------------------------------------------------------------------------------
    def run(self) -> None:
        now = self.now
        sides, links, cfg = self.sides, self.links, self.cfg
        fds = [s.ep.fileno() for s in sides]
        by_fd = dict(zip(fds, sides))
        spin = cfg.spin
        self._wall_start = start = now()
        self._cpu_start = time.process_time()     # the loop's own CPU time, for the summary (bench fleet)
        deadlines = self.deadlines
        for link in links:
            link.status.start(start)
            deadlines.set_status(link)
        next_flush = start + TLOG_FLUSH_S
        end = start + cfg.duration if cfg.duration else math.inf
        linger_until = math.inf
        trace = self.trace
        streams = [s.ep for s in sides if s.ep.stream]    # TCP sides: (re)connected between reads
        forward = self.ingress.forward
        while self.stop_reason is None:
            t = now()
            wake = min(next_flush, end, linger_until, deadlines.next_status())
            deadline = deadlines.next_deadline()
            if deadline is not None and deadline < wake:
                wake = deadline
            egress = self.egress
            if egress is not None and egress.start(t):
                e_dl = egress.next_wall()
                if e_dl - spin < wake:
                    wake = e_dl - spin       # the egress queue's sends are timed like releases
            # Sleep in select until ``spin`` before the next release (or egress send), then poll (timeout 0) until it
            # comes; other deadlines (draws, RADIO_STATUS, flushes) are slept to, not spun for, which keeps the CPU
            # time, and with it the scheduler's view of this process, low. Trace lines waiting: poll.
            precise = deadlines.next_release()
            timeout = min(wake - t, 0.1)
            if precise is not None and precise - t - spin < timeout:
                timeout = precise - t - spin
            if trace is not None and trace.backlog:
                timeout = 0.0
            readable, _, _ = select.select(fds, [], [], timeout if timeout > 0 else 0)
            for ep in streams:
                ep.keep_up()
            for fd in readable:         # by descriptor: a fleet's loop costs the sides that have data, not N
                side = by_fd[fd]
                forward(side)
                link = side.link
                if link is not None and side.ep.refused != link.gaps.refused_seen:
                    link.gaps.refused(now(), side.ep.refused)
            if deadline is not None:
                self._release_due()
            t = now()
            if egress is not None and egress.clock is not None:
                egress.run_until_wall(t)
            # Releases first: RADIO_STATUS waits while one is near, but not past RADIO_DEFER_S (a busy link).
            for link in deadlines.status_due(t):
                if link.status.due(t, link.next_release(), spin):
                    self._radio_status(link, t)
                deadlines.set_status(link)
            if t >= next_flush:
                for side in sides:
                    if side.tlog is not None:
                        side.tlog.f.flush()
                next_flush = t + TLOG_FLUSH_S
            if t >= end:
                self.request_stop("duration", partial=False)
            if cfg.stop_after is not None and linger_until == math.inf and self._final_count >= cfg.stop_after:
                linger_until = t + cfg.linger
            if t >= linger_until:
                self.request_stop("stop_after", partial=False)
            # The trace is off the forwarding path: lines are formatted only when select found nothing to read.
            if trace is not None and trace.backlog and not readable:
                trace.slack(t, deadlines.next_deadline())

    def _release_first(self) -> None:
        """Releases before other work: a release due within ``guard`` is waited for and sent before the caller
        handles its next datagram (a C&C frame's handling, tens of µs, would otherwise make it late)."""
        dl = self.next_release()
        if dl is None:
            return
        now = self.now
        t = now()
        if dl - t > self.cfg.guard:
            return
        while t < dl:
            t = now()
        self._release_due()

    def _release_if_due(self) -> None:
        """A release (or draw) that came due while a datagram was handled goes now, before the next one."""
        dl = self.next_wall()
        if dl is not None and dl <= self.now():
            self._release_due()

    def _release_due(self) -> None:
        """Every link fires what it owes by now, each event at its own time (those owing nothing are not asked)."""
        self.deadlines.fire(self.now())

    def _release_cc(self, link, cmd: CcCommand, due: float) -> None:
        """A C&C frame whose arrival time and turn have come: to its vehicle (or the egress queue)."""
        if self.egress is not None:
            t = self.now()
            self.egress.start(t)
            link.cc.released(cmd, t, due)
            self.egress.arrival(cmd.data, cmd.state.t_arrival, t)
            return
        gcs, veh = link.sides
        gaps = link.gaps
        ok = veh.ep.send(cmd.data)
        t = self.now()
        if ok:
            if gaps.open is not None:
                cmd.vehicle_unreachable = True       # sent, but most likely into a closed port
                gaps.open["cc_released_into_gap"] += 1
            link.cc.released(cmd, t, due)
            gcs.frames_forwarded += 1
            gcs.bytes_forwarded += len(cmd.data)
            veh.frames_sent += 1
            veh.bytes_sent += len(cmd.data)
            if veh.tlog is not None:
                veh.tlog.write(t, cmd.data)
        else:
            # The vehicle side could not take it (no peer yet, its port closed): final, and not a channel loss.
            if veh.ep.refused != gaps.refused_seen:
                gaps.refused(t, veh.ep.refused)
            if gaps.open is not None:
                gaps.open["cc_send_failed"] += 1
            link.cc.send_failed_at(cmd, veh.ep.last_error or "send failed", t)

    def _egress_send(self, data: bytes) -> bool:
        """The egress queue's own setpoints: the proxy's frames, not a side's, so outside either FIFO."""
        veh = self.side_vehicle
        if not veh.ep.send(data):
            return False
        self.side_gcs.frames_forwarded += 1
        self.side_gcs.bytes_forwarded += len(data)
        if veh.tlog is not None:
            veh.tlog.write(self.now(), data)
        return True

    def _radio_status(self, link, wall: float) -> None:
        data = link.status.frame(wall, link.cc)
        gcs = self.side_gcs
        if gcs.ep.send(data):
            link.status.sent += 1
            if gcs.tlog is not None:
                gcs.tlog.write(wall, data)

    # ---- output -----------------------------------------------------------------------------------
    def _on_final(self, cmd: CcCommand) -> None:
        self._final_count += 1
        if self.trace is not None:
            self.trace.add(cmd)      # its line is formatted in the loop's slack, after the releases

    def _trace_line(self, cmd: CcCommand) -> str:
        return trace_line(cmd, self.clock)

    def summary(self) -> ProxySummary:
        return proxy_summary(self)


def run_proxy(cfg: ProxyConfig, ready=None, signals: bool = True) -> dict:
    """Open, run until stopped, close; returns the summary. ``ready(proxy)`` is called once both sides are open."""
    proxy = Proxy(cfg)
    proxy.open()
    try:
        if signals:
            proxy.install_signal_handlers()
        if ready is not None:
            ready(proxy)
        proxy.run()
    except KeyboardInterrupt:
        proxy.request_stop("SIGINT", partial=True)
    finally:
        summary = proxy.close()
    return summary
