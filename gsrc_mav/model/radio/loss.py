"""Why an air packet is lost: small parts, each one cause, each drawing from the numpy Generator it is given.

- :class:`ChannelLoss`: the scenario's A2G channel (Eqs. 1-5, :class:`~gsrc_mav.model.channel.A2GChannel`) at the
  UAV's position when the packet goes on air: LoS and Rayleigh fading drawn per packet, lost unless SNR > gamma_th.
  Its SNR is drawn whether or not it decides the loss (``decides``): it is the signal RADIO_STATUS reports.
- :class:`GilbertElliott`: bursts, netem's ``loss gemodel p r 1-h 1-k`` read per air packet: from the good state
  the packet moves to bad with probability p, from bad to good with r, and is lost with 1 - k in good, 1 - h in
  bad, the state it was in deciding (netem's ``loss_gilb_ell``). Mean loss p/(p+r) (1-h) + r/(p+r) (1-k); mean
  stay in bad 1/r packets.
- :class:`Outages`: scripted windows [start, start + duration) of emulated time from t = 0; nothing gets through.
- :class:`ByteLoss`: ArduPilot SITL's ``SIM_UART_LOSS``, a percent of bytes lost uniformly; a frame of n bytes
  survives with (1 - q)^n, and a frame with a lost byte is a lost frame (its CRC fails).
"""

from __future__ import annotations

import numpy as np

from ..channel import A2GChannel, Transmission


class ChannelLoss:
    def __init__(self, channel: A2GChannel, rng: np.random.Generator, decides: bool):
        self.channel = channel
        self.rng = rng
        self.decides = decides

    def draw(self, position) -> Transmission:
        rng = self.rng
        return self.channel.transmit(position, float(rng.random()), float(rng.standard_exponential()))


class GilbertElliott:
    GOOD, BAD = 0, 1

    def __init__(self, p: float, r: float, loss_bad: float, loss_good: float, rng: np.random.Generator):
        self.p, self.r, self.loss_bad, self.loss_good = p, r, loss_bad, loss_good
        self.rng = rng
        self.state = self.GOOD
        # Off (never bad, never lost in good): draws nothing, so turning bursts off leaves the other draws as they were.
        self.off = p == 0.0 and loss_good == 0.0

    @staticmethod
    def mean_loss(p: float, r: float, loss_bad: float, loss_good: float) -> float:
        """p/(p+r) (1-h) + r/(p+r) (1-k): the stationary loss rate."""
        return (p * loss_bad + r * loss_good) / (p + r)

    def lost(self) -> bool:
        """One packet: the state moves on, the packet is lost with the probability of the state it was in."""
        if self.off:
            return False
        u_move, u_loss = self.rng.random(2)
        was, self.state = self.state, self.move(self.state, self.p, self.r, u_move)
        return bool(u_loss < (self.loss_good if was == self.GOOD else self.loss_bad))

    @classmethod
    def move(cls, state: int, p: float, r: float, u: float) -> int:
        """The next state: good -> bad with probability p, bad -> good with r, decided by the uniform ``u``."""
        if state == cls.GOOD:
            return cls.BAD if u < p else cls.GOOD
        return cls.GOOD if u < r else cls.BAD


class Outages:
    def __init__(self, windows):
        self.windows = tuple((float(s), float(s) + float(d)) for s, d in windows)

    def active(self, t: float | None) -> bool:
        """Within a window at emulated time ``t`` (None: before t = 0 is known, no scripted time yet)."""
        return t is not None and any(a <= t < b for a, b in self.windows)


class ByteLoss:
    def __init__(self, percent: float, rng: np.random.Generator):
        self.q = percent / 100.0
        self.rng = rng

    def survives(self, n_bytes: int) -> float:
        return (1.0 - self.q) ** n_bytes

    def frame_lost(self, n_bytes: int) -> bool:
        if self.q == 0.0:
            return False
        return bool(self.rng.random() >= self.survives(n_bytes))


class PacketLoss:
    """One direction's air: the causes in a fixed order, each drawn for every packet whatever the others decide (so
    a seed gives the same draws whatever is lost), the first that loses the packet named."""

    def __init__(self, channel: ChannelLoss, bursts: GilbertElliott, outages: Outages, bytes_: ByteLoss):
        self.channel, self.bursts, self.outages, self.bytes = channel, bursts, outages, bytes_

    @classmethod
    def of(cls, side, channel: A2GChannel, rng: np.random.Generator) -> PacketLoss:
        """The causes a radio's settings (a :class:`~gsrc_mav.model.scenario.RadioSide`) name, all drawing from
        ``rng``."""
        return cls(ChannelLoss(channel, rng, side.channel), GilbertElliott(*side.gemodel, rng), Outages(side.outages),
                   ByteLoss(side.byte_loss_pct, rng))

    def packet(self, t_scenario: float | None, position) -> tuple[str | None, float]:
        """(cause or None, SNR in dB) of one packet sent at scenario time ``t_scenario`` from ``position``."""
        tr = self.channel.draw(position)
        burst = self.bursts.lost()
        if self.outages.active(t_scenario):
            return "outage", tr.snr_db
        if self.channel.decides and not tr.decoded:
            return "channel", tr.snr_db
        if burst:
            return "burst", tr.snr_db
        return None, tr.snr_db


LOSS_CAUSES = ("outage", "channel", "burst", "bytes")
__all__ = ["ByteLoss", "ChannelLoss", "GilbertElliott", "LOSS_CAUSES", "Outages", "PacketLoss"]
