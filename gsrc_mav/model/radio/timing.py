"""Air time: how long an air packet of n bytes takes, and SiK's TDM windows (``Firmware/radio/tdm.c: tdm_init``).

SiK counts time in 16 µs ticks. At air rate R kbps:

- ticks per byte = (8 + 8 000 000 / (R 1000)) / 16 + 1 (integer division; 9 ticks = 144 µs at 64 kbps),
- packet latency = (8 + 10 / 2) ticks per byte + 13 ticks (preamble, sync, hop: 2.08 ms at 64 kbps),
- a packet carries a 2-byte TDM trailer, so at most 252 - 2 = 250 bytes of data,
- the transmit window holds 3 full packets, 3 (latency + 250 ticks per byte) (114.24 ms at 64 kbps), at most
  MAX_WINDOW (ms, times 1000 / 16 = 62 ticks, as the firmware's integer arithmetic has it),
- silence between windows = 2 packet latencies (4.16 ms); a round = 2 (window + silence) (236.8 ms).

Without TDM the air is ideal: 8 / rate seconds a byte, no per-packet cost.

What a radio carries (:func:`carried_bytes_per_s`) and whether it can carry a run at a time scale
(:func:`carry_error`, docs/radio.md "Time").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .air import BITS_PER_SERIAL_BYTE

TICK_S = 16e-6
SIK_AIR_RATES_KBPS = (2, 4, 8, 16, 19, 24, 32, 48, 64, 96, 128, 192, 250)   # radio_443x.c
SIK_TRAILER_BYTES = 2                    # struct tdm_trailer: window, command, bonus, resend bits
SIK_PACKETS_PER_WINDOW = 3


@dataclass(frozen=True)
class AirTiming:
    """Air time of a packet: ``overhead`` seconds per packet plus ``byte_time`` per byte (its trailer's too)."""

    byte_time: float
    overhead: float = 0.0
    trailer_bytes: int = 0

    def airtime(self, n_bytes: int) -> float:
        return self.overhead + (n_bytes + self.trailer_bytes) * self.byte_time

    def fits(self, seconds: float) -> int:
        """The most data bytes one packet can carry in ``seconds`` (0 if not even the trailer fits)."""
        n = int((seconds - self.overhead) / self.byte_time + 1e-9) - self.trailer_bytes
        return max(0, n)


def ideal_timing(air_rate_bps: float) -> AirTiming:
    return AirTiming(byte_time=8.0 / air_rate_bps)


def sik_air_rate_kbps(air_rate_bps: float) -> int:
    """The rate a SiK radio uses: the first it supports at or above the one asked for (the highest beyond)."""
    want = air_rate_bps / 1000.0
    for r in SIK_AIR_RATES_KBPS:
        if r >= want - 1e-9:
            return r
    return SIK_AIR_RATES_KBPS[-1]


@dataclass(frozen=True)
class TdmTiming:
    """SiK's TDM numbers at one air rate, in seconds."""

    air: AirTiming
    window: float
    silence: float

    @property
    def round(self) -> float:
        return 2 * (self.window + self.silence)

    @property
    def yield_time(self) -> float:
        """An idle side's empty packet (the trailer alone), after which it hands the air over."""
        return self.air.airtime(0)

    def window_bytes(self, payload: int) -> int:
        """Data bytes one transmit window carries while its holder always has more: packets of ``payload`` bytes,
        the last cut to what is left of the window, as :class:`~.medium.Tdm` fills it (250 + 250 + 244 B at
        64 kbps)."""
        left, n_bytes = self.window, 0
        while (n := min(payload, self.air.fits(left))) > 0:
            n_bytes += n
            left -= self.air.airtime(n)
        return n_bytes

    def one_way_rate(self, payload: int) -> float:
        """Bytes per second one side carries at best with the other idle: a window's bytes over the round they
        take (window + silence + the other side's empty packet + silence)."""
        return self.window_bytes(payload) / (self.window + self.silence + self.yield_time + self.silence)


def sik_ticks(air_rate_bps: float) -> tuple[int, int]:
    """(ticks per byte, packet latency in ticks) of a SiK radio at ``air_rate_bps`` (tdm_init)."""
    rate = sik_air_rate_kbps(air_rate_bps)
    tpb = (8 + 8_000_000 // (rate * 1000)) // 16 + 1
    return tpb, (8 + 10 // 2) * tpb + 13


def sik_tdm(air_rate_bps: float, packet_bytes: int, max_window_s: float) -> TdmTiming:
    """tdm_init's numbers (module docstring) for a SiK radio at ``air_rate_bps``."""
    tpb, latency = sik_ticks(air_rate_bps)
    data = packet_bytes - SIK_TRAILER_BYTES
    window = SIK_PACKETS_PER_WINDOW * (latency + data * tpb)
    window = min(window, int(round(max_window_s * 1000)) * (1000 // 16))
    air = AirTiming(byte_time=tpb * TICK_S, overhead=latency * TICK_S, trailer_bytes=SIK_TRAILER_BYTES)
    return TdmTiming(air=air, window=window * TICK_S, silence=2 * latency * TICK_S)


def carried_bytes_per_s(radio, vehicles: int = 1) -> float:
    """Data bytes per (emulated) second the GCS radio sends with every radio busy: TDM, a window's bytes per round
    (``vehicles`` > 1: SiK multipoint's, the GCS's one slot of a round of vehicles + 1 slots and the sync);
    full duplex, the air rate; never more than the serial line (SiK at 64 kbps: 744 B / 236.8 ms = 3142 B/s, below
    57 600 baud's 5760 B/s)."""
    serial = radio.serial_baud / BITS_PER_SERIAL_BYTE if radio.serial_baud else math.inf
    if vehicles > 1 and radio.tdm:
        mp = multipoint_tdm(radio.air_rate_bps, radio.packet_bytes, vehicles + 1)
        return min(serial, mp.window_bytes() / mp.round)
    if radio.tdm:
        tdm = sik_tdm(radio.air_rate_bps, radio.packet_bytes, radio.max_window_s)
        air = tdm.window_bytes(radio.packet_bytes - tdm.air.trailer_bytes) / tdm.round
    else:
        air = radio.air_rate_bps / 8.0
    return min(serial, air)


def carry_error(radio, time_scale: float, tti: float, cc_bytes: int, heartbeat_bytes: int,
                wait_s: float, vehicles: int = 1) -> str | None:
    """Why ``radio`` cannot carry a run at ``time_scale``, or None. The run sends each of ``vehicles`` one C&C frame
    of ``cc_bytes`` every ``tti`` (emulated) and a HEARTBEAT a wall second; the radio runs on emulated seconds, so it
    carries ``carried_bytes_per_s / time_scale`` bytes a wall second. It cannot carry the run when that load is
    more (its air queue stays full) and a frame entering the full queue waits longer than ``wait_s`` wall seconds
    (the BS's wait for the vehicle's HEARTBEAT): the run could not even start."""
    rate = carried_bytes_per_s(radio, vehicles)
    per_s = vehicles * cc_bytes / tti                    # emulated bytes a second, at any time scale
    load = per_s / time_scale + heartbeat_bytes          # wall bytes a second
    queue_wait = radio.gcs.buffer_bytes * time_scale / rate
    if load <= rate / time_scale or queue_wait <= wait_s:
        return None
    each = f" to each of {vehicles} vehicles" if vehicles > 1 else ""
    fits = max(wait_s * rate / radio.gcs.buffer_bytes, (rate - per_s) / heartbeat_bytes)
    fix = f"--set emulation.time_scale={math.floor(fits * 10) / 10:g} or less" if fits >= 0.1 else "a longer timing.tti"
    return (f"radio {radio.preset} carries {rate / time_scale:.3g} B/s of wall time at time_scale {time_scale:g} "
            f"({rate:.0f} B/s emulated), less than the {load:.0f} B/s the run sends (a {cc_bytes} B C&C frame per "
            f"{tti * 1e3:g} ms TTI{each}, a HEARTBEAT a second): its {radio.gcs.buffer_bytes} B air queue would hold a "
            f"frame {queue_wait:.0f} s, past the BS's {wait_s:g} s wait for the vehicle's HEARTBEAT; use "
            f"--scenario realistic, or {fix}")


MULTIPOINT_TRAILER_BYTES = 4             # struct tdm_trailer with its uint16 nodeid
REGULATORY_MAX_WINDOW_TICKS = 25_000     # 0.4 s (US regulations), tdm_init
TRAILER_WINDOW_MAX_TICKS = 0x1FFF        # the trailer's 13-bit window field


@dataclass(frozen=True)
class MultipointTiming:
    """SiK multipoint's TDM (RFDesign SiK multipoint, ``Firmware/radio/tdm.c``): ``nodes`` radios (NODECOUNT: the
    base, node 0, and the others) each transmit in its own slot of ``window`` seconds, in node order, and a round
    ends with the base's sync slot (``sync`` seconds, no data). In a slot its node is silent for ``silence`` (the
    radios change channel), then sends packets while what is left of the slot holds one: ``n_max``."""

    air: AirTiming
    window: float
    sync: float
    silence: float
    nodes: int
    tpb: int          # ticks per byte
    latency: int      # packet latency, ticks
    payload: int      # data bytes a packet carries at most (the packet less the trailer)

    @property
    def round(self) -> float:
        return self.nodes * self.window + self.sync

    def slot_start(self, node: int, r: int) -> float:
        return r * self.round + node * self.window

    def n_max(self, left: float) -> int:
        """Data bytes one packet may carry with ``left`` seconds of the slot to go: (left - 2 latencies) / ticks per
        byte, less the trailer and a byte to spare, at most the payload (tdm_serial_loop's ``max_xmit``)."""
        ticks = left / TICK_S - 2 * self.latency
        if ticks < 0:
            return 0
        n = int(ticks / self.tpb + 1e-6) - (self.air.trailer_bytes + 1)
        return max(0, min(n, self.payload))

    def whole(self) -> int:
        """The longest frame that goes whole: what the first packet of a slot may carry."""
        return self.n_max(self.window - self.silence)

    def earliest(self, node: int, t: float, need: int) -> float:
        """The first time at or after ``t`` that ``node`` may start a packet of ``need`` bytes (at most
        :meth:`whole`): in its slot of this round if that much of it is left, else at its next slot's end of
        silence."""
        r = math.floor(t / self.round)
        for k in (r, r + 1):
            start = self.slot_start(node, k) + self.silence
            at = t if t > start else start
            if self.n_max(self.slot_start(node, k) + self.window - at) >= need:
                return at
        raise ValueError(f"a packet of {need} B never fits a slot")      # need > whole(): a caller's error

    def window_bytes(self) -> int:
        """Data bytes one slot carries with frames always ready: full packets, the last cut to fit."""
        left, n = self.window - self.silence, 0
        while (k := self.n_max(left)) > 0:
            n += k
            left -= self.air.airtime(k)
        return n


def multipoint_tdm(air_rate_bps: float, packet_bytes: int, nodes: int) -> MultipointTiming:
    """tdm_init's numbers in SiK multipoint at ``air_rate_bps`` for ``nodes`` radios. At 64 kbps, 252 B packets:
    9 ticks a byte (rounded up), latency 130 ticks, silence 2 latencies (4.16 ms), a slot 2 (248 B 9 + 130) + 260
    + 130 = 5114 ticks (81.824 ms), the sync slot 4 (4 B 9 + 130) + 390 = 1054 ticks (16.864 ms)."""
    if nodes < 2:
        raise ValueError(f"a multipoint network has a base and at least one node, got {nodes} radios")
    rate = sik_air_rate_kbps(air_rate_bps)
    tpb = -(-(8 + 8_000_000 // (rate * 1000)) // 16)      # rounded up, as multipoint's tdm_init
    latency = (8 + 10 // 2) * tpb + 13
    data = packet_bytes - MULTIPOINT_TRAILER_BYTES
    silence = 2 * latency
    window = 2 * (data * tpb + latency) + silence + latency
    window = min(window, TRAILER_WINDOW_MAX_TICKS, REGULATORY_MAX_WINDOW_TICKS)
    sync = 4 * (MULTIPOINT_TRAILER_BYTES * tpb + latency) + silence + latency
    air = AirTiming(byte_time=tpb * TICK_S, overhead=latency * TICK_S, trailer_bytes=MULTIPOINT_TRAILER_BYTES)
    return MultipointTiming(air=air, window=window * TICK_S, sync=sync * TICK_S, silence=silence * TICK_S,
                            nodes=nodes, tpb=tpb, latency=latency, payload=data)
