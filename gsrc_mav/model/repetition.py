"""The proactive repetition scheme of Alg. 3, as a per-command state that takes time as an argument.

Command m_i, generated at t_gen = t_{i-1}, sends repetition k = 1..K_max at t_{i,k} = t_gen + (k-1) T_rep, but only
while t_{i,k} < t_i^A, the earliest arrival of a repetition decoded so far (the ACK comes back on the ideal uplink
with zero delay). The UAV keeps the earliest decoded copy; later copies are dropped. K_max = 1 is plain single
transmission. The simulator and the UDP proxy both drive this same object; repetition k draws its channel outcome
from ``draws.repetition(k)``, so the same command sees the same draws in either runtime.

:class:`ProactiveTransmission` is one command's Alg. 3 as a process of the scheduling contract
(:mod:`gsrc_mav.scheduling`): due at each t_{i,k} to send, then at t_i^A to deliver.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .channel import A2GChannel, Transmission


class RepetitionDraws(Protocol):
    def repetition(self, k: int) -> tuple[float, float]:
        """(u_LoS, |beta|^2) of repetition k (1-based) of one command."""


@dataclass(frozen=True)
class Repetition:
    k: int              # 1-based repetition index
    t_send: float       # t_{i,k}
    transmission: Transmission

    @property
    def t_arrival(self) -> float:
        """t_{i,k} + t_CC,k, or inf when not decoded."""
        return self.t_send + self.transmission.t_cc if self.transmission.decoded else math.inf


@dataclass
class RepetitionState:
    """What the BS knows of one command's repetitions."""

    t_gen: float
    k_max: int
    t_rep: float
    sent: list[Repetition] = field(default_factory=list)
    t_arrival: float = math.inf   # t_i^A: earliest arrival among decoded repetitions
    # A loss process beside the channel (a replayed trace, docs/linktrace.md): loss(t_send) -> lost. Drawn for every
    # repetition, whatever the channel decides, so its draws do not depend on the channel's.
    loss: Callable[[float], bool] | None = field(default=None, repr=False, compare=False)

    def next_send_time(self) -> float | None:
        """t_{i,k} of the next repetition, or None when K_max are sent or the ACK is already back."""
        k = len(self.sent)
        if k >= self.k_max:
            return None
        t = self.t_gen + k * self.t_rep
        return t if t < self.t_arrival else None

    def transmit(self, t: float, position, channel: A2GChannel, draws: RepetitionDraws) -> Repetition:
        """Send the next repetition at ``t`` with the UAV at ``position``; updates t_i^A."""
        k = len(self.sent) + 1
        tx = channel.transmit(position, *draws.repetition(k))
        if self.loss is not None and self.loss(t) and tx.decoded:
            tx = Transmission(tx.los, tx.snr, False, math.inf)
        rep = Repetition(k, t, tx)
        self.sent.append(rep)
        if rep.t_arrival < self.t_arrival:
            self.t_arrival = rep.t_arrival
        return rep

    @property
    def transmissions(self) -> int:
        return len(self.sent)

    @property
    def delivered(self) -> bool:
        return math.isfinite(self.t_arrival)


class ProactiveTransmission:
    """One command through Alg. 3, as a process: repetition k is sent at t_{i,k} with the UAV where
    ``position(t)`` says, and the command is delivered once, at t_i^A, by ``deliver(t_i^A)``.

    A later repetition that decodes with an earlier arrival moves the delivery to it, as Alg. 3 keeps the earliest
    copy. ``on_transmit(rep, position)`` hears of every repetition sent; ``on_lost()`` is called once the last
    repetition is out and none was decoded. With nothing left to do, ``next_deadline()`` is None for good.
    """

    __slots__ = ("state", "channel", "draws", "position", "deliver", "on_transmit", "on_lost", "t_delivered")

    def __init__(self, state: RepetitionState, channel: A2GChannel, draws: RepetitionDraws,
                 position: Callable[[float], np.ndarray], deliver: Callable[[float], None],
                 on_transmit: Callable[[Repetition, np.ndarray], None] | None = None,
                 on_lost: Callable[[], None] | None = None):
        self.state = state
        self.channel = channel
        self.draws = draws
        self.position = position
        self.deliver = deliver
        self.on_transmit = on_transmit
        self.on_lost = on_lost
        self.t_delivered: float | None = None

    def next_deadline(self) -> float | None:
        st = self.state
        k = len(st.sent)
        if k < st.k_max:
            t_send = st.t_gen + k * st.t_rep      # next_send_time(), inlined: this is the simulator's hot loop
            if t_send < st.t_arrival:             # so a send always comes before its delivery
                return t_send
        if self.t_delivered is None and st.t_arrival != math.inf:
            return st.t_arrival
        return None

    def fire(self, t: float) -> None:
        st = self.state
        if t < st.t_arrival and len(st.sent) < st.k_max:   # a send: only while t_{i,k} < t_i^A (Alg. 3)
            p = self.position(t)
            rep = st.transmit(t, p, self.channel, self.draws)
            if self.on_transmit is not None:
                self.on_transmit(rep, p)
            if self.on_lost is not None and not st.delivered and st.next_send_time() is None:
                self.on_lost()
        elif self.t_delivered is None:
            self.t_delivered = t
            self.deliver(t)

    @property
    def finished(self) -> bool:
        return self.next_deadline() is None
