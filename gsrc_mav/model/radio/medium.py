"""Who may transmit when: SiK's TDM (the sides take turns, an idle side yields) or full duplex.

Both are driven by :class:`~gsrc_mav.model.radio.link.RadioLink` under the scheduling contract: ``next_deadline()``
is the next air event, ``fire(t)`` acts at it, asking the link to start a packet of at most n bytes
(``start(side, t, n_max)``: its air time, or None when nothing is ready) and telling it when one ends (``end``).

TDM (``Firmware/radio/tdm.c``): the holder of the air transmits packets while it has frames ready and they fit in
what is left of its window (the last packet is cut to fit, as SiK cuts ``max_xmit``); a holder with nothing ready
yields at once (with an empty packet, the trailer alone, if it sent nothing in this window), a holder whose next
frame does not fit waits for its window's end. After a silence of two packet latencies the other side holds the
air. While neither side has a frame the turns go on in the same rhythm; they are not fired one by one but caught
up in one step when a frame comes (``wake``), so an idle radio costs no events.
"""

from __future__ import annotations

import math

from .timing import AirTiming, TdmTiming


class Tdm:
    START, DECIDE, TX_END, HANDOVER = range(4)

    def __init__(self, timing: TdmTiming, payload: int):
        self.timing = timing
        self.payload = payload
        self.holder = 0
        self.at = 0.0                 # the next air event, emulated seconds of the radio's clock
        self.kind = self.START
        self.win_end = 0.0
        self.sent = False             # the holder sent a packet in this window
        self.windows = 0              # windows started, for tests and the dashboard

    def next_deadline(self, link) -> float | None:
        return self.at if link.busy() else None

    def wake(self, t: float, link) -> None:
        """Bring the idle turns up to ``t`` (before a frame offered at ``t`` enters its queue)."""
        tm = self.timing
        cycle = tm.yield_time + tm.silence
        while self.at < t:
            if self.kind == self.START and t - self.at > cycle and not link.busy():
                k = int((t - self.at) // cycle)
                self.at += k * cycle
                self.holder ^= k & 1
                self.windows += k
                continue
            self.fire(self.at, link)

    def fire(self, t: float, link) -> None:
        tm = self.timing
        kind = self.kind
        if kind == self.HANDOVER:
            self.holder ^= 1
            self.at = t + tm.silence
            self.kind = self.START
            return
        if kind == self.START:
            self.win_end = t + tm.window
            self.sent = False
            self.windows += 1
        elif kind == self.TX_END:
            link.end(self.holder, t)
        n_max = min(self.payload, tm.air.fits(self.win_end - t))
        air = link.start(self.holder, t, n_max)
        if air is not None:
            self.sent = True
            self.at, self.kind = t + air, self.TX_END
        elif link.ready(self.holder, t):
            self.at, self.kind = self.win_end, self.HANDOVER      # its next frame does not fit: wait the window out
        else:
            self.at, self.kind = t + (0.0 if self.sent else tm.yield_time), self.HANDOVER


class FullDuplex:
    """Each side transmits on its own, packet after packet, whenever a frame is ready (an ideal full-duplex air)."""

    def __init__(self, air: AirTiming, payload: int):
        self.air = air
        self.payload = payload
        self.tx_end: list[float | None] = [None, None]

    def next_deadline(self, link) -> float | None:
        best = math.inf
        for side in (0, 1):
            d = self.tx_end[side]
            if d is None:
                d = link.ready_at(side)
            if d is not None and d < best:
                best = d
        return best if best < math.inf else None

    def wake(self, t: float, link) -> None:
        pass

    def fire(self, t: float, link) -> None:
        for side in (0, 1):
            if self.tx_end[side] is not None and self.tx_end[side] <= t:
                self.tx_end[side] = None
                link.end(side, t)
            if self.tx_end[side] is None:
                air = link.start(side, t, self.payload)
                if air is not None:
                    self.tx_end[side] = t + air
