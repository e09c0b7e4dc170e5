"""The link-emulating proxy: a GCS side, a vehicle side, and the emulated C&C downlink between them.

One thread runs everything: it waits on both sockets with ``select`` (microsecond timeouts, unlike epoll's whole
milliseconds), wakes ``spin`` seconds before the next release (a repetition draw needs no such precision: it is
slept to), and polls the sockets without blocking until that moment, so a release goes out within a few
microseconds of its time while traffic keeps flowing; a release within ``guard`` goes before the next datagram.
A single thread also keeps the GIL out of the timing (a spinning release thread would hold it against the
forwarder for a whole switch interval).

- GCS -> vehicle: C&C frames (by message id) enter :class:`~emulator.link.CcLink`; all else is forwarded at once.
- vehicle -> GCS: forwarded at once (the ideal uplink); LOCAL_POSITION_NED also updates the UAV position the
  channel is evaluated at.
- Malformed frames are counted per side and dropped; the valid frames of the same datagram still go through.
- RADIO_STATUS goes to the GCS side ``radio_status_hz`` times a second.
- A JSONL trace line per C&C, written once its fate is known, in the loop's slack (releases first): serialised
  while no release is near, flushed when the backlog is empty and at least every ``TRACE_FLUSH_S``, and all of it
  on close (the signal handlers stop the loop, so a SIGINT/SIGTERM loses nothing). ``.tlog`` files per side, a
  summary JSON.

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
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from gsrc_mav.mavlink.clock import SharedClock, announced_epoch
from gsrc_mav.mavlink.endpoint import udp_kernel_drops
from gsrc_mav.mavlink.frames import ned_to_paper
from gsrc_mav.model.channel import A2GChannel
from gsrc_mav.model.scenario import Scenario
from gsrc_mav.records import dump_json, write_json_atomic

from . import frames as fr
from .endpoints import Endpoint
from .link import CcCommand, CcLink, PositionTracker, percentiles_us

DEFAULT_CC_TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
LOCAL_POSITION_NED = fr.MSG_ID["LOCAL_POSITION_NED"]
SYSTEM_TIME = fr.MSG_ID["SYSTEM_TIME"]
RADIO_SYSID = 51      # SiK radios report RADIO_STATUS as system '3' (51), component 'D' (68)
RADIO_COMPID = 68     # MAV_COMP_ID_TELEMETRY_RADIO
UINT8_MAX = 255
UINT16_MAX = 65535
_TLOG_STAMP = struct.Struct(">Q")
MAX_GAPS = 100        # vehicle-side gaps listed in the summary (the latest; gaps_total counts all)
RADIO_DEFER_S = 0.1   # how long RADIO_STATUS may wait for a moment clear of releases
TRACE_FLUSH_S = 0.25  # the trace reaches the file at least this often, however busy the loop
TRACE_BACKLOG = 4096  # past this many unwritten trace lines, they are written even with a release near
TRACE_SLICE_S = 1e-3  # at most this much wall time of trace writing per loop turn (a release may come next) ...
TRACE_MARGIN_S = 100e-6   # ... and none closer than this to the next deadline (a line takes ~20-40 µs)
TRACE_FORCED = 32     # lines written per turn regardless when the backlog is long or the flush overdue


def rssi_from_snr_db(snr_db: float | None, noise_dbm: float) -> int:
    """RADIO_STATUS rssi on the SiK scale (dBm ~ rssi / 1.9 - 127) from an SNR: received power = SNR + noise.

    0..254; 255 (UINT8_MAX) means unknown, as the message definition says.
    """
    if snr_db is None or not math.isfinite(snr_db):
        return UINT8_MAX
    return int(min(254, max(0, round((snr_db + noise_dbm + 127.0) * 1.9))))


class Tlog:
    """A pymavlink telemetry log: each frame preceded by its wall time in µs, 8 bytes big-endian."""

    def __init__(self, path: Path):
        self.f = open(path, "wb")

    def write(self, wall: float, data, frames_in: list[fr.Frame] | None = None) -> None:
        stamp = _TLOG_STAMP.pack(int(wall * 1e6))
        if frames_in is None:
            self.f.write(stamp + bytes(data))
            return
        for f in frames_in:
            self.f.write(stamp + bytes(data[f.start:f.end]))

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
    duration: float | None = None     # stop cleanly after this many wall seconds
    stop_after: int | None = None     # stop cleanly once this many C&C frames are final (delivered or lost) ...
    linger: float = 0.5               # ... and this many wall seconds more of forwarding have passed
    egress_queue: str | None = None   # latest / vaqom: run that receiver queue here, in front of the autopilot
    egress_refresh_hz: float = 4.0
    signing_key: bytes | None = field(default=None, repr=False)   # signs the egress queue's frames only


@dataclass
class Counters:
    frames_gcs_to_vehicle: int = 0
    frames_vehicle_to_gcs: int = 0
    bytes_gcs_to_vehicle: int = 0
    bytes_vehicle_to_gcs: int = 0
    malformed_gcs: int = 0
    malformed_vehicle: int = 0
    radio_status_sent: int = 0
    position_reports: int = 0
    position_decode_errors: int = 0
    cc_decode_errors: int = 0
    malformed_reasons_gcs: dict = field(default_factory=dict)       # frames.REASONS -> count
    malformed_reasons_vehicle: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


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
        clock = SharedClock(cfg.epoch, sc.emulation.time_scale) if cfg.epoch is not None else None
        self.link = CcLink(A2GChannel(sc.channel), self.k_max, self.t_rep, sc.timing.tti, cfg.seed,
                           self.positions, clock, cfg.max_inflight, on_final=self._on_final)
        self.counters = Counters()
        self.stop_reason: str | None = None
        self.partial = False
        self.gcs: Endpoint | None = None
        self.vehicle: Endpoint | None = None
        self._trace = None
        self._trace_backlog: deque[CcCommand] = deque()     # final commands whose trace line is not written yet
        self._trace_flushed = 0.0
        self._tlogs: dict[str, Tlog] = {}
        self._radio_mav = fr.dialect.MAVLink(None, srcSystem=RADIO_SYSID, srcComponent=RADIO_COMPID)
        # The fields the proxy reads. A C&C type without time_boot_ms (or with arrays) is decoded by pymavlink and
        # fails there the same way: counted in cc_decode_errors.
        self._cc_readers: dict[int, fr.FieldReader | None] = {}
        for msgid in self.cc_ids:
            try:
                self._cc_readers[msgid] = fr.FieldReader(msgid, ("time_boot_ms",))
            except ValueError:
                self._cc_readers[msgid] = None
        self._position_reader = fr.FieldReader(LOCAL_POSITION_NED, ("x", "y", "z", "vx", "vy", "vz"))
        self._system_time_reader = fr.FieldReader(SYSTEM_TIME, ("time_unix_usec", "time_boot_ms"))
        self.epoch_source = "command line" if clock is not None else None
        self._final_count = 0
        self._wall_start = None
        self.egress = None
        if cfg.egress_queue is not None:
            from .egress import EGRESS_LINK_ID, EgressQueue

            signing = None
            if cfg.signing_key is not None:
                from gsrc_mav.mavlink.signing import Signing

                signing = Signing(cfg.signing_key, link_id=EGRESS_LINK_ID)
            self.egress = EgressQueue(sc, cfg.egress_queue, self._egress_send, cfg.egress_refresh_hz, signing)
        # Gaps of the vehicle side: from its first port-unreachable report to the next frame heard from it.
        self._gap: dict | None = None
        self.gaps: deque[dict] = deque(maxlen=MAX_GAPS)
        self.gaps_total = 0
        self._refused_seen = 0

    @property
    def clock(self) -> SharedClock | None:
        return self.link.clock

    # ---- set-up and tear-down ---------------------------------------------------------------------
    def open(self) -> None:
        """Open both sides and the output files (separate from ``run`` so a caller can report readiness)."""
        self.gcs = Endpoint(self.cfg.gcs)
        self.vehicle = Endpoint(self.cfg.vehicle)
        if self.cfg.trace:
            Path(self.cfg.trace).parent.mkdir(parents=True, exist_ok=True)
            self._trace = open(self.cfg.trace, "w")
        if self.cfg.tlog_dir:
            d = Path(self.cfg.tlog_dir)
            d.mkdir(parents=True, exist_ok=True)
            self._tlogs = {"gcs": Tlog(d / "proxy-gcs.tlog"), "vehicle": Tlog(d / "proxy-vehicle.tlog")}

    def close(self) -> dict:
        """Write the trace lines of commands still in flight, the summary; close everything. Returns the summary."""
        self._drain_trace(math.inf)
        for cmd in self.link.pending():
            self._write_trace(cmd)
        summary = self.summary()
        if self._trace is not None:
            self._trace.close()
            self._trace = None
        for t in self._tlogs.values():
            t.close()
        self._tlogs = {}
        for ep in (self.gcs, self.vehicle):
            if ep is not None:
                ep.close()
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

    # ---- the loop ---------------------------------------------------------------------------------
    def run(self) -> None:
        now = self.now
        gcs, veh, link = self.gcs, self.vehicle, self.link
        cfg = self.cfg
        spin = cfg.spin
        period = 1.0 / cfg.radio_status_hz if cfg.radio_status_hz > 0 else math.inf
        self._wall_start = start = now()
        next_radio = start + period
        next_flush = start + 1.0
        end = start + cfg.duration if cfg.duration else math.inf
        linger_until = math.inf
        while self.stop_reason is None:
            fds = [gcs.fileno(), veh.fileno()]
            t = now()
            wake = min(next_radio, next_flush, end, linger_until)
            deadline = link.next_deadline()
            if deadline is not None and deadline < wake:
                wake = deadline
            egress = self.egress
            if egress is not None:
                if egress.clock is None and link.clock is not None:
                    egress.start(link.clock, t)
                e_dl = egress.next_deadline()
                if e_dl is not None and e_dl - spin < wake:
                    wake = e_dl - spin       # the egress queue's sends are timed like releases
            # Sleep in select until ``spin`` before the next release (or egress send), then poll (timeout 0) until it
            # comes; other deadlines (draws, RADIO_STATUS, flushes) are slept to, not spun for, which keeps the CPU
            # time, and with it the scheduler's view of this process, low. Trace lines waiting: poll.
            precise = link.next_release()
            timeout = min(wake - t, 0.1)
            if precise is not None and precise - t - spin < timeout:
                timeout = precise - t - spin
            if self._trace_backlog:
                timeout = 0.0
            readable, _, _ = select.select(fds, [], [], timeout if timeout > 0 else 0)
            if readable:
                if fds[0] in readable:
                    self._from_gcs()
                if fds[1] in readable:
                    self._from_vehicle()
                if veh.refused != self._refused_seen:
                    self._vehicle_refused(now())
            if deadline is not None:
                self._release_due()
            t = now()
            if egress is not None and egress.clock is not None:
                egress.run_until(t)
            # Releases first: RADIO_STATUS waits while one is near, but not past RADIO_DEFER_S (a busy link).
            nr = link.next_release() if t >= next_radio else None
            if t >= next_radio and (nr is None or nr - t >= spin or t - next_radio >= RADIO_DEFER_S):
                self._radio_status(t)
                next_radio += period * max(1, math.floor((t - next_radio) / period) + 1)
            if t >= next_flush:
                for tl in self._tlogs.values():
                    tl.f.flush()
                next_flush = t + 1.0
            if t >= end:
                self.request_stop("duration", partial=False)
            if cfg.stop_after is not None and linger_until == math.inf and self._final_count >= cfg.stop_after:
                linger_until = t + cfg.linger
            if t >= linger_until:
                self.request_stop("stop_after", partial=False)
            if self._trace_backlog:
                self._trace_slack(t)

    def _trace_slack(self, t: float) -> None:
        """Trace lines in the loop's slack: until TRACE_MARGIN_S before the next deadline, at most TRACE_SLICE_S."""
        until = t + TRACE_SLICE_S
        dl = self.link.next_deadline()
        if dl is not None and dl - TRACE_MARGIN_S < until:
            until = dl - TRACE_MARGIN_S
        # Busy without a break: the file must still advance, a few lines at a time.
        forced = len(self._trace_backlog) > TRACE_BACKLOG or t - self._trace_flushed >= TRACE_FLUSH_S
        self._drain_trace(until, TRACE_FORCED if forced else 0)

    def _drain_trace(self, until: float, at_least: int = 0) -> None:
        """Write backlog lines while the wall clock is before ``until`` (and ``at_least`` lines); flush once the
        backlog is empty or the flush is due."""
        backlog = self._trace_backlog
        now = self.now
        while backlog and (at_least > 0 or now() < until):
            at_least -= 1
            self._write_trace(backlog.popleft())
        if self._trace is not None and (not backlog or now() - self._trace_flushed >= TRACE_FLUSH_S):
            self._trace.flush()
            self._trace_flushed = now()

    def _release_first(self) -> None:
        """Releases before other work: a release due within ``guard`` is waited for and sent before the caller
        handles its next datagram (a C&C frame's handling, tens of µs, would otherwise make it late)."""
        dl = self.link.next_release()
        if dl is None:
            return
        now = self.now
        t = now()
        if dl - t > self.cfg.guard:
            return
        while t < dl:
            t = now()
        self._release_due()

    def _vehicle_refused(self, wall: float) -> None:
        """The vehicle side's port answered port-unreachable: a gap opens (the vehicle is down or restarting)."""
        self._refused_seen = self.vehicle.refused
        if self._gap is None:
            self._gap = {"wall_from": wall, "wall_to": None, "cc_released_into_gap": 0, "cc_send_failed": 0}
            self.gaps_total += 1
            self.gaps.append(self._gap)

    def _vehicle_heard(self, wall: float) -> None:
        self._gap["wall_to"] = wall
        self._gap["duration_s"] = wall - self._gap["wall_from"]
        self._gap = None

    def _release_if_due(self) -> None:
        """A release (or draw) that came due while a datagram was handled goes now, before the next one."""
        dl = self.link.next_deadline()
        if dl is not None and dl <= self.now():
            self._release_due()

    def _release_due(self) -> None:
        link = self.link
        deadline = link.next_deadline()
        if deadline is None or deadline > self.now():
            return
        veh = self.vehicle
        tlog = self._tlogs.get("vehicle")
        for cmd in link.due(self.now()):
            if self.egress is not None:
                self._egress_arrival(cmd)
                continue
            ok = veh.send(cmd.data)
            t = self.now()
            if ok:
                if self._gap is not None:
                    cmd.vehicle_unreachable = True       # sent, but most likely into a closed port
                    self._gap["cc_released_into_gap"] += 1
                link.released(cmd, t)
                self.counters.frames_gcs_to_vehicle += 1
                self.counters.bytes_gcs_to_vehicle += len(cmd.data)
                if tlog is not None:
                    tlog.write(t, cmd.data)
            else:
                # The vehicle side could not take it (no peer yet, its port closed): final, and not a channel loss.
                if veh.refused != self._refused_seen:
                    self._vehicle_refused(t)
                if self._gap is not None:
                    self._gap["cc_send_failed"] += 1
                link.send_failed_at(cmd, veh.last_error or "send failed")

    def _egress_arrival(self, cmd: CcCommand) -> None:
        """Delivered C&C goes into the egress queue, which sends its own setpoints (emulator/egress.py)."""
        t = self.now()
        egress = self.egress
        if egress.clock is None:
            egress.start(self.link.clock, t)
        self.link.released(cmd, t)
        egress.arrival(cmd.data, cmd.state.t_arrival, t)

    def _egress_send(self, data: bytes) -> bool:
        if not self.vehicle.send(data):
            return False
        c = self.counters
        c.frames_gcs_to_vehicle += 1
        c.bytes_gcs_to_vehicle += len(data)
        tlog = self._tlogs.get("vehicle")
        if tlog is not None:
            tlog.write(self.now(), data)
        return True

    def _from_gcs(self) -> None:
        c = self.counters
        veh = self.vehicle
        cc_ids = self.cc_ids
        tlog_in = self._tlogs.get("gcs")
        tlog_out = self._tlogs.get("vehicle")
        reasons = c.malformed_reasons_gcs
        now = self.now
        single = fr.single
        for data in self.gcs.recv():
            self._release_first()
            msgid = single(data)
            if msgid is not None:
                # One valid frame, the common datagram: no Frame objects, no copies.
                t = now()
                if tlog_in is not None:
                    tlog_in.write(t, data)
                if msgid == SYSTEM_TIME:
                    self._system_time(data)
                if msgid in cc_ids:
                    self._submit_cc(data, msgid, t)
                elif veh.send(data):
                    c.frames_gcs_to_vehicle += 1
                    c.bytes_gcs_to_vehicle += len(data)
                    if tlog_out is not None:
                        tlog_out.write(t, data)
                self._release_if_due()
                continue
            found, bad, _ = fr.scan(data, reasons=reasons)
            if bad:
                c.malformed_gcs += bad
            t = self.now()
            if tlog_in is not None:
                tlog_in.write(t, data, found)
            for f in found:
                if f.msgid == SYSTEM_TIME:
                    self._system_time(data[f.start:f.end])
            if not bad and not any(f.msgid in cc_ids for f in found):
                if found and veh.send(data):      # the fast path: the datagram, unchanged
                    c.frames_gcs_to_vehicle += len(found)
                    c.bytes_gcs_to_vehicle += len(data)
                    if tlog_out is not None:
                        tlog_out.write(t, data, found)
            else:
                passing = []
                for f in found:
                    if f.msgid in cc_ids:
                        self._submit_cc(data[f.start:f.end], f.msgid, t)
                    else:
                        passing.append(f)
                if passing:
                    out = b"".join(data[f.start:f.end] for f in passing)
                    if veh.send(out):
                        c.frames_gcs_to_vehicle += len(passing)
                        c.bytes_gcs_to_vehicle += len(out)
                        if tlog_out is not None:
                            tlog_out.write(t, data, passing)
            # A burst must not hold back a release that has come due.
            self._release_if_due()

    def _system_time(self, frame: bytes) -> None:
        """The BS's epoch announcement (docs/design.md §2) sets the clock exactly, unless one is set already (by
        --epoch, or an earlier announcement or C&C: a running clock is never moved); forwarded either way."""
        if self.link.clock is None:
            epoch = announced_epoch(*self._system_time_reader.read(frame))
            if epoch is not None:
                self.link.clock = SharedClock(epoch, self.cfg.scenario.emulation.time_scale)
                self.epoch_source = "SYSTEM_TIME"

    def _submit_cc(self, frame: bytes, msgid: int, wall: float) -> None:
        try:
            reader = self._cc_readers[msgid]
            time_boot_ms = int(reader.read(frame)[0] if reader is not None else fr.decode(frame).time_boot_ms)
        except Exception:
            self.counters.cc_decode_errors += 1
            return
        link = self.link
        if link.clock is None:
            # No --epoch and no announcement: the first C&C fixes it, epoch = wall_now - time_boot_ms / 1000
            # (docs/design.md §2).
            link.clock = SharedClock(wall - time_boot_ms / 1000.0, self.cfg.scenario.emulation.time_scale)
            self.epoch_source = "first C&C"
        link.submit(frame, msgid, time_boot_ms, wall)
        self._release_if_due()     # repetition 1 is due at t_gen, which has passed: draw it now

    def _from_vehicle(self) -> None:
        c, gcs, now = self.counters, self.gcs, self.now
        tlog_in, tlog_out = self._tlogs.get("vehicle"), self._tlogs.get("gcs")
        reasons = c.malformed_reasons_vehicle
        for data in self.vehicle.recv():
            if self._gap is not None:
                self._vehicle_heard(now())
            self._release_first()
            msgid = fr.single(data)
            if msgid is not None:
                # One valid frame (most telemetry): forwarded unchanged without Frame objects.
                t = now()
                if tlog_in is not None:
                    tlog_in.write(t, data)
                if msgid == LOCAL_POSITION_NED:
                    self._position(data, t)
                if gcs.send(data):
                    c.frames_vehicle_to_gcs += 1
                    c.bytes_vehicle_to_gcs += len(data)
                    if tlog_out is not None:
                        tlog_out.write(t, data)
                self._release_if_due()
                continue
            found, bad, _ = fr.scan(data, reasons=reasons)
            if bad:
                c.malformed_vehicle += bad
            t = self.now()
            if tlog_in is not None:
                tlog_in.write(t, data, found)
            for f in found:
                if f.msgid == LOCAL_POSITION_NED:
                    self._position(data[f.start:f.end], t)
            if not found:
                continue
            out = data if not bad else b"".join(data[f.start:f.end] for f in found)
            if gcs.send(out):
                c.frames_vehicle_to_gcs += len(found)
                c.bytes_vehicle_to_gcs += len(out)
                if tlog_out is not None:
                    tlog_out.write(t, data, found)
            self._release_if_due()

    def _position(self, frame: bytes, wall: float) -> None:
        try:
            f = self._position_reader.read(frame)
        except Exception:
            self.counters.position_decode_errors += 1
            return
        if not all(map(math.isfinite, f)):
            self.counters.position_decode_errors += 1
            return
        p, v = ned_to_paper(f[:3]), ned_to_paper(f[3:])
        self.positions.update(p, v, wall)
        self.counters.position_reports += 1
        if self.egress is not None:
            self.egress.anchor(p, wall)

    def _radio_status(self, wall: float) -> None:
        link = self.link
        rssi = rssi_from_snr_db(link.mean_recent_snr_db(wall), self.cfg.scenario.channel.noise_dbm)
        noise = rssi_from_snr_db(0.0, self.cfg.scenario.channel.noise_dbm)
        txbuf = int(round(100 * (1 - len(link.inflight) / link.max_inflight)))
        # The A2G channel is taken as reciprocal, so the local and remote radio see the same signal.
        msg = self._radio_mav.radio_status_encode(rssi, rssi, txbuf, noise, noise,
                                                  min(link.lost, UINT16_MAX),
                                                  min(link.repetitions_beyond_first, UINT16_MAX))
        data = msg.pack(self._radio_mav)
        self._radio_mav.seq = (self._radio_mav.seq + 1) % 256
        if self.gcs.send(data):
            self.counters.radio_status_sent += 1
            tl = self._tlogs.get("gcs")
            if tl is not None:
                tl.write(wall, data)

    # ---- output -----------------------------------------------------------------------------------
    def _on_final(self, cmd: CcCommand) -> None:
        self._final_count += 1
        if self._trace is not None:
            self._trace_backlog.append(cmd)      # written in the loop's slack, after the releases

    def _write_trace(self, cmd: CcCommand) -> None:
        if self._trace is None:
            return
        self._trace.write(dump_json(cmd.record(self.clock)) + "\n")

    def summary(self) -> dict:
        link, c = self.link, self.counters
        scale = self.cfg.scenario.emulation.time_scale
        final = link.delivered + link.lost
        return {
            "partial": bool(self.partial),
            "stopped_by": self.stop_reason,
            "scheme": self.cfg.scheme,
            "k_max": self.k_max,
            "t_rep": self.t_rep,
            "time_scale": scale,
            "epoch": self.clock.epoch if self.clock is not None else None,
            "epoch_source": self.epoch_source,
            "seed": self.cfg.seed,
            "gcs": self.cfg.gcs,
            "vehicle": self.cfg.vehicle,
            "cc_types": list(self.cfg.cc_types),
            "wall_duration_s": (self.now() - self._wall_start) if self._wall_start else 0.0,
            "frames_gcs_to_vehicle": c.frames_gcs_to_vehicle,
            "frames_vehicle_to_gcs": c.frames_vehicle_to_gcs,
            "bytes_gcs_to_vehicle": c.bytes_gcs_to_vehicle,
            "bytes_vehicle_to_gcs": c.bytes_vehicle_to_gcs,
            "cc_received": link.received,
            "cc_delivered": link.delivered,
            "cc_lost": link.lost,
            "cc_pending": len(link.inflight),
            "repetitions": link.transmissions,
            "repetitions_beyond_first": link.repetitions_beyond_first,
            "avg_transmissions": link.transmissions / link.received if link.received else None,
            "loss_rate": link.lost / final if final else None,
            "malformed_dropped_gcs": c.malformed_gcs,
            "malformed_dropped_vehicle": c.malformed_vehicle,
            "frames_dropped_malformed": {side: {r: reasons.get(r, 0) for r in fr.REASONS} for side, reasons in
                                         (("gcs", c.malformed_reasons_gcs), ("vehicle", c.malformed_reasons_vehicle))},
            "cc_decode_errors": c.cc_decode_errors,
            "queue_drops": link.queue_drops,
            "cc_send_failed": link.send_failed,
            "vehicle_gaps": list(self.gaps),
            "vehicle_gaps_total": self.gaps_total,
            "vehicle_refused": self.vehicle.refused if self.vehicle else 0,
            "gcs_clients_evicted": self.gcs.clients_evicted if self.gcs else 0,
            # Datagrams the kernel dropped before the proxy read them (a receive buffer full under a flood).
            "kernel_drops": {side: udp_kernel_drops(ep.sock) if ep is not None and ep.sock is not None else None
                             for side, ep in (("gcs", self.gcs), ("vehicle", self.vehicle))},
            "send_errors": ((self.gcs.send_errors if self.gcs else 0)
                            + (self.vehicle.send_errors if self.vehicle else 0)),
            "position_reports": c.position_reports,
            "position_decode_errors": c.position_decode_errors,
            "radio_status_sent": c.radio_status_sent,
            "release_error_wall_us": percentiles_us(link.release_errors_wall),
            "release_error_us": percentiles_us(link.release_errors_wall, scale),
            "egress": self.egress.summary() if self.egress is not None else None,
        }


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
