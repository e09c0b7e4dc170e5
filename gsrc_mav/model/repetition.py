"""The proactive repetition scheme of Alg. 3, as a per-command state that takes time as an argument.

Command m_i, generated at t_gen = t_{i-1}, sends repetition k = 1..K_max at t_{i,k} = t_gen + (k-1) T_rep, but only
while t_{i,k} < t_i^A, the earliest arrival of a repetition decoded so far (the ACK comes back on the ideal uplink
with zero delay). The UAV keeps the earliest decoded copy; later copies are dropped. K_max = 1 is plain single
transmission. The simulator and the UDP proxy both drive this same object; repetition k draws its channel outcome
from ``draws.repetition(k)``, so the same command sees the same draws in either runtime.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from typing import Protocol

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
        rep = Repetition(k, t, channel.transmit(position, *draws.repetition(k)))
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
