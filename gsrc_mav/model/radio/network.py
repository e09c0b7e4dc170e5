"""Several vehicles on one radio network: one GCS radio and N vehicle radios on one NETID, as SiK's multipoint
firmware runs them (RFDesign's SiK multipoint, ``Firmware/radio/tdm.c``, ``parameters.c``; docs/radio.md, "A fleet
on one radio network").

The GCS radio is the base, node 0, and vehicle k (0-based) is node k + 1; NODECOUNT = N + 1. Each node transmits
in its own slot, in node order (``nodeTransmitSeq % nodeCount == nodeId``), and a round ends with the base's sync
slot, which carries no data (:class:`~.timing.MultipointTiming`). So two radios never transmit at once: what a
shared channel does to a stock SiK pair's firmware on one NETID (collisions, QGC #5681) is the case this firmware
exists to avoid. The slots are fixed: an idle node's slot goes unused (the firmware's rule without its
``USE_TICK_YIELD`` bonus, which lets a later node use a slot its owner yielded; not modelled, so an idle network
answers later here than a real one, a busy one the same).

What is shared, as on a real network: the GCS radio's serial line in, its air queue (``radio.gcs.buffer_bytes``:
every vehicle's uplink frames wait in it, in the order the GCS wrote them), its slot, and its serial-out buffer and
line to the GCS (every vehicle's telemetry comes out of it). Each vehicle radio has its own. A packet from the GCS
radio may carry frames for several vehicles; each vehicle hears it through its own loss (the UAV's position, its
bursts and outages: ``radio.gcs``'s settings, that vehicle's draws), a packet from vehicle k reaches the GCS
through k's (``radio.vehicle``'s). The draws of vehicle k's two directions come from the Generators the caller
gives for k (the proxy: its vehicle ``run``'s, as a single vehicle's radio's).

Accounts per vehicle and direction (by the side that sent) and in all: offered = delivered + dropped_full +
dropped_out + sum(lost) + pending, always. :meth:`RadioNetwork.port` gives vehicle k the interface of a
:class:`~.link.RadioLink` (``offer``, ``next_deadline()`` / ``fire(t)``, ``accounts()``, its callbacks), the
network's events shared by every port.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable

import numpy as np

from ..channel import A2GChannel
from ..scenario import Radio
from .air import AirPacket, AirQueue, Packetiser, RadioFrame, SerialLine
from .link import RadioCounts, direction_accounts, settle, status_fields
from .loss import LOSS_CAUSES, PacketLoss
from .stats import RadioStats
from .timing import multipoint_tdm

GCS_NODE = 0
UP, DOWN = 0, 1          # a direction by the side that sent: the GCS's, the vehicle's


class Node:
    """One radio of the network: its serial line in, its air queue, its serial-out line and buffer, what it hears."""

    __slots__ = ("serial_in", "queue", "serial_out", "out_bytes", "stats", "status_sent", "status_next")

    def __init__(self, cfg, radio: Radio, noise_dbm: float):
        self.serial_in = SerialLine(radio.serial_baud)
        self.queue = AirQueue(cfg.buffer_bytes)
        self.serial_out = SerialLine(radio.serial_baud)
        self.out_bytes = cfg.serial_out_bytes
        self.stats = RadioStats(noise_dbm)
        self.status_sent = 0
        self.status_next = math.inf


def network_error(radio: Radio, vehicles: int) -> str | None:
    """Why ``vehicles`` cannot share ``radio``'s network, or None: several vehicles share one only on TDM slots."""
    if vehicles > 1 and not radio.tdm:
        return (f"radio {radio.preset}: {vehicles} vehicles on one radio network need TDM (SiK multipoint's "
                "slots); a full-duplex radio is one pair, set radio.tdm=true or run one vehicle")
    return None


class RadioNetwork:
    """The GCS radio and ``len(rngs)`` vehicle radios on one multipoint network, one process of the scheduling
    contract on the radio's emulated seconds. ``rngs[k]``: vehicle k's (uplink, downlink) Generators."""

    def __init__(self, radio: Radio, channel: A2GChannel, rngs: list[tuple[np.random.Generator, np.random.Generator]]):
        if not radio.enabled:
            raise ValueError("the clean preset has no radio")
        n = len(rngs)
        why = network_error(radio, n)
        if why is not None:
            raise ValueError(why)
        self.cfg = radio
        self.n = n
        self.timing = multipoint_tdm(radio.air_rate_bps, radio.packet_bytes, n + 1)
        self.packetiser = Packetiser(self.timing.payload, self.timing.whole())
        noise = channel.cfg.noise_dbm
        self.nodes = [Node(radio.gcs, radio, noise)] + [Node(radio.vehicle, radio, noise) for _ in range(n)]
        self.loss = [(PacketLoss.of(radio.gcs, channel, up), PacketLoss.of(radio.vehicle, channel, down))
                     for up, down in rngs]
        self.counts = [(RadioCounts(), RadioCounts()) for _ in range(n)]
        self.pending = [[0, 0] for _ in range(n)]
        self.ports: list[NetworkPort | None] = [None] * n
        self.status_period = 1.0 / radio.status_hz if radio.status_hz else None
        if self.status_period:
            for node in self.nodes:
                node.status_next = 0.0
        # The packet on air: (node, packet, {vehicle: (cause, SNR dB)}, t_end), one at a time (the slots).
        self.on_air: tuple[int, AirPacket, dict, float] | None = None
        self._air_at: tuple[float, int] | None = None       # the next packet's (start, node), while valid
        self._air_stale = True
        self.air_free = 0.0          # the last packet's end: the next starts no earlier
        self.deliveries: list[tuple[float, int, RadioFrame]] = []      # (time out of the far radio, tie, frame)
        self._tie = itertools.count()
        self.packets = [0] * (n + 1)        # air packets per node, for tests and the accounts

    def port(self, k: int, where: Callable[[float], tuple[float | None, tuple]],
             on_deliver: Callable[[int, object, float], None],
             on_lost: Callable[[int, object, str, float], None] | None = None,
             on_status: Callable[[int, object, float], None] | None = None) -> NetworkPort:
        """Vehicle ``k``'s side of the network, with its UAV's position (``where``) and its callbacks."""
        if not 0 <= k < self.n or self.ports[k] is not None:
            raise ValueError(f"vehicle {k}: one port per vehicle 0..{self.n - 1}")
        self.ports[k] = NetworkPort(self, k, where, on_deliver, on_lost, on_status)
        return self.ports[k]

    # ---- input ------------------------------------------------------------------------------------
    def offer(self, k: int, side: int, n_bytes: int, t: float, token=None, heartbeat: bool = False) -> bool:
        """Vehicle ``k``'s frame of ``n_bytes`` at ``t``: from the GCS for it (``side`` 0, into the GCS radio) or
        from it (1, into its radio); False when that radio's queue is full (dropped, counted). A HEARTBEAT is where
        SiK injects its RADIO_STATUS (status_hz 0): the GCS's, once (the first vehicle's copy)."""
        c = self.counts[k][side]
        c.offered += 1
        c.offered_bytes += n_bytes
        node_id = GCS_NODE if side == UP else k + 1
        if heartbeat and self.status_period is None and (side == DOWN or k == 0):
            self._status(node_id, t)
        node = self.nodes[node_id]
        frame = RadioFrame(side, n_bytes, t, node.serial_in.send(t, n_bytes), token, vehicle=k)
        if not node.queue.offer(frame):
            c.dropped_full += 1
            return False
        self.pending[k][side] += 1
        if node.queue.used > c.max_queue_bytes:
            c.max_queue_bytes = node.queue.used
        self._air_stale = True
        return True

    # ---- the scheduling contract --------------------------------------------------------------------
    def next_air(self) -> tuple[float, int] | None:
        """(time, node) of the next air event: the packet on air ends, or the earliest node with a frame ready
        starts one in its slot."""
        if self.on_air is not None:
            return self.on_air[3], self.on_air[0]
        if self._air_stale:
            best = None
            timing, whole = self.timing, self.packetiser.whole
            for node_id, node in enumerate(self.nodes):
                q = node.queue.q
                if not q:
                    continue
                head = q[0]
                need = head.n if head.n <= whole else 1       # a long frame goes in pieces, any size
                ready = head.t_ready if head.t_ready > self.air_free else self.air_free
                at = timing.earliest(node_id, ready, need)
                if best is None or at < best[0]:
                    best = (at, node_id)
            self._air_at, self._air_stale = best, False
        return self._air_at

    def next_delivery(self) -> float | None:
        return self.deliveries[0][0] if self.deliveries else None

    def next_deadline(self) -> float | None:
        air = self.next_air()
        best = air[0] if air is not None else None
        d = self.next_delivery()
        if d is not None and (best is None or d < best):
            best = d
        if self.status_period is not None:
            for node in self.nodes:
                if best is None or node.status_next < best:
                    best = node.status_next
        return best

    def fire(self, t: float) -> None:
        """Deliveries due at ``t`` first, then the air, then RADIO_STATUS: one event."""
        if self.deliveries and self.deliveries[0][0] <= t:
            t_del, _, frame = heapq.heappop(self.deliveries)
            k, side = frame.vehicle, frame.side
            self.pending[k][side] -= 1
            c = self.counts[k][side]
            c.delivered += 1
            c.delivered_bytes += frame.n
            self.ports[k].on_deliver(side, frame.token, t_del)
            return
        air = self.next_air()
        if air is not None and air[0] <= t:
            if self.on_air is not None:
                self._end(air[0])
            else:
                self._start(air[1], air[0])
            self._air_stale = True
            return
        for node_id, node in enumerate(self.nodes):
            if node.status_next <= t:
                node.status_next += self.status_period
                self._status(node_id, t)
                return

    def skip_missed_status(self, t: float) -> None:
        """As :meth:`~.link.RadioLink.skip_missed_status`: of the periodic reports missed by ``t``, the latest."""
        period = self.status_period
        if period is None:
            return
        for node in self.nodes:
            due = node.status_next
            if due + period <= t:
                node.status_next = due + period * math.floor((t - due) / period)

    # ---- the air ------------------------------------------------------------------------------------
    def _start(self, node_id: int, t: float) -> None:
        """Node ``node_id`` sends a packet of its ready frames at ``t``, in its slot; each vehicle it carries frames
        for (from the GCS radio), or the GCS (from a vehicle's), draws its fate now, at that UAV's position."""
        timing = self.timing
        r = math.floor(t / timing.round)
        left = timing.slot_start(node_id, r) + timing.window - t
        packet = self.packetiser.fill(self.nodes[node_id].queue, t, timing.n_max(left))
        fates = {}
        side = UP if node_id == GCS_NODE else DOWN
        for frame, _ in packet.pieces:
            k = frame.vehicle
            if k not in fates:
                t_scenario, position = self.ports[k].where(t)
                fates[k] = self.loss[k][side].packet(t_scenario, position)
                self.counts[k][side].packets += 1
        self.packets[node_id] += 1
        self.on_air = (node_id, packet, fates, t + timing.air.airtime(packet.n_bytes))

    def _end(self, t: float) -> None:
        node_id, packet, fates, _ = self.on_air
        self.on_air = None
        self.air_free = t
        side = UP if node_id == GCS_NODE else DOWN
        for k, (cause, snr_db) in fates.items():
            hearer = self.nodes[k + 1 if side == UP else GCS_NODE]
            if cause != "outage":
                hearer.stats.packet(snr_db, cause is not None)    # the far radio heard it, well or not
            if cause is not None:
                self.counts[k][side].packets_lost += 1
        for frame, _ in packet.pieces:
            k = frame.vehicle
            cause = fates[k][0]
            if cause is not None and frame.cause is None:
                frame.cause = cause
            if frame.remaining:
                continue                 # more pieces to come
            far = self.nodes[k + 1 if side == UP else GCS_NODE]
            if settle(frame, self.loss[k][side].bytes, far.serial_out, far.out_bytes, t) is None:
                heapq.heappush(self.deliveries, (far.serial_out.send(t, frame.n), next(self._tie), frame))
                continue
            self.pending[k][side] -= 1
            self.counts[k][side].not_delivered(frame.cause)
            port = self.ports[k]
            if port.on_lost is not None:
                port.on_lost(side, frame.token, frame.cause, t)

    # ---- reporting ------------------------------------------------------------------------------------
    def _status(self, node_id: int, t: float) -> None:
        """Node ``node_id``'s RADIO_STATUS to its own device: the GCS radio's through the first vehicle's port (the
        GCS is one device), remote values the first vehicle's radio's; a vehicle radio's, the GCS radio's."""
        k = 0 if node_id == GCS_NODE else node_id - 1
        port = self.ports[k]
        if port is None or port.on_status is None:
            return
        me = self.nodes[node_id]
        remote = self.nodes[1 if node_id == GCS_NODE else GCS_NODE]
        me.status_sent += 1
        port.on_status(UP if node_id == GCS_NODE else DOWN, status_fields(me.queue, me.stats, remote.stats), t)

    def vehicle_accounts(self, k: int) -> dict[str, dict]:
        """Vehicle ``k``'s frames per direction (by the side that sent), with the sending radio's queue and signal
        (the GCS direction's: the shared GCS radio's)."""
        out = {}
        for side, name in ((UP, "gcs"), (DOWN, "vehicle")):
            node = self.nodes[GCS_NODE if side == UP else k + 1]
            out[name] = direction_accounts(self.counts[k][side], self.pending[k][side], node.queue, node.stats,
                                           node.status_sent)
        return out

    def accounts(self) -> dict:
        """Every vehicle's accounts, their totals per direction (the same identity holds), and the network's."""
        vehicles = [self.vehicle_accounts(k) for k in range(self.n)]
        total = {}
        for name in ("gcs", "vehicle"):
            rows = [v[name] for v in vehicles]
            total[name] = {f: sum(r[f] for r in rows) for f in TOTALLED}
            total[name]["lost"] = {c: sum(r["lost"][c] for r in rows) for c in LOSS_CAUSES}
        tm = self.timing
        return {"network": "multipoint", "nodes": tm.nodes, "slot_s": tm.window, "sync_s": tm.sync,
                "round_s": tm.round, "vehicles": vehicles, "total": total,
                "gcs_queue_bytes": self.nodes[GCS_NODE].queue.used, "packets": list(self.packets)}


TOTALLED = ("offered", "delivered", "dropped_full", "dropped_out", "pending", "offered_bytes", "delivered_bytes",
            "packets", "packets_lost")


class NetworkPort:
    """Vehicle ``k``'s view of a :class:`RadioNetwork`, with a :class:`~.link.RadioLink`'s interface: side 0 is
    the GCS (frames for vehicle k), side 1 the vehicle. Its events are the network's, shared by every port."""

    def __init__(self, net: RadioNetwork, k: int, where, on_deliver, on_lost, on_status):
        self.net, self.k = net, k
        self.cfg = net.cfg
        self.where, self.on_deliver, self.on_lost, self.on_status = where, on_deliver, on_lost, on_status

    def offer(self, side: int, n_bytes: int, t: float, token=None, heartbeat: bool = False) -> bool:
        return self.net.offer(self.k, side, n_bytes, t, token, heartbeat)

    def next_deadline(self) -> float | None:
        return self.net.next_deadline()

    def next_delivery(self) -> float | None:
        return self.net.next_delivery()

    def fire(self, t: float) -> None:
        self.net.fire(t)

    def skip_missed_status(self, t: float) -> None:
        self.net.skip_missed_status(t)

    def accounts(self) -> dict[str, dict]:
        return self.net.vehicle_accounts(self.k)


__all__ = ["NetworkPort", "RadioNetwork", "network_error"]
