"""Eqs. 1-5 against hand computations, and the sampled loss at p_0 against the closed form."""

import math

import numpy as np
import pytest

from gsrc_mav.model.channel import (
    A2GChannel,
    FreeSpacePathLoss,
    LosProbability,
    ThresholdDecoder,
    TransmissionTime,
    db_to_linear,
)
from gsrc_mav.model.scenario import Channel


def test_los_probability_at_elevation_a_is_one_over_one_plus_a():
    # theta = a makes the exponent 0: P_LoS = 1 / (1 + a).
    p = LosProbability(9.61, 0.16)
    assert p(9.61) == pytest.approx(1 / 10.61, rel=1e-12)
    # theta = 90 deg: 1 / (1 + 9.61 exp(-0.16 * 80.39)) = 0.99975...
    assert p(90.0) == pytest.approx(1 / (1 + 9.61 * math.exp(-0.16 * 80.39)), rel=1e-12)


def test_elevation_angle_at_p0():
    d = math.sqrt(80**2 + 80**2 + 20**2)
    assert LosProbability.elevation_deg(20.0, d) == pytest.approx(math.degrees(math.asin(20 / 114.8912529)), 1e-6)
    assert LosProbability.elevation_deg(20.0, d) == pytest.approx(10.025, abs=1e-3)


def test_free_space_path_loss_at_p0():
    # 20 log10(4 pi 114.891 m * 5 GHz / c) = 87.633 dB
    d = math.sqrt(13200.0)
    pl = FreeSpacePathLoss(5e9, 2.0)(d)
    assert 10 * math.log10(pl) == pytest.approx(20 * math.log10(4 * math.pi * d * 5e9 / 299_792_458.0), abs=1e-9)
    assert 10 * math.log10(pl) == pytest.approx(87.633, abs=1e-3)


def test_mean_snr_at_p0_matches_design(paper):
    ch = A2GChannel(paper.channel)
    p0 = paper.trajectory.p0
    # 18 dBm - (-104 dBm) - 87.633 dB - eta: 33.37 dB LoS (eta 1 dB), 14.37 dB NLoS (eta 20 dB).
    assert 10 * math.log10(ch.mean_snr(p0, True)) == pytest.approx(33.367, abs=1e-3)
    assert 10 * math.log10(ch.mean_snr(p0, False)) == pytest.approx(14.367, abs=1e-3)
    assert ch.p_los(p0) == pytest.approx(0.1001, abs=1e-4)


def test_transmission_time_for_a_given_snr():
    # SNR = 15 -> log2(16) = 4 bits/s/Hz; 104 bytes = 832 bits over 1 MHz: 208 us.
    assert TransmissionTime(104, 1e6)(15.0) == pytest.approx(208e-6, rel=1e-12)


def test_decoding_is_strictly_above_threshold():
    dec = ThresholdDecoder(5.5)
    g = db_to_linear(5.5)
    assert not dec(g)
    assert dec(g * (1 + 1e-12))


def test_closed_form_failure_at_p0_is_0_1097(paper):
    assert A2GChannel(paper.channel).failure_probability(paper.trajectory.p0) == pytest.approx(0.1097, abs=1e-4)


def test_sampled_loss_at_p0_matches_closed_form(paper):
    ch = A2GChannel(paper.channel)
    rng = np.random.default_rng(7)
    n = 100_000
    lost = sum(not ch.transmit(paper.trajectory.p0, rng.random(), rng.standard_exponential()).decoded
               for _ in range(n))
    q = ch.failure_probability(paper.trajectory.p0)
    sigma = math.sqrt(q * (1 - q) / n)
    assert abs(lost / n - q) < 4 * sigma


def test_environment_preset_fills_only_unset_fields():
    c = Channel(environment="suburban")
    assert (c.a, c.b, c.eta_los_db, c.eta_nlos_db) == (4.88, 0.43, 0.1, 21.0)
    c = Channel(environment="highrise_urban", a=10.0)
    assert (c.a, c.b) == (10.0, 0.08)


def test_failure_grows_with_distance(paper):
    ch = A2GChannel(paper.channel)
    near = ch.failure_probability((80, 80, 20))
    far = ch.failure_probability((400, 300, 20))
    assert far > near
