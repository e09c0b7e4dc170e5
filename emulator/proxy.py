"""The link-emulating proxy: a GCS side, a vehicle side, and the emulated C&C downlink between them.

One thread runs everything: it waits on both sockets with ``select`` (microsecond timeouts, unlike epoll's whole
milliseconds), wakes ``spin`` seconds before the next release (a repetition draw needs no such precision: it is
slept to), and polls the sockets without blocking until that moment, so a release goes out within a few
microseconds of its time while traffic keeps flowing; a release within ``guard`` goes before the next datagram.
A single thread also keeps the GIL out of the timing (a spinning release thread would hold it against the
forwarder for a whole switch interval).

The parts, one job each:

- forwarding, written once for both directions (:meth:`Proxy._forward`, :mod:`emulator.forward`): each side's
  frames leave towards the other in the order that side sent them. GCS -> vehicle: C&C frames (by message id) go
  through :class:`~emulator.link.CcLink` (Alg. 3 over the A2G channel); vehicle -> GCS is the ideal uplink, and its
  position reports give the UAV position the channel is evaluated at (stamped on the shared clock, with a wait
  for the report of each draw's instant: :meth:`Proxy._draw_hold`, docs/design.md §4). With
  ``emulation.frames: all`` every other frame, both ways, crosses the channel too
  (:class:`~emulator.link.FrameChannel`). A byte-identical copy of a recent datagram is dropped before any parsing;
  malformed frames are counted per side and dropped, the valid frames of the same datagram still go through.
- the trace writer (:mod:`emulator.trace`): a JSONL line per C&C once its fate is known, in the loop's slack,
  bounded; ``.tlog`` files per side.
- with a radio (scenario section ``radio``, docs/radio.md), :mod:`emulator.airlink`: every frame both ways goes
  through it once its FIFO lets it go, in place of the per-frame channel; hooked in by :meth:`Proxy._install_radio`
  alone, so the ``clean`` path has no radio work on it.
- the vehicle-side gap tracker (:mod:`emulator.gaps`), RADIO_STATUS (:mod:`emulator.radio`), the summary
  (:meth:`Proxy.summary`, typed as :class:`gsrc_mav.records.ProxySummary`).

The hot path reads no more than it needs: a datagram that is one valid frame is recognised from its header and CRC
(:func:`~emulator.frames.single`) and, unless it is C&C, sent on unchanged; C&C frames and LOCAL_POSITION_NED give
only the fields used (:class:`~emulator.frames.FieldReader`), not a pymavlink message object.
"""

from __future__ import annotations

import math
import select
import signal
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from gsrc_mav.mavlink.clock import EpochLatch, SharedClock
from gsrc_mav.mavlink.endpoint import Endpoint
from gsrc_mav.mavlink.frames import ned_to_paper
from gsrc_mav.mavlink.position import STAMP_WINDOW_S, PositionTracker
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import Scenario
from gsrc_mav.records import ProxySummary, percentiles, write_json_atomic

from . import frames as fr
from .airlink import ProxyRadio
from .forward import Side, earliest_ready
from .gaps import GapTracker
from .link import CcCommand, CcLink, FrameChannel
from .radio import RadioStatus
from .trace import TraceWriter, trace_line

DEFAULT_CC_TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
LOCAL_POSITION_NED = fr.MSG_ID["LOCAL_POSITION_NED"]
LOCAL_POSITION_NED_COV = fr.MSG_ID["LOCAL_POSITION_NED_COV"]
SYSTEM_TIME = fr.MSG_ID["SYSTEM_TIME"]
TLOG_FLUSH_S = 1.0
_TLOG_STAMP = struct.Struct(">Q")


class Tlog:
    """A pymavlink telemetry log: each frame preceded by its wall time in µs, 8 bytes big-endian."""

    def __init__(self, path: Path):
        self.f = open(path, "wb")

    def write(self, wall: float, data, spans=None) -> None:
        """One frame, or the frames at ``spans`` ((start, end) in ``data``), each with its stamp."""
        stamp = _TLOG_STAMP.pack(int(wall * 1e6))
        if spans is None:
            self.f.write(stamp + bytes(data))
            return
        for start, end in spans:
            self.f.write(stamp + bytes(data[start:end]))

    def close(self) -> None:
        self.f.close()


@dataclass
class ProxyConfig:
    scenario: Scenario
    scheme: str
    gcs: str = "udpin:127.0.0.1:14550"
    vehicle: str = "udpout:127.0.0.1:14560"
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
        scheme = sc.scheme(cfg.scheme)
        self.k_max = sc.k_max_of(scheme)
        self.t_rep = sc.link.t_rep
        self.cc_ids = frozenset(fr.msgid_of(name) for name in cfg.cc_types)
        self.positions = PositionTracker(sc.trajectory.p0)
        self.epoch = EpochLatch(sc.emulation.time_scale, cfg.epoch)   # the link's clock once latched
        channel = A2GChannel(sc.channel)
        self.link = CcLink(channel, self.k_max, self.t_rep, sc.timing.tti, cfg.seed,
                           self.positions, self.epoch.clock, cfg.max_inflight, on_final=self._on_final)
        # emulation.frames = all: the other frames of each side cross the channel too (docs/design.md §4).
        self.frames_all = sc.emulation.frames == "all"
        self._frame_channels = {name: FrameChannel(channel, cfg.seed, k, self.positions, sc.emulation.time_scale)
                                for k, name in enumerate(("gcs", "vehicle"))} if self.frames_all else {}
        self.stop_reason: str | None = None
        self.partial = False
        self.side_gcs: Side | None = None
        self.side_vehicle: Side | None = None
        self.trace: TraceWriter | None = None
        self.radio = RadioStatus(cfg.radio_status_hz, sc.channel.noise_dbm)
        self.gaps = GapTracker()
        self.cc_decode_errors = 0
        self.cc_order_drops = 0             # C&C frames refused because the GCS side's FIFO was full
        self.position_reports = 0
        self.position_decode_errors = 0
        self.position_stamps_refused = 0    # stamped reports not on the shared clock (or before it was set)
        self.draws_waited = 0               # draws that waited for the vehicle's report of their instant
        self._hold: list | None = None      # [heap tie, wall until which that draw waits, counted in draws_waited]
        # The fields the proxy reads. A C&C type without time_boot_ms (or with arrays) is decoded by pymavlink and
        # fails there the same way: counted in cc_decode_errors.
        self._cc_readers: dict[int, fr.FieldReader | None] = {}
        for msgid in self.cc_ids:
            try:
                self._cc_readers[msgid] = fr.FieldReader(msgid, ("time_boot_ms",))
            except ValueError:
                self._cc_readers[msgid] = None
        self._position_reader = fr.FieldReader(LOCAL_POSITION_NED, ("x", "y", "z", "vx", "vy", "vz"))
        self._stamped_reader = fr.FieldReader(LOCAL_POSITION_NED_COV,
                                              ("time_usec", "x", "y", "z", "vx", "vy", "vz"))
        self._system_time_reader = fr.FieldReader(SYSTEM_TIME, ("time_unix_usec", "time_boot_ms"))
        # What the proxy reads of the frames it forwards, by the side that sent them: the BS's epoch announcement
        # and the vehicle's position reports. One table for both of _forward's frame paths; a dict lookup per
        # frame is as cheap as comparing the msgid and the side.
        self._readers = {"gcs": {SYSTEM_TIME: self._system_time},
                         "vehicle": {LOCAL_POSITION_NED: self._position, LOCAL_POSITION_NED_COV: self._stamped}}
        self._final_count = 0
        self._wall_start = None
        self.egress = None
        if cfg.egress_queue is not None:
            from .egress import EGRESS_LINK_ID, EgressQueue

            signing = None
            if cfg.signing_key is not None:
                from gsrc_mav.mavlink.signing import Signing

                signing = Signing(cfg.signing_key, link_id=EGRESS_LINK_ID)
            self.egress = EgressQueue(sc, cfg.egress_queue, self._egress_send, self.epoch, cfg.egress_refresh_hz,
                                      signing)
        self.air: ProxyRadio | None = None
        if sc.radio.enabled:
            self._install_radio(channel)

    # ---- the radio (docs/radio.md) ----------------------------------------------------------------
    def _install_radio(self, channel: A2GChannel) -> None:
        """Every frame both ways through the radio: the frames each side's FIFO lets go (C&C once Alg. 3 releases
        it) are offered to that side's radio instead of being sent, and the radio sends them on. Installed as
        instance methods over the class's, so a proxy without a radio runs the class's code unchanged."""
        if self.egress is not None:
            raise ValueError("a radio and --egress-queue together are not supported: the egress queue would sit "
                             "behind the radio; use one of them")
        sc = self.cfg.scenario
        self.frames_all, self._frame_channels = False, {}     # the radio is every frame's link
        self.air = ProxyRadio(sc.radio, channel, self.cfg.seed, sc.emulation.time_scale, self.now(),
                              self._air_deliver, self._air_lost_cc, self._air_status, self._air_where)
        self.radio = RadioStatus(0.0, sc.channel.noise_dbm)   # each radio reports itself (SideStatus) instead
        offer = self.air.offer
        self._pass = lambda src, dst, data, spans, t: (
            offer(0 if src is self.side_gcs else 1, data, spans, t) if not src.out.q
            else src.out.push_frame(data, spans, t))
        self._send_from_gcs = lambda data, spans, _due: offer(0, data, spans, self.now())
        self._send_from_vehicle = lambda data, spans, _due: offer(1, data, spans, self.now())
        self._release_cc = lambda cmd, _due: offer(0, cmd.data, None, self.now(), cmd)
        self.next_wall = self._next_wall_radio
        self._release_due = self._release_due_radio

    def _next_wall_radio(self) -> float | None:
        a, b = Proxy.next_wall(self), self.air.next_wall()
        return b if a is None else a if b is None else min(a, b)

    def _release_due_radio(self) -> None:
        self.air.run_until_wall(self.now())
        Proxy._release_due(self)

    def _air_deliver(self, side: int, frame: bytes, cmd: CcCommand | None, wall_due: float) -> None:
        """Out of the far radio: to the other side's socket (a C&C frame as Alg. 3's release would go)."""
        if cmd is not None:
            Proxy._release_cc(self, cmd, wall_due)
            return
        src, dst = (self.side_gcs, self.side_vehicle) if side == 0 else (self.side_vehicle, self.side_gcs)
        src.counted_send(dst, frame, None, self.now())

    def _air_lost_cc(self, _side: int, cmd: CcCommand, cause: str, wall: float) -> None:
        if not cmd.final:
            self.link.lost_on_radio(cmd, cause, wall)

    def _air_status(self, side: int, data: bytes) -> None:
        """A radio's RADIO_STATUS to its own device: not over the air."""
        s = self.side_gcs if side == 0 else self.side_vehicle
        if s.ep.send(data):
            self.radio.sent += 1
            if s.tlog is not None:
                s.tlog.write(self.now(), data)

    def _air_where(self, wall: float):
        clock = self.link.clock
        t = clock.emulated(wall) if clock is not None else None
        return t, self.positions.at(t, clock)

    @property
    def clock(self) -> SharedClock | None:
        return self.link.clock

    @property
    def epoch_source(self) -> str | None:
        return self.epoch.source

    @property
    def gcs(self) -> Endpoint | None:
        return self.side_gcs.ep if self.side_gcs is not None else None

    @property
    def vehicle(self) -> Endpoint | None:
        return self.side_vehicle.ep if self.side_vehicle is not None else None

    # ---- set-up and tear-down ---------------------------------------------------------------------
    def open(self) -> None:
        """Open both sides and the output files (separate from ``run`` so a caller can report readiness)."""
        tlogs = {}
        if self.cfg.tlog_dir:
            d = Path(self.cfg.tlog_dir)
            d.mkdir(parents=True, exist_ok=True)
            tlogs = {"gcs": Tlog(d / "proxy-gcs.tlog"), "vehicle": Tlog(d / "proxy-vehicle.tlog")}
        gcs_ep = Endpoint(self.cfg.gcs)
        try:
            veh_ep = Endpoint(self.cfg.vehicle)
        except Exception:
            gcs_ep.close()
            raise
        self.side_gcs = Side("gcs", gcs_ep, tlogs.get("gcs"))
        self.side_vehicle = Side("vehicle", veh_ep, tlogs.get("vehicle"))
        if self.cfg.trace:
            self.trace = TraceWriter(self.cfg.trace, self._trace_line, self.now)

    def close(self) -> dict:
        """Write the trace lines (those of commands still in flight too), the summary; close everything. Returns
        the summary."""
        if self.trace is not None:
            self.trace.close(self.link.pending())
        summary = self.summary()
        for side in (self.side_gcs, self.side_vehicle):
            if side is not None:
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
        """Wall time of the earliest of the link's draws and arrivals and the frames waiting in either direction."""
        link = self.link
        dl = link.next_deadline()
        if dl is not None:
            hold = self._draw_hold(dl)
            dl = link.clock.wall(dl) if hold is None else max(hold, link.clock.wall(dl))
        gcs, veh = self.side_gcs.out, self.side_vehicle.out
        # Both directions empty, the usual case, costs no call: these two run on every datagram.
        return earliest_ready(dl, gcs, veh) if gcs.q or veh.q else dl

    def next_release(self) -> float | None:
        """The earliest moment a frame leaves (a C&C release, a frame waiting in a direction), not a draw: only
        these need the loop awake and polling at their time."""
        r = self.link.next_release()
        gcs, veh = self.side_gcs.out, self.side_vehicle.out
        return earliest_ready(r, gcs, veh) if gcs.q or veh.q else r

    # ---- the loop ---------------------------------------------------------------------------------
    def run(self) -> None:
        now = self.now
        gcs, veh, radio = self.side_gcs, self.side_vehicle, self.radio
        fds = [gcs.ep.fileno(), veh.ep.fileno()]
        cfg = self.cfg
        spin = cfg.spin
        self._wall_start = start = now()
        radio.start(start)
        next_flush = start + TLOG_FLUSH_S
        end = start + cfg.duration if cfg.duration else math.inf
        linger_until = math.inf
        trace = self.trace
        streams = [s.ep for s in (gcs, veh) if s.ep.stream]    # TCP sides: (re)connected between reads
        while self.stop_reason is None:
            t = now()
            wake = min(radio.next, next_flush, end, linger_until)
            deadline = self.next_wall()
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
            precise = self.next_release()
            timeout = min(wake - t, 0.1)
            if precise is not None and precise - t - spin < timeout:
                timeout = precise - t - spin
            if trace is not None and trace.backlog:
                timeout = 0.0
            readable, _, _ = select.select(fds, [], [], timeout if timeout > 0 else 0)
            for ep in streams:
                ep.keep_up()
            if readable:
                if fds[0] in readable:
                    self._forward(gcs, veh)
                if fds[1] in readable:
                    self._forward(veh, gcs)
                if veh.ep.refused != self.gaps.refused_seen:
                    self.gaps.refused(now(), veh.ep.refused)
            if deadline is not None:
                self._release_due()
            t = now()
            if egress is not None and egress.clock is not None:
                egress.run_until_wall(t)
            # Releases first: RADIO_STATUS waits while one is near, but not past RADIO_DEFER_S (a busy link).
            if t >= radio.next and radio.due(t, self.next_release(), spin):
                self._radio_status(t)
            if t >= next_flush:
                for side in (gcs, veh):
                    if side.tlog is not None:
                        side.tlog.f.flush()
                next_flush = t + TLOG_FLUSH_S
            if t >= end:
                self.request_stop("duration", partial=False)
            if cfg.stop_after is not None and linger_until == math.inf and self._final_count >= cfg.stop_after:
                linger_until = t + cfg.linger
            if t >= linger_until:
                self.request_stop("stop_after", partial=False)
            if trace is not None and trace.backlog:
                trace.slack(t, self.next_wall())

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
        """Fire what the link owes by now (draws, arrivals), then let each direction's frames go whose turn has
        come, in order."""
        t = self.now()
        link = self.link
        dl = link.next_deadline()
        if dl is not None:
            # The link is a process of the scheduling contract; it is the loop's only one, so it is driven in line
            # (as Scheduler.run_until_wall would, without a layer per event on the hot path): every event whose
            # wall time has come fires, each at its own emulated time.
            fire, wall = link.fire, link.clock.wall
            while dl is not None and wall(dl) <= t:
                hold = self._draw_hold(dl)
                if hold is not None and t < hold:
                    if not self._hold[2]:
                        self._hold[2] = True
                        self.draws_waited += 1
                    break             # a draw waiting for its position report; what follows it waits too
                fire(dl)
                dl = link.next_deadline()
        gcs, veh = self.side_gcs, self.side_vehicle
        if gcs.out.q:
            gcs.out.fire(t, self._send_from_gcs, self._release_cc)
        if veh.out.q:
            veh.out.fire(t, self._send_from_vehicle, None)

    def _draw_hold(self, t: float) -> float | None:
        """The wall time until which the link's next event, a repetition's draw at ``t``, waits for the vehicle's
        stamped report of ``t``; None when it need not (not a draw, the report has come, or the vehicle sends no
        stamped reports). The wait ends ``2 spin`` before the arrival the draw would have if made now and before
        the next release due, so it never makes a release late, and after ``position_wait``."""
        positions = self.positions
        if not positions.stamped or positions.covers(t):
            return None
        link = self.link
        ahead = link.draw_ahead()
        if ahead is None:
            return None
        tie = ahead[0]
        if self._hold is None or self._hold[0] != tie:
            _, t_draw, t_arrival = ahead
            clock, margin = link.clock, 2 * self.cfg.spin
            end = clock.wall(t_draw + self.cfg.position_wait)
            if t_arrival != math.inf:
                end = min(end, clock.wall(t_arrival) - margin)
            release = link.next_release()
            if release is not None:
                end = min(end, release - margin)
            self._hold = [tie, end, False]
        return self._hold[1]

    def _send_from_gcs(self, data: bytes, spans, _due: float) -> None:
        self.side_gcs.counted_send(self.side_vehicle, data, spans, self.now())

    def _send_from_vehicle(self, data: bytes, spans, _due: float) -> None:
        self.side_vehicle.counted_send(self.side_gcs, data, spans, self.now())

    def _release_cc(self, cmd: CcCommand, due: float) -> None:
        """A C&C frame whose arrival time and turn have come: to the vehicle (or its egress queue)."""
        if self.egress is not None:
            self._egress_arrival(cmd, due)
            return
        veh, gaps = self.side_vehicle, self.gaps
        ok = veh.ep.send(cmd.data)
        t = self.now()
        if ok:
            if gaps.open is not None:
                cmd.vehicle_unreachable = True       # sent, but most likely into a closed port
                gaps.open["cc_released_into_gap"] += 1
            self.link.released(cmd, t, due)
            self.side_gcs.frames_forwarded += 1
            self.side_gcs.bytes_forwarded += len(cmd.data)
            if veh.tlog is not None:
                veh.tlog.write(t, cmd.data)
        else:
            # The vehicle side could not take it (no peer yet, its port closed): final, and not a channel loss.
            if veh.ep.refused != gaps.refused_seen:
                gaps.refused(t, veh.ep.refused)
            if gaps.open is not None:
                gaps.open["cc_send_failed"] += 1
            self.link.send_failed_at(cmd, veh.ep.last_error or "send failed", t)

    def _egress_arrival(self, cmd: CcCommand, due: float) -> None:
        """Delivered C&C goes into the egress queue, which sends its own setpoints (emulator/egress.py)."""
        t = self.now()
        egress = self.egress
        egress.start(t)
        self.link.released(cmd, t, due)
        egress.arrival(cmd.data, cmd.state.t_arrival, t)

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

    def _heard_in_gap(self, stamped: list[tuple[float, bytes]]) -> list[bytes]:
        """The vehicle side's datagrams while a gap is open: the first one the kernel took in after the gap opened
        closes it (those before are the dead vehicle's last words)."""
        gaps = self.gaps
        for stamp, _ in stamped:
            if gaps.heard(self.now(), stamp):
                break
        return [data for _, data in stamped]

    # ---- forwarding, both directions --------------------------------------------------------------
    def _forward(self, src: Side, dst: Side) -> None:
        """Every datagram waiting at ``src``: copies dropped, frames validated, C&C into the link, positions read,
        the rest towards ``dst`` in order."""
        now = self.now
        single = fr.single
        is_copy = src.copies.is_copy
        from_gcs = src is self.side_gcs
        cc_ids = self.cc_ids if from_gcs else ()
        readers = self._readers["gcs" if from_gcs else "vehicle"]
        tlog_in = src.tlog
        gaps = None if from_gcs else self.gaps
        # A TCP side's units are whole frames (gsrc_mav.mavlink.framing.StreamJoiner); its connection's end is
        # counted in the endpoint's ``refused``, which opens a gap, and the next bytes read close it.
        if gaps is not None and gaps.open is not None:
            datagrams = self._heard_in_gap(src.ep.recv_stamped())
        else:
            datagrams = src.ep.recv()
        for data in datagrams:
            self._release_first()
            if is_copy(data):
                continue
            msgid = single(data)
            t = now()
            if msgid is not None:
                # One valid frame, the common datagram: no Frame objects, no copies.
                if tlog_in is not None:
                    tlog_in.write(t, data)
                if msgid in cc_ids:
                    self._submit_cc(data, msgid, t)
                else:
                    if msgid in readers:
                        readers[msgid](data, t)
                    self._pass(src, dst, data, None, t)
                self._release_if_due()
                continue
            found, bad, _ = fr.scan(data, reasons=src.reasons)
            if bad:
                src.malformed += bad
            if tlog_in is not None and found:
                tlog_in.write(t, data, [(f.start, f.end) for f in found])
            passing = []
            for f in found:
                if len(found) > 1 and is_copy(data[f.start:f.end]):
                    continue        # a frame repeated in (or across) datagrams: a copy as well
                if f.msgid in cc_ids:
                    self._submit_cc(data[f.start:f.end], f.msgid, t)
                    continue
                if f.msgid in readers:
                    readers[f.msgid](data[f.start:f.end], t)
                passing.append(f)
            if passing:
                if len(passing) == len(found) and not bad and len(found) > 0:
                    out = data                    # the datagram unchanged
                    spans = [(f.start, f.end) for f in passing]
                else:
                    out = b"".join(data[f.start:f.end] for f in passing)
                    spans, at = [], 0
                    for f in passing:
                        spans.append((at, at + f.end - f.start))
                        at += f.end - f.start
                self._pass(src, dst, out, spans, t)
            # A burst must not hold back a release that has come due.
            self._release_if_due()

    def _pass(self, src: Side, dst: Side, data: bytes, spans, t: float) -> None:
        """A frame (or the passing frames of one datagram) that needs no repetition: at once if nothing of its side
        waits ahead of it; otherwise (or through the channel, frames: all) into its side's FIFO."""
        if self.frames_all:
            ready = self._frame_channels[src.name].arrival(len(data), t, self.link.clock)
            if ready is None:
                src.channel_lost += 1 if spans is None else len(spans)
                return
            src.out.push_frame(data, spans, ready)
            return
        if not src.out.q:
            src.counted_send(dst, data, spans, t)
        else:
            src.out.push_frame(data, spans, t)

    def _system_time(self, frame: bytes, _wall: float) -> None:
        """The BS's epoch announcement (docs/design.md §2) sets the clock exactly, unless one is set already (by
        --epoch, or an earlier announcement or C&C: a running clock is never moved); forwarded either way."""
        if self.link.clock is None and self.epoch.announced(*self._system_time_reader.read(frame)):
            self.link.clock = self.epoch.clock

    def _submit_cc(self, frame: bytes, msgid: int, wall: float) -> None:
        try:
            reader = self._cc_readers[msgid]
            time_boot_ms = int(reader.read(frame)[0] if reader is not None else fr.decode(frame).time_boot_ms)
        except Exception:
            self.cc_decode_errors += 1
            return
        out = self.side_gcs.out
        if out.full():
            self.cc_order_drops += 1
            return
        link = self.link
        if link.clock is None and self.epoch.first_cc(wall, time_boot_ms):
            link.clock = self.epoch.clock    # no --epoch and no announcement: the first C&C fixes it (design.md §2)
        cmd = link.submit(frame, msgid, time_boot_ms, wall)
        if cmd is not None:
            out.push_cc(cmd)
        self._release_if_due()     # repetition 1 is due at t_gen, which has passed: draw it now

    def _position(self, frame: bytes, wall: float) -> None:
        try:
            f = self._position_reader.read(frame)
        except Exception:
            self.position_decode_errors += 1
            return
        if not all(map(math.isfinite, f)):
            self.position_decode_errors += 1
            return
        p, v = ned_to_paper(f[:3]), ned_to_paper(f[3:])
        if not self.positions.stamped:       # stamped reports, where they come, say the same exactly
            self.positions.update(p, v, wall)
        self.position_reports += 1
        if self.egress is not None:
            self.egress.anchor(p, wall)

    def _stamped(self, frame: bytes, wall: float) -> None:
        """A position report stamped on the shared clock (LOCAL_POSITION_NED_COV, time_usec = wall µs since the
        epoch; vehicle_sim/telemetry.py ``position_report``): the UAV's path from its stamp on."""
        try:
            f = self._stamped_reader.read(frame)
        except Exception:
            self.position_decode_errors += 1
            return
        if not all(map(math.isfinite, f[1:])):
            self.position_decode_errors += 1
            return
        clock = self.link.clock
        t = clock.from_boot_us(f[0]) if clock is not None else None
        if t is None or abs(clock.wall(t) - wall) > STAMP_WINDOW_S:
            self.position_stamps_refused += 1
            return
        self.positions.report(t, ned_to_paper(f[1:4]), ned_to_paper(f[4:]), clock.from_boot_us(1))

    def _radio_status(self, wall: float) -> None:
        data = self.radio.frame(wall, self.link)
        gcs = self.side_gcs
        if gcs.ep.send(data):
            self.radio.sent += 1
            if gcs.tlog is not None:
                gcs.tlog.write(wall, data)

    # ---- output -----------------------------------------------------------------------------------
    def _on_final(self, cmd: CcCommand) -> None:
        self._final_count += 1
        if self.trace is not None:
            self.trace.add(cmd)      # written in the loop's slack, after the releases

    def _trace_line(self, cmd: CcCommand) -> str:
        return trace_line(cmd, self.clock)

    def summary(self) -> ProxySummary:
        link = self.link
        gcs, veh = self.side_gcs, self.side_vehicle
        scale = self.cfg.scenario.emulation.time_scale
        final = link.delivered + link.lost

        def side_count(side, attr):
            return getattr(side, attr) if side is not None else 0

        def ep_count(side, attr):
            return getattr(side.ep, attr) if side is not None else 0

        return ProxySummary(
            partial=bool(self.partial),
            stopped_by=self.stop_reason,
            scheme=self.cfg.scheme,
            k_max=self.k_max,
            t_rep=self.t_rep,
            time_scale=scale,
            frames=self.cfg.scenario.emulation.frames,
            epoch=self.clock.epoch if self.clock is not None else None,
            epoch_source=self.epoch_source,
            seed=self.cfg.seed,
            gcs=self.cfg.gcs,
            vehicle=self.cfg.vehicle,
            cc_types=list(self.cfg.cc_types),
            wall_duration_s=(self.now() - self._wall_start) if self._wall_start else 0.0,
            frames_gcs_to_vehicle=side_count(gcs, "frames_forwarded"),
            frames_vehicle_to_gcs=side_count(veh, "frames_forwarded"),
            bytes_gcs_to_vehicle=side_count(gcs, "bytes_forwarded"),
            bytes_vehicle_to_gcs=side_count(veh, "bytes_forwarded"),
            cc_received=link.received,
            cc_delivered=link.delivered,
            cc_lost=link.lost,
            cc_pending=len(link.inflight),
            repetitions=link.transmissions,
            repetitions_beyond_first=link.repetitions_beyond_first,
            avg_transmissions=link.transmissions / link.received if link.received else None,
            loss_rate=link.lost / final if final else None,
            malformed_dropped_gcs=side_count(gcs, "malformed"),
            malformed_dropped_vehicle=side_count(veh, "malformed"),
            frames_dropped_malformed={s.name: {r: s.reasons.get(r, 0) for r in fr.REASONS}
                                      for s in (gcs, veh) if s is not None},
            duplicates_dropped={s.name: s.copies.copies for s in (gcs, veh) if s is not None},
            # Each direction keeps its order: frames that waited behind an earlier one, and frames refused with
            # the direction's FIFO full (C&C counted apart).
            order_held={s.name: s.out.held for s in (gcs, veh) if s is not None},
            order_drops={s.name: s.out.dropped for s in (gcs, veh) if s is not None},
            cc_order_drops=self.cc_order_drops,
            frames_channel_lost={s.name: s.channel_lost for s in (gcs, veh) if s is not None},
            cc_decode_errors=self.cc_decode_errors,
            queue_drops=link.queue_drops,
            cc_send_failed=link.send_failed,
            **self.gaps.summary(),
            vehicle_refused=ep_count(veh, "refused"),
            gcs_clients_evicted=ep_count(gcs, "clients_evicted"),
            # Datagrams the kernel dropped before the proxy read them (a receive buffer full under a flood).
            kernel_drops={name: s.ep.kernel_drops() if s is not None else None
                          for name, s in (("gcs", gcs), ("vehicle", veh))},
            send_errors=ep_count(gcs, "send_errors") + ep_count(veh, "send_errors"),
            streams={s.name: s.ep.stream_counts() for s in (gcs, veh) if s is not None},
            position_reports=self.position_reports,
            position_decode_errors=self.position_decode_errors,
            position_reports_stamped=self.positions.stamped,
            position_stamps_refused=self.position_stamps_refused,
            draws_waited_for_position=self.draws_waited,
            draws_before_position_report=link.draws_before_report,
            radio_status_sent=self.radio.sent,
            release_error_wall_us=percentiles(link.release_errors_wall, 1e6),
            release_error_us=percentiles(link.release_errors_wall, 1e6 / scale),
            trace=self.trace.summary() if self.trace is not None else None,
            egress=self.egress.summary() if self.egress is not None else None,
            radio=self._radio_summary() if self.air is not None else None,
            held=self._held(),
        )

    def _held(self) -> dict:
        """Every structure that grows with the traffic, its size now and its bound (tests/test_soak.py)."""
        out = self.link.held()
        for side in (self.side_gcs, self.side_vehicle):
            if side is not None:
                out.update(side.held())
        if self.trace is not None:
            out["trace_backlog"] = {"size": len(self.trace.backlog), "bound": self.trace.backlog_max}
        if self.egress is not None:
            out.update(self.egress.held())
        return out

    def _radio_summary(self) -> dict:
        """The radio's accounts, per direction: every frame offered is delivered, dropped at a full air queue,
        lost on the air (by cause) or still pending; malformed frames never reach it (counted beside)."""
        out = self.air.summary()
        for name, side in (("gcs", self.side_gcs), ("vehicle", self.side_vehicle)):
            out[name]["malformed"] = side.malformed if side is not None else 0
        out["cc_lost_on_radio"] = self.link.radio_lost
        return out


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
