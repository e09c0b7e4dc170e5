"""The air-to-ground channel of Section II-B (Eqs. 1-5), built from small parts in the manner of ns-3.

Each part is one equation and one job: LoS probability, free-space path loss, the LoS/NLoS excess loss,
Rayleigh fading, the decoding threshold and the transmission time. :class:`A2GChannel` composes them into one
transmission at a given position. The channel draws nothing itself: a transmission's two random numbers (the LoS
uniform and the fading gain) come in as arguments, addressed by :mod:`gsrc_mav.model.draws`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .scenario import Channel as ChannelConfig

SPEED_OF_LIGHT = 299_792_458.0


def db_to_linear(db: float) -> float:
    return 10.0 ** (db / 10.0)


def linear_to_db(x: float) -> float:
    return 10.0 * math.log10(x) if x > 0 else -math.inf


@dataclass(frozen=True)
class LosProbability:
    """P_LoS = 1 / (1 + a exp(-b (theta - a))), theta the elevation angle in degrees (Eq. 2)."""

    a: float
    b: float

    @staticmethod
    def elevation_deg(height: float, distance: float) -> float:
        """theta = (180 / pi) asin(H / d) (below Eq. 2)."""
        if distance <= 0.0:
            return 90.0
        return math.degrees(math.asin(max(-1.0, min(1.0, height / distance))))

    def __call__(self, theta_deg: float) -> float:
        return 1.0 / (1.0 + self.a * math.exp(-self.b * (theta_deg - self.a)))


@dataclass(frozen=True)
class FreeSpacePathLoss:
    """(4 pi d f_c / c)^alpha, the distance-dependent factor of Eq. 1, as a linear loss."""

    carrier_hz: float
    alpha: float

    def __call__(self, distance: float) -> float:
        return (4.0 * math.pi * max(distance, 1e-3) * self.carrier_hz / SPEED_OF_LIGHT) ** self.alpha


@dataclass(frozen=True)
class ExcessLoss:
    """eta_LoS or eta_NLoS of Eq. 1, the environment's mean excess loss over free space."""

    eta_los_db: float
    eta_nlos_db: float

    # Linear once, not per transmission (cached_property writes the instance's __dict__, frozen or not).
    @cached_property
    def eta_los(self) -> float:
        return db_to_linear(self.eta_los_db)

    @cached_property
    def eta_nlos(self) -> float:
        return db_to_linear(self.eta_nlos_db)

    def __call__(self, los: bool) -> float:
        return self.eta_los if los else self.eta_nlos


@dataclass(frozen=True)
class ThresholdDecoder:
    """delta_CC = 1 iff SNR > gamma_th (Eq. 5)."""

    gamma_th_db: float

    @cached_property
    def gamma_th(self) -> float:
        return db_to_linear(self.gamma_th_db)

    def __call__(self, snr: float) -> bool:
        return snr > self.gamma_th


@dataclass(frozen=True)
class TransmissionTime:
    """t_CC = 8 N_CC / (B log2(1 + SNR)) (Eq. 4; N_CC is in bytes, hence the 8)."""

    n_cc_bytes: int
    bandwidth_hz: float

    def __call__(self, snr: float) -> float:
        return 8.0 * self.n_cc_bytes / (self.bandwidth_hz * math.log2(1.0 + snr))


@dataclass(frozen=True)
class Transmission:
    """One transmission's outcome."""

    los: bool
    snr: float          # linear
    decoded: bool
    t_cc: float         # seconds; meaningful only when decoded

    @property
    def snr_db(self) -> float:
        return linear_to_db(self.snr)


class A2GChannel:
    """The composed channel: LoS drawn per transmission, free-space loss x excess loss, Rayleigh fading (Eqs. 1-5).

    SNR = P |beta|^2 / (PL sigma^2) with PL = (4 pi d f_c / c)^alpha eta: the paper writes h as this product, but
    it is a loss (docs/design.md §3).
    """

    def __init__(self, cfg: ChannelConfig):
        self.cfg = cfg
        self.los_probability = LosProbability(cfg.a, cfg.b)
        self.path_loss = FreeSpacePathLoss(cfg.carrier_hz, cfg.alpha)
        self.excess_loss = ExcessLoss(cfg.eta_los_db, cfg.eta_nlos_db)
        self.decoder = ThresholdDecoder(cfg.gamma_th_db)
        self.transmission_time = TransmissionTime(cfg.n_cc_bytes, cfg.bandwidth_hz)
        self.bs = np.asarray(cfg.bs_position, dtype=float)
        self._bs = tuple(float(c) for c in self.bs)    # Python floats: the same arithmetic, cheaper per draw
        self._p_over_n = db_to_linear(cfg.power_dbm - cfg.noise_dbm)

    def geometry(self, position) -> tuple[float, float]:
        """(d, theta): 3-D distance BS -> UAV and elevation angle in degrees."""
        bx, by, bz = self._bs
        dx = float(position[0]) - bx
        dy = float(position[1]) - by
        dz = float(position[2]) - bz
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        return d, LosProbability.elevation_deg(dz, d)

    def p_los(self, position) -> float:
        return self.los_probability(self.geometry(position)[1])

    def mean_snr(self, position, los: bool) -> float:
        """E[SNR] given the LoS state (fading averaged out)."""
        d, _ = self.geometry(position)
        return self._p_over_n / (self.path_loss(d) * self.excess_loss(los))

    def failure_probability(self, position) -> float:
        """P(SNR <= gamma_th) in closed form: with Exp(1) fading, P(fail | state) = 1 - exp(-gamma_th / mean SNR)."""
        g = self.decoder.gamma_th
        p = self.p_los(position)
        return (p * -math.expm1(-g / self.mean_snr(position, True))
                + (1 - p) * -math.expm1(-g / self.mean_snr(position, False)))

    def transmit(self, position, u_los: float, fading: float) -> Transmission:
        """One transmission at ``position`` (paper frame): LoS iff ``u_los`` < P_LoS (Eq. 2), ``fading`` = |beta|^2
        ~ Exp(1) (Rayleigh, Eq. 1), decoding (Eq. 5) and t_CC (Eq. 4)."""
        d, theta = self.geometry(position)
        los = bool(u_los < self.los_probability(theta))
        snr = self._p_over_n * fading / (self.path_loss(d) * self.excess_loss(los))
        decoded = self.decoder(snr)
        t_cc = self.transmission_time(snr) if decoded else math.inf
        return Transmission(los, snr, decoded, t_cc)
