"""The radio link: two radios (the GCS side's, the vehicle side's) and the air between them, one process of the
scheduling contract (docs/design.md §2) on emulated seconds of its own clock.

A frame offered by side s crosses s's serial line into s's air queue (:mod:`.air`; dropped whole if the queue is
full), waits for the air (:mod:`.medium`: TDM or full duplex), goes out in an air packet with the frames packed with
it (:class:`~.air.Packetiser`), whose loss the direction's causes decide (:mod:`.loss`), and, if its packet (every
piece of it) got through and no byte of it was lost, crosses the far radio's serial line to the other device.
Every frame ends in exactly one count: delivered, dropped at a full air queue, dropped at the far radio's full
serial-out buffer, or lost on the air by one cause; until then it is pending (:meth:`RadioLink.accounts`).

The link takes time as an argument and knows nothing of sockets: ``offer`` a frame, ``next_deadline()``/``fire(t)``
move it, ``on_deliver(side, token, t)`` and ``on_lost(side, token, cause, t)`` give the outcome, ``on_status(side,
status, t)`` asks for a RADIO_STATUS to side s's device. ``where(t)`` gives (scenario time or None, the UAV's
position) at the radio's time t, for the channel and the outages.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..channel import A2GChannel
from ..scenario import Radio, RadioSide
from .air import AirPacket, AirQueue, Packetiser, RadioFrame, SerialLine
from .loss import LOSS_CAUSES, PacketLoss
from .medium import FullDuplex, Tdm
from .stats import RadioStats
from .timing import ideal_timing, sik_tdm

SIDES = ("gcs", "vehicle")


@dataclass(frozen=True)
class RadioStatusFields:
    """One RADIO_STATUS as radio s reports it to its own device."""

    rssi: int
    remrssi: int
    txbuf: int
    noise: int
    remnoise: int
    rxerrors: int
    fixed: int


class RadioCounts:
    """One direction's tallies; ``offered == delivered + dropped_full + dropped_out + sum(lost) + pending``."""

    __slots__ = ("offered", "offered_bytes", "delivered", "delivered_bytes", "dropped_full", "dropped_out", "lost",
                 "packets", "packets_lost", "max_queue_bytes")

    def __init__(self):
        self.offered = self.offered_bytes = self.delivered = self.delivered_bytes = self.dropped_full = 0
        self.dropped_out = 0
        self.lost = {c: 0 for c in LOSS_CAUSES}
        self.packets = self.packets_lost = self.max_queue_bytes = 0

    def not_delivered(self, cause: str) -> None:
        """A frame that went through its radio but not out of the far one: dropped at the full serial-out, or lost."""
        if cause == "dropped_out":
            self.dropped_out += 1
        else:
            self.lost[cause] += 1


def settle(frame: RadioFrame, bytes_loss, serial_out: SerialLine, out_bytes: int, t: float) -> str | None:
    """A frame's fate once its last piece is through at ``t``: its packets' cause, else lost to byte errors
    (``bytes_loss``, a draw per frame), else dropped at the far radio's full serial-out buffer; None: delivered."""
    if frame.cause is None and bytes_loss.frame_lost(frame.n):
        frame.cause = "bytes"
    if frame.cause is None and serial_out.backlog(t) + frame.n > out_bytes:
        frame.cause = "dropped_out"     # the far radio's serial-out buffer is full
    return frame.cause


class RadioSideState:
    """One radio: its serial line in, its air queue, the loss of what it sends, its serial line out, its stats."""

    def __init__(self, cfg: RadioSide, far: RadioSide, radio: Radio, channel: A2GChannel, rng: np.random.Generator):
        self.serial_in = SerialLine(radio.serial_baud)
        self.serial_out = SerialLine(radio.serial_baud)     # the far radio writes what this side sent
        self.out_bytes = far.serial_out_bytes                # from its serial-out buffer
        self.queue = AirQueue(cfg.buffer_bytes)
        self.loss = PacketLoss.of(cfg, channel, rng)
        self.stats = RadioStats(channel.cfg.noise_dbm)      # what this radio received (from the other side)
        self.counts = RadioCounts()
        self.on_air: tuple[AirPacket, str | None, float] | None = None   # packet, cause, SNR dB
        self.deliveries: deque[tuple[float, RadioFrame]] = deque()    # through the far serial line, in order
        self.pending = 0


class RadioLink:
    def __init__(self, radio: Radio, channel: A2GChannel, rngs: tuple[np.random.Generator, np.random.Generator],
                 where: Callable[[float], tuple[float | None, tuple]],
                 on_deliver: Callable[[int, object, float], None],
                 on_lost: Callable[[int, object, str, float], None] | None = None,
                 on_status: Callable[[int, RadioStatusFields, float], None] | None = None):
        if not radio.enabled:
            raise ValueError("the clean preset has no radio")
        self.cfg = radio
        self.where = where
        self.on_deliver, self.on_lost, self.on_status = on_deliver, on_lost, on_status
        self.sides = (RadioSideState(radio.gcs, radio.vehicle, radio, channel, rngs[0]),
                      RadioSideState(radio.vehicle, radio.gcs, radio, channel, rngs[1]))
        if radio.tdm:
            self.tdm = sik_tdm(radio.air_rate_bps, radio.packet_bytes, radio.max_window_s)
            self.air = self.tdm.air
            payload = radio.packet_bytes - self.air.trailer_bytes
            whole = self.air.fits(self.tdm.window)      # a frame longer than a window holds goes in pieces
            self.medium = Tdm(self.tdm, payload)
        else:
            self.tdm = None
            self.air = ideal_timing(radio.air_rate_bps)
            payload = whole = radio.packet_bytes
            self.medium = FullDuplex(self.air, payload)
        if whole < 1:
            raise ValueError(f"a TDM window of {self.tdm.window:g} s carries no byte at this air rate")
        self.packetiser = Packetiser(payload, whole)
        self.status_period = 1.0 / radio.status_hz if radio.status_hz else None
        self.status_next = [0.0, 0.0] if self.status_period else [math.inf, math.inf]
        self.status_sent = [0, 0]
        self._next: float | None = None     # next_deadline(), kept until offer, fire or a skip changes the link
        self._next_known = False

    # ---- input ------------------------------------------------------------------------------------
    def offer(self, side: int, n_bytes: int, t: float, token: object = None, heartbeat: bool = False) -> bool:
        """Side ``side``'s device writes a frame of ``n_bytes`` to its radio at ``t``; False if its queue is full
        (the frame is dropped and counted). A HEARTBEAT is where SiK injects its RADIO_STATUS (status_hz 0)."""
        s = self.sides[side]
        c = s.counts
        c.offered += 1
        c.offered_bytes += n_bytes
        if heartbeat and self.status_period is None:
            self._status(side, t)
        self.medium.wake(t, self)          # the idle turns up to now, before this frame can be seen
        frame = RadioFrame(side, n_bytes, t, s.serial_in.send(t, n_bytes), token)
        self._next_known = False          # after the medium's catching up too (its callbacks may have asked)
        if not s.queue.offer(frame):
            c.dropped_full += 1
            return False
        s.pending += 1
        if s.queue.used > c.max_queue_bytes:
            c.max_queue_bytes = s.queue.used
        return True

    # ---- the scheduling contract --------------------------------------------------------------------
    def busy(self) -> bool:
        a, b = self.sides
        return bool(a.queue.q or b.queue.q or a.on_air or b.on_air)

    def next_deadline(self) -> float | None:
        """The earliest event: a delivery, the air's next, a RADIO_STATUS. Asked on every datagram; computed once
        per change of the link."""
        if self._next_known:
            return self._next
        best = self.medium.next_deadline(self)
        d = self.next_delivery()
        if d is not None and (best is None or d < best):
            best = d
        for t in self.status_next:
            if t < math.inf and (best is None or t < best):
                best = t
        self._next, self._next_known = best, True
        return best

    def next_delivery(self) -> float | None:
        """The time the far radio next hands a frame to its device (the earliest of both directions)."""
        best = None
        for s in self.sides:
            if s.deliveries and (best is None or s.deliveries[0][0] < best):
                best = s.deliveries[0][0]
        return best

    def skip_missed_status(self, t: float) -> None:
        """The runner is at ``t`` and could not run the link for a while (a stall): of the periodic RADIO_STATUS
        reports due by then, only the latest is still sent (at its time), as a radio that was busy reports once."""
        period = self.status_period
        if period is None:
            return
        for k, due in enumerate(self.status_next):
            if due + period <= t:
                self.status_next[k] = due + period * math.floor((t - due) / period)
                self._next_known = False

    def fire(self, t: float) -> None:
        """Deliveries due at ``t`` first, then the air, then RADIO_STATUS."""
        self._fire(t)
        self._next_known = False          # after the event, whatever its callbacks asked meanwhile

    def _fire(self, t: float) -> None:
        for k, s in enumerate(self.sides):
            if s.deliveries and s.deliveries[0][0] <= t:
                t_del, frame = s.deliveries.popleft()
                s.pending -= 1
                s.counts.delivered += 1
                s.counts.delivered_bytes += frame.n
                self.on_deliver(k, frame.token, t_del)
                return
        air = self.medium.next_deadline(self)
        if air is not None and air <= t:
            self.medium.fire(air, self)
            return
        for k in (0, 1):
            if self.status_next[k] <= t:
                self.status_next[k] += self.status_period
                self._status(k, t)
                return

    # ---- the medium's calls ---------------------------------------------------------------------------
    def ready(self, side: int, t: float) -> bool:
        return self.sides[side].queue.ready(t)

    def ready_at(self, side: int) -> float | None:
        s = self.sides[side]
        return s.queue.head_ready_at() if s.on_air is None else None

    def start(self, side: int, t: float, n_max: int) -> float | None:
        """A packet of side ``side``'s ready frames goes on air at ``t``; its air time, or None (none ready/fits).
        Its fate is drawn now, at the UAV's position as it goes out."""
        s = self.sides[side]
        packet = self.packetiser.fill(s.queue, t, n_max)
        if packet is None:
            return None
        t_scenario, position = self.where(t)
        cause, snr_db = s.loss.packet(t_scenario, position)
        s.on_air = (packet, cause, snr_db)
        s.counts.packets += 1
        return self.air.airtime(packet.n_bytes)

    def end(self, side: int, t: float) -> None:
        """Side ``side``'s packet on air is through at ``t``: its frames go on to the far device, or are lost."""
        s = self.sides[side]
        packet, cause, snr_db = s.on_air
        s.on_air = None
        far = self.sides[1 - side]
        if cause != "outage":
            far.stats.packet(snr_db, cause is not None)    # the far radio heard it, well or not
        if cause is not None:
            s.counts.packets_lost += 1
        for frame, _ in packet.pieces:
            if cause is not None and frame.cause is None:
                frame.cause = cause
            if frame.remaining:
                continue                 # more pieces to come
            if settle(frame, s.loss.bytes, s.serial_out, s.out_bytes, t) is not None:
                s.pending -= 1
                s.counts.not_delivered(frame.cause)
                if self.on_lost is not None:
                    self.on_lost(side, frame.token, frame.cause, t)
            else:
                s.deliveries.append((s.serial_out.send(t, frame.n), frame))

    # ---- reporting ------------------------------------------------------------------------------------
    def _status(self, side: int, t: float) -> None:
        if self.on_status is None:
            return
        me, other = self.sides[side], self.sides[1 - side]
        self.status_sent[side] += 1
        self.on_status(side, status_fields(me.queue, me.stats, other.stats), t)

    def accounts(self) -> dict[str, dict]:
        """Per direction (by the side that sent): every frame offered, and where it went."""
        return {name: direction_accounts(s.counts, s.pending, s.queue, s.stats, self.status_sent[k])
                for k, (name, s) in enumerate(zip(SIDES, self.sides))}


def status_fields(queue: AirQueue, stats: RadioStats, remote: RadioStats) -> RadioStatusFields:
    """What a radio with air queue ``queue`` and receive statistics ``stats`` reports; ``remote``: the far radio's."""
    return RadioStatusFields(rssi=stats.rssi, remrssi=remote.rssi, txbuf=queue.txbuf(), noise=stats.noise,
                             remnoise=remote.noise, rxerrors=min(stats.rxerrors, 65535), fixed=stats.fixed)


def direction_accounts(c: RadioCounts, pending: int, queue: AirQueue, stats: RadioStats, status_sent: int) -> dict:
    """One direction's accounts: ``offered == delivered + dropped_full + dropped_out + sum(lost) + pending``; beside
    them the sending radio's air queue, its received signal and the RADIO_STATUS it sent."""
    return {"offered": c.offered, "delivered": c.delivered, "dropped_full": c.dropped_full,
            "dropped_out": c.dropped_out, "lost": dict(c.lost), "pending": pending,
            "offered_bytes": c.offered_bytes, "delivered_bytes": c.delivered_bytes, "packets": c.packets,
            "packets_lost": c.packets_lost, "queue_bytes": queue.used,
            "max_queue_bytes": c.max_queue_bytes, "txbuf": queue.txbuf(),
            "rssi": stats.rssi, "rxerrors": stats.rxerrors, "radio_status_sent": status_sent}
